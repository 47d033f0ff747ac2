# The purely latent baseline the seed compares against (StyLitGAN-style): K fixed W+ directions
# trained without physics (albedo consistency, distinction, diversity only), Adam.
#   python -m training.train_directions --config training/configs/stylitgan_baseline.yaml
name: stylitgan_baseline
seed: 0
device: auto
threads: 1
generator: null
method:
  kind: baseline
  num_directions: 8
  light_conditioned: false
  hidden_features: 64
  init_std: 0.05
  light_encoder: false
  train_generator: false
estimators:
  normals: bundled
  intrinsics: bundled
physics:
  renderer: sh_cook_torrance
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
  geometric: 0.0
  photometric: 0.0
  perceptual: 0.0
  distinction: 0.2
  diversity: 0.2
  magnitude: 0.0
  saturation: 0.0
  lighting: 0.0
output:
  out: runs/directions/stylitgan_baseline
