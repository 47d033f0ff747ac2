# Implementation 1 (the seed's prototype, Sec. 4): K fixed W+ directions, each paired with a
# fixed directional light; Sobel normals, Retinex intrinsics, Lambert/Phong targets, Adam.
#   python -m training.train_directions --config training/configs/impl1.yaml
name: impl1
seed: 0
device: auto
threads: 1
generator: null
method:
  kind: impl1
  num_directions: 8
  light_conditioned: false
  hidden_features: 64
  init_std: 0.05
  light_encoder: false
  train_generator: false
estimators:
  normals: sobel
  intrinsics: retinex
  retinex_iterations: 40
  sobel_strength: 4.0
physics:
  renderer: lambert_phong
  ambient: 0.35
  light_intensity: 1.2
  phong_ks: 0.15
  phong_exponent: 16.0
  elevation_deg: [15.0, 60.0]
train:
  iterations: 500
  batch_size: 8
  optimizer: adam
  lr: 0.01
  lr_schedule: cosine       # to 0 at the last iteration
  alpha: [1.0, 2.0]
  truncation_psi: 1.0
  time_budget_minutes: 21   # wall-time cap (this CPU: 3 runs share 2 cores)
  checkpoint_every: 50
  log_every: 10
  sample_every: 250
loss:
  albedo: 1.0
  geometric: 0.1
  photometric: 1.0
  photometric_scale_invariant: true   # Retinex albedo has an arbitrary scale
  perceptual: 0.0
  distinction: 0.2
  diversity: 0.2
  magnitude: 0.01
  saturation: 1.0
  lighting: 0.0
output:
  out: runs/directions/impl1
