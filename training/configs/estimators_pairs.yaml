# Bundled estimators, phase 2: continue from phase 1's nets (training/configs/estimators.yaml)
# with twice the rooms, four lightings per room and the cross-lighting albedo term
# (loss.albedo_pair_weight: each room crop also seen under another of its lightings, the two
# predicted albedos pulled together; Li & Snavely 2018).
#   python -m training.train_estimators --config training/configs/estimators_pairs.yaml \
#          --init-from physlit_aug/assets [--out DIR] [--device D] [--resume]
# (--init-from: phase 1's assets folder or its run's checkpoint.pt.) About 30 minutes on 2 CPU
# cores. Every key is checked: unknown keys are errors.
seed: 0
device: auto            # auto (cuda when present) | cpu | cuda | cuda:N
threads: 2              # torch.set_num_threads on the CPU

data:
  train_seeds: [0, 512]         # room seeds [start, stop); disjoint from val and eval seeds
  lightings_per_room: 4         # independent lightings rendered per room (same geometry)
  render_size: [128, 160]       # (H, W) of the pre-rendered pool (float16, cached on disk)
  render_batch: 16
  val_seeds: [500000, 500016]   # validation rooms, rendered once (metrics logged while training)
  shapes_fraction: 0.3          # share of each batch from procedural curved shapes
  shapes_pool: 384              # pre-generated shape scenes (cached like the rooms)

model:
  depth_channels: [16, 32, 64, 96, 128]
  intrinsic_channels: [16, 32, 64, 96]

train:
  steps: 6000
  batch_size: 12
  crop_size: 96
  lr: 0.001                     # a warm restart at half phase 1's rate
  weight_decay: 0.0001
  warmup_steps: 50
  min_lr_fraction: 0.05
  checkpoint_every: 50
  log_every: 10
  eval_every: 200
  time_budget_minutes: 35       # anneal and stop by wall time if that comes first (shared CPUs)
  nets: both                    # both | depth | intrinsics (the others stay frozen)

loss:
  normal_weight: 1.0
  depth_weight: 1.0
  depth_si_lambda: 0.85         # Eigen et al. 2014 (1 = fully scale invariant)
  gradient_weight: 0.5          # multi-scale gradient matching of the log-depth error
  albedo_weight: 4.0
  albedo_abs_weight: 0.5
  shading_weight: 0.5
  tint_weight: 1.0
  recon_weight: 0.25
  predicted_normals_prob: 0.5   # the intrinsics net sees the depth net's (detached) normals
  flat_normals_prob: 0.15       # ... or no normals at all (what normals=None gives at inference)
  albedo_pair_weight: 4.0       # albedo si-MSE between a crop under two lightings (as albedo_weight)

augment:
  flip_prob: 0.5
  zoom_range: [0.875, 1.5]      # crop side = min(H, W) * crop_size / (128 * zoom)
  exposure_stops: [-1.5, 1.0]
  white_balance: 0.25           # log-ratio range of the red/blue gains
  recolor_prob: 0.5             # per-object random albedo gains (exact re-rendering)
  gamma_range: [0.8, 1.25]
  saturation_range: [0.6, 1.3]
  contrast_range: [0.8, 1.2]
  noise_std_max: 0.03
  blur_prob: 0.3
  blur_sigma: [0.3, 1.2]
  jpeg_prob: 0.4
  jpeg_quality: [30, 95]
  assumed_fov_prob: 0.5         # the depth net is told the default 60-deg rays, not the true ones

output:
  assets_dir: physlit_aug/assets
