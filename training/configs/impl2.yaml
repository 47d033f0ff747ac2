# Implementation 2 (the seed's final system, Sec. 5): a light-conditioned bank of coarse + mid
# W+ offsets, light encoder g(z) -> SH, bundled depth -> normals, bundled intrinsics + refinement,
# SH + lamp + sun with Cook-Torrance specular as physics targets (the product's relight), AdamW.
#   python -m training.train_directions --config training/configs/impl2.yaml
# Every key is checked: unknown keys are errors.
name: impl2
seed: 0
device: auto
threads: 1
generator: null              # null: the embedded generator (physlit_aug/assets/generator.safetensors)
method:
  kind: impl2
  num_directions: 8
  light_conditioned: true
  direction_targets: true    # each single direction owns a fixed relative lighting change
  coarse_layers: null        # null: W+ layers [0, 4)
  mid_layers: null           # null: [4, 8)
  hidden_features: 64
  init_std: 0.05
  weighting: linear          # w(L) in R^K (the seed's Sec. 5.5), not a convex combination
  condition: shading         # the whole lighting change seen from the scene and where the
                             # physics target changes the image (4x4 cells)
  weights_per: layer         # one weight per direction and W+ layer (direction: one each;
                             # at batch 16 held-out 52% vs 50%, val 48% vs 46%)
  light_encoder: true
  train_generator: false
estimators:
  normals: bundled
  intrinsics: bundled
physics:
  renderer: sh_cook_torrance
  severity: 4
  severity_scale: 1          # the severity table's version the bundled bank was trained at
  shadows: true
  roughness: 0.4
  f0: 0.04
  keep_exposure: true        # the embedded generator renders auto-exposed rooms: no stops
  fit_smoothness: 0.03       # the product's fit of each image's own lighting (FIT_SMOOTHNESS);
                             # 0 (no prior): val 49% vs 52%, residual 0.043 vs 0.028,
                             # 6.1x vs 9.1x (docs/training_directions.md)
train:
  iterations: 500
  batch_size: 16               # the encoder reads 75 numbers: twice the draws per step
  optimizer: adamw
  lr: 0.005
  lr_schedule: cosine       # to 0 at the last iteration (val photometric: -27%; constant: -11%)
  weight_decay: 0.0001
  alpha: [1.0, 2.0]
  truncation_psi: 1.0
  time_budget_minutes: 40   # wall-time cap (500 iterations: 17 min sharing the 2 cores)
  checkpoint_every: 50
  log_every: 10
  sample_every: 250
  validation_batches: 4      # fixed held-out batches: val_* metrics (photometric reduction)
loss:
  albedo: 0.3                # the estimator's albedo drifts under true relighting too
  geometric: 0.1
  photometric: 1.0
  perceptual: 1.0
  distinction: 0.2
  diversity: 0.02            # the targets' own effects correlate (rotations of one light)
  magnitude: 0.01
  saturation: 1.0
  lighting: 1.0
  vgg_weights: null          # a local torchvision vgg16 state dict enables the VGG perceptual loss
  lpips_weights: null        # with vgg_weights: LPIPS's calibrated linear layers (its v0.1 vgg.pth)
output:
  out: runs/directions/impl2
