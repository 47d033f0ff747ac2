# Continuation of the embedded generator (how the bundled weights were finished): the same model
# and data as generator.yaml, warm-started from the weights that config produced, with a fresh
# optimiser, warm-up and a 95-minute cosine schedule on 1 CPU core:
#   python training/train_generator.py --config training/configs/generator_continue.yaml \
#          --out runs/generator_cont --init physlit_aug/assets/generator.safetensors
# Assets go to runs/generator_cont/assets (never over the bundled ones while it runs); copy them to
# physlit_aug/assets and retrain the direction banks (they belong to one generator).
seed: 0
device: auto            # auto (cuda when present) | cpu | cuda | cuda:N
threads: 1              # torch.set_num_threads (1: two processes share 2 cores without oversubscription)

data:
  pool_size: 3072       # pre-rendered latents (z ~ N(0, I)), cached in <out>/pool.pt
  refresh_per_step: 4   # pool entries replaced by fresh latents + renders every step
  supersample: 2        # targets rendered at 2x and box-filtered (anti-aliased)
  render_chunk: 16

model:
  resolution: 64
  w_dim: 128
  mapping_layers: 4
  mapping_lr_multiplier: 1.0
  channel_base: 3072    # channels min(channel_base / res, channel_max): 96 up to 32 px, 48 at 64 px
  channel_max: 96

train:
  steps: 20000          # the wall-time budget below is the binding limit
  batch_size: 8
  lr: 0.002
  beta1: 0.9
  beta2: 0.99
  warmup_steps: 50
  min_lr_fraction: 0.05
  ema_beta: 0.99
  checkpoint_every: 250
  log_every: 10
  eval_every: 250
  assets_every: 2000    # intermediate assets, overwritten at the end
  time_budget_minutes: 95   # cosine-anneal and stop by wall time (training steps only)

loss:
  l1_weight: 1.0
  ssim_weight: 0.5      # 1 - SSIM over 3 dyadic scales
  gradient_weight: 1.0  # L1 of image gradients over gradient_scales dyadic scales
  gradient_scales: 3

eval:
  num_latents: 64       # held-out latents (their own seeds) for PSNR / SSIM
  seed: 9000000

output:
  assets_dir: runs/generator_cont/assets
