# Bundled estimators, phase 9 (issue 24): continue from phase 8 (runs/estimators_v7/assets, the
# release) with crops weighted further toward the whole scene (zoom 0.75-1.25, phase 8: 0.75-1.5),
# the path-traced scenes rendered by then (2,560 and growing), a lower peak rate and a 40-minute
# budget; rooms, shapes, augmentations and cached pools as before:
#   python -m training.train_estimators --config training/configs/estimators_v8.yaml \
#          --init-from runs/estimators_v7/assets --out runs/estimators_v8 \
#          --pool-dir runs/estimators_v2/pool --assets-dir runs/estimators_v8/assets
#   (--resume continues a stopped run.) Then training/estimators_soup.py mixes it with the release.
# Every key is checked: unknown keys are errors.
seed: 2
device: auto            # auto (cuda when present) | cpu | cuda | cuda:N
threads: 1              # torch.set_num_threads on the CPU (the machine's other core is shared)

data:
  train_seeds: [0, 1024]        # room seeds [start, stop); disjoint from val and eval seeds
  lightings_per_room: 2         # independent lightings rendered per room (same geometry)
  render_size: [128, 160]       # (H, W) of the pre-rendered pool (float16, cached on disk)
  render_batch: 16
  val_seeds: [500000, 500016]   # validation rooms, rendered once, cameras not jittered
  shapes_fraction: 0.08         # share of each batch from procedural curved shapes
  shapes_pool: 384              # pre-generated shape scenes (cached like the rooms)
  camera_pitch_deg: 12.0        # room cameras: extra pitch uniform in +-12 deg
  camera_roll_deg: 10.0         # ... and roll in +-10 deg (the rooms' own cameras have none)
  fov_range: [40.0, 90.0]       # horizontal field of view of real photos (rooms: 50-75)
  photo_textures: 48            # photo albedo textures (train split), 64x64 texels
  mitsuba_dir: runs/mitsuba/train
  mitsuba_fraction: 0.75        # share of each batch from path-traced scenes (rooms take it
                                # while the folder has no shard)
  mitsuba_refresh_steps: 100    # re-read the folder for new shards this often

model:
  depth_channels: [16, 32, 64, 96, 128]
  intrinsic_channels: [16, 32, 64, 96]
  sky_head: true

train:
  steps: 3500
  batch_size: 12
  crop_size: 96
  lr: 0.00015                   # a warm restart below phase 8's 0.0002 (fine-tuning)
  weight_decay: 0.0001
  warmup_steps: 50
  min_lr_fraction: 0.05
  checkpoint_every: 50
  log_every: 10
  eval_every: 200
  time_budget_minutes: 40       # anneal and stop by wall time if that comes first (shared CPU)
  nets: both                    # both | depth | intrinsics (the others stay frozen)

loss:
  normal_weight: 1.0
  depth_weight: 1.0
  depth_si_lambda: 0.85         # Eigen et al. 2014 (1 = fully scale invariant)
  gradient_weight: 0.5          # multi-scale gradient matching of the log-depth error
  depth_ssi_weight: 1.0         # scale-and-shift-invariant disparity L1 (Ranftl et al. 2020)
  depth_ssi_gradient_weight: 0.5  # ... and its multi-scale gradient matching
  depth_normal_weight: 0.5      # normals of the predicted depth vs the true normals (1 - cos)
  albedo_weight: 4.0
  albedo_abs_weight: 0.5
  albedo_gradient_weight: 0.5   # multi-scale gradient of the log albedo (scale-free edges)
  shading_weight: 0.5
  tint_weight: 1.0
  recon_weight: 0.25
  predicted_normals_prob: 0.5   # the intrinsics net sees the depth net's (detached) normals
  flat_normals_prob: 0.15       # ... or no normals at all (what normals=None gives at inference)
  albedo_pair_weight: 4.0       # albedo si-MSE between a crop under two lightings
  sky_weight: 1.0               # binary cross-entropy of the sky head against the renderer's mask

augment:
  flip_prob: 0.5
  zoom_range: [0.75, 1.25]      # crop side = min(H, W) * crop_size / (128 * zoom); 0.75: all of it
  exposure_stops: [-1.5, 1.0]
  white_balance: 0.25           # log-ratio range of the red/blue gains
  recolor_prob: 0.5             # per-object random albedo gains (exact re-rendering)
  photo_texture_prob: 0.3       # per-object photo texture on the surface (exact re-rendering)
  gamma_range: [0.8, 1.25]
  saturation_range: [0.6, 1.3]
  contrast_range: [0.8, 1.2]
  noise_std_max: 0.03
  blur_prob: 0.3
  blur_sigma: [0.3, 1.2]
  jpeg_prob: 0.4
  jpeg_quality: [30, 95]
  vignetting_prob: 0.4          # radial falloff 1 - s r^2 (also in the shading target)
  vignetting_strength: [0.1, 0.5]
  assumed_fov_prob: 0.5         # the depth net is told the default 60-deg rays, not the true ones
  sky_prob: 0.7                 # a path-traced crop's constant sky replaced by a random one

output:
  assets_dir: physlit_aug/assets
