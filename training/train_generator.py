"""Train the embedded StyleGAN2 generator so that ``G(z)`` renders the scene of ``z``.

    python training/train_generator.py --config training/configs/generator.yaml \\
        [--steps N] [--out DIR] [--device D] [--resume] [--init GENERATOR.safetensors]

Every latent has a ground-truth scene
(:func:`physlit_aug.latent.scene_latent.scene_from_latent`); the target of ``z`` is its
anti-aliased render (:func:`~physlit_aug.latent.scene_latent.latent_image`: rendered at
``data.supersample`` times the resolution, box-filtered down). Training is regression:

    L = w_l1 |G(z) - y|_1 + w_ssim (1 - SSIM_ms(G(z), y)) + w_grad sum_s |grad G(z)_s - grad y_s|_1

(images in ``[0, 1]``; SSIM over three dyadic scales, Wang et al. 2003; image gradients at
``loss.gradient_scales`` dyadic scales). The data is a pool of ``data.pool_size`` pre-rendered
latents; every step ``data.refresh_per_step`` of them are replaced by freshly drawn latents and
their renders, so the network sees new ``z`` throughout and generalises over the latent space
rather than memorising a fixed set. Adam with a linear warm-up and cosine decay (by steps or by
``train.time_budget_minutes`` of wall time, whichever ends first); an exponential moving average
of the weights (``G_ema``, Karras et al. 2018) is what gets saved. No adversarial stage.

Outputs in ``--out`` (default ``runs/generator``): ``pool.pt`` (the initial pool, reused by
``--resume``), ``checkpoint.pt`` every ``train.checkpoint_every`` steps (``--resume`` continues
from it, step counter included), ``train.csv`` and ``eval.csv``. Every
``train.assets_every`` steps and at the end, ``G_ema`` is written to ``output.assets_dir`` with
:func:`~physlit_aug.latent.loaders.save_generator` (``generator.safetensors`` + ``.json``), plus
``generator_manifest.json`` (data, steps, seed, metrics, config, scene fingerprint) and
``generator_samples.png`` (held-out rooms: each row one room under four lightings, generated
left of each exact render). Held-out metrics: PSNR and SSIM of ``G(z)`` against the render on
``eval.num_latents`` latents never used in training (seeds from ``eval.seed``), and the PSNR of
the mean training image as a trivial baseline.

``--init`` continues from a saved generator (the bundled one, say) when no checkpoint is at
hand: its weights, a fresh optimiser, warm-up and schedule; the manifest records its hash.

References:
    T. Karras, S. Laine, M. Aittala, J. Hellsten, J. Lehtinen, T. Aila, "Analyzing and Improving
    the Image Quality of StyleGAN", CVPR 2020 (the generator; Adam betas, EMA of G).
    T. Karras, T. Aila, S. Laine, J. Lehtinen, "Progressive Growing of GANs", ICLR 2018
    (moving average of the generator weights).
    Z. Wang, E. P. Simoncelli, A. C. Bovik, "Multiscale structural similarity for image quality
    assessment", Asilomar 2003.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import hashlib
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.latent import scene_latent
from physlit_aug.latent.inversion import multiscale_ssim_loss, ssim_map
from physlit_aug.latent.loaders import load_generator, save_generator, write_json_atomic
from physlit_aug.latent.stylegan2 import Generator, to_unit_range
from physlit_aug.metrics import psnr
from training.common import RunLog, load_validated, pick_device, save_checkpoint
from training.config import ConfigError, require

MANIFEST_NAME = "generator_manifest.json"
SAMPLES_NAME = "generator_samples.png"
WEIGHTS_NAME = "generator.safetensors"
GRID_ROOMS = 4
GRID_LIGHTINGS = 4
GRID_ZOOM = 2
GRID_SEED = 7_000_000
"""Seeds of the grid's rooms and lightings (disjoint from training and evaluation)."""
POOL_SEED_OFFSET = 1_000_003
MAX_WEIGHTS_MB = 15.0


# --------------------------------------------------------------------------------------------
# Configuration.


@dataclass(frozen=True)
class DataConfig:
    pool_size: int = 768
    refresh_per_step: int = 1
    supersample: int = 2
    render_chunk: int = 16


@dataclass(frozen=True)
class ModelConfig:
    resolution: int = 64
    w_dim: int = 128
    mapping_layers: int = 4
    mapping_lr_multiplier: float = 0.1
    channel_base: int = 2048
    channel_max: int = 64


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 0.002
    beta1: float = 0.9
    beta2: float = 0.99
    warmup_steps: int = 50
    min_lr_fraction: float = 0.05
    ema_beta: float = 0.99
    checkpoint_every: int = 50
    log_every: int = 10
    eval_every: int = 200
    assets_every: int = 300
    time_budget_minutes: float = 35.0


@dataclass(frozen=True)
class LossConfig:
    l1_weight: float = 1.0
    ssim_weight: float = 0.5
    gradient_weight: float = 1.0
    gradient_scales: int = 3


@dataclass(frozen=True)
class EvalConfig:
    num_latents: int = 64
    seed: int = 9_000_000


@dataclass(frozen=True)
class OutputConfig:
    assets_dir: str = "physlit_aug/assets"


@dataclass(frozen=True)
class Config:
    seed: int = 0
    device: str = "auto"
    threads: int = 2
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


def validate_config(config: Config) -> None:
    """Range checks; raises :class:`ConfigError` naming the key."""
    d, m, t, lo, e = config.data, config.model, config.train, config.loss, config.eval

    require(config.threads >= 1, f"threads must be >= 1, got {config.threads}")
    require(config.device == "auto" or config.device == "cpu"
            or config.device.startswith("cuda"), f"device must be auto, cpu or cuda[:N], got "
            f"{config.device!r}")
    require(d.pool_size >= t.batch_size, f"data.pool_size ({d.pool_size}) must be >= "
            f"train.batch_size ({t.batch_size})")
    require(0 <= d.refresh_per_step <= d.pool_size, "data.refresh_per_step must be in "
            f"[0, pool_size], got {d.refresh_per_step}")
    require(d.supersample >= 1 and d.render_chunk >= 1, "data.supersample and data.render_chunk "
            "must be >= 1")
    require(m.resolution >= 8 and m.resolution & (m.resolution - 1) == 0,
            f"model.resolution must be a power of two >= 8, got {m.resolution}")
    require(min(m.w_dim, m.mapping_layers, m.channel_base, m.channel_max) >= 1,
            "model sizes must be positive")
    require(m.mapping_lr_multiplier > 0, "model.mapping_lr_multiplier must be > 0")
    require(t.steps >= 1 and t.batch_size >= 1, "train.steps and train.batch_size must be >= 1")
    require(t.lr > 0 and 0 <= t.beta1 < 1 and 0 <= t.beta2 < 1, "train.lr > 0, betas in [0, 1)")
    require(0 < t.min_lr_fraction <= 1, "train.min_lr_fraction must be in (0, 1]")
    require(0 <= t.ema_beta < 1, "train.ema_beta must be in [0, 1)")
    require(min(t.checkpoint_every, t.log_every, t.eval_every, t.assets_every) >= 1,
            "train.checkpoint_every, log_every, eval_every, assets_every must be >= 1")
    require(t.time_budget_minutes >= 0, "train.time_budget_minutes must be >= 0")
    require(min(lo.l1_weight, lo.ssim_weight, lo.gradient_weight) >= 0,
            "loss weights must be >= 0")
    require(lo.gradient_scales >= 1, "loss.gradient_scales must be >= 1")
    require(e.num_latents >= 1, "eval.num_latents must be >= 1")


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config (unknown keys, wrong types and bad values are errors)."""
    return load_validated(Config, path, validate_config)


def config_dict(config: Config) -> dict[str, Any]:
    return dataclasses.asdict(config)


# --------------------------------------------------------------------------------------------
# Model, data, losses.


def build_generator(model: ModelConfig) -> Generator:
    """The StyleGAN2 of the embedded generator (``z_dim = scene_latent.Z_DIM``)."""
    return Generator(z_dim=scene_latent.Z_DIM, c_dim=0, w_dim=model.w_dim,
                     img_resolution=model.resolution, img_channels=3,
                     mapping_kwargs={"num_layers": model.mapping_layers,
                                     "lr_multiplier": model.mapping_lr_multiplier},
                     synthesis_kwargs={"channel_base": model.channel_base,
                                       "channel_max": model.channel_max})


def weights_megabytes(G: Generator) -> float:
    return sum(t.numel() * t.element_size() for t in G.state_dict().values()) / 1e6


def render_targets(z: Tensor, config: Config) -> Tensor:
    """Targets of ``z``: ``(B,3,R,R)`` uint8 anti-aliased renders of their scenes (CPU)."""
    image = scene_latent.latent_image(z.cpu(), size=config.model.resolution,
                                      supersample=config.data.supersample,
                                      chunk=config.data.render_chunk)
    return (image * 255.0).round().to(torch.uint8)


def to_float(images: Tensor, device: torch.device) -> Tensor:
    return images.to(device=device, dtype=torch.float32) / 255.0


def gradient_loss(x: Tensor, y: Tensor, scales: int) -> Tensor:
    """Mean L1 difference of horizontal and vertical finite differences over dyadic scales."""
    total = x.new_zeros(())
    for scale in range(scales):
        if scale:
            x, y = F.avg_pool2d(x, 2), F.avg_pool2d(y, 2)
        dx = (x[..., :, 1:] - x[..., :, :-1]) - (y[..., :, 1:] - y[..., :, :-1])
        dy = (x[..., 1:, :] - x[..., :-1, :]) - (y[..., 1:, :] - y[..., :-1, :])
        total = total + dx.abs().mean() + dy.abs().mean()
    return total / scales


def regression_losses(generated: Tensor, target: Tensor, loss: LossConfig) -> dict[str, Tensor]:
    """``total``, ``l1``, ``ssim`` (1 - multi-scale SSIM), ``gradient``; images in ``[0, 1]``."""
    parts = {"l1": (generated - target).abs().mean(),
             "ssim": multiscale_ssim_loss(generated, target),
             "gradient": gradient_loss(generated, target, loss.gradient_scales)}
    parts["total"] = (loss.l1_weight * parts["l1"] + loss.ssim_weight * parts["ssim"]
                      + loss.gradient_weight * parts["gradient"])
    return parts


def generate(G: Generator, z: Tensor, batch: int = 64) -> Tensor:
    """``G(z)`` in ``[0, 1]``, const noise, in chunks."""
    return torch.cat([to_unit_range(G(z[i:i + batch], noise_mode="const"))
                      for i in range(0, z.shape[0], batch)])


@torch.no_grad()
def evaluate(G: Generator, z: Tensor, targets: Tensor, mean_image: Tensor) -> dict[str, float]:
    """Held-out PSNR/SSIM of ``G(z)`` against the renders, and of the mean image (baseline)."""
    generated = generate(G, z).cpu()
    target = targets.float() / 255.0
    baseline = mean_image.expand_as(target)
    return {"psnr_db": float(psnr(generated, target).mean()),
            "ssim": float(ssim_map(generated, target).mean()),
            "l1": float((generated - target).abs().mean()),
            "mean_image_psnr_db": float(psnr(baseline, target).mean()),
            "mean_image_ssim": float(ssim_map(baseline, target).mean())}


def lr_factor(step: int, done: float, train: TrainConfig) -> float:
    """Linear warm-up over ``warmup_steps``, then cosine to ``min_lr_fraction`` as ``done -> 1``."""
    warm = min(1.0, (step + 1) / max(1, train.warmup_steps))
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(1.0, done)))
    return warm * (train.min_lr_fraction + (1.0 - train.min_lr_fraction) * cosine)


@torch.no_grad()
def update_ema(G_ema: Generator, G: Generator, beta: float) -> None:
    for p_ema, p in zip(G_ema.parameters(), G.parameters(), strict=True):
        p_ema.lerp_(p.detach(), 1.0 - beta)
    for b_ema, b in zip(G_ema.buffers(), G.buffers(), strict=True):
        b_ema.copy_(b)


# --------------------------------------------------------------------------------------------
# Sample grid and assets.


def grid_latents() -> Tensor:
    """Grid latents: ``GRID_ROOMS`` layouts, each under ``GRID_LIGHTINGS`` lightings (row-major)."""
    rooms = scene_latent.latent_seed_z(range(GRID_SEED, GRID_SEED + GRID_ROOMS))
    lights = scene_latent.latent_seed_z(range(GRID_SEED + 100, GRID_SEED + 100 + GRID_LIGHTINGS))
    z = rooms[:, None].repeat(1, GRID_LIGHTINGS, 1)
    z[:, :, scene_latent.LIGHTING_SLICE] = lights[None, :, scene_latent.LIGHTING_SLICE]
    return z.reshape(GRID_ROOMS * GRID_LIGHTINGS, scene_latent.Z_DIM)


def sample_grid(generated: Tensor, rendered: Tensor) -> Tensor:
    """Rows of rooms; per lighting a (generated | render) pair; a 2 px gap between pairs.

    Shape:
        ``(R*L,3,H,W)`` twice -> ``(3, R*(H+2), L*(2W+2))`` in ``[0, 1]``.
    """
    n, _, h, w = generated.shape
    gap = 2
    canvas = torch.ones(3, GRID_ROOMS * (h + gap), GRID_LIGHTINGS * (2 * w + gap))
    for index in range(n):
        row, col = divmod(index, GRID_LIGHTINGS)
        top, left = row * (h + gap), col * (2 * w + gap)
        canvas[:, top:top + h, left:left + w] = generated[index]
        canvas[:, top:top + h, left + w:left + 2 * w] = rendered[index]
    return canvas


def save_png(image: Tensor, path: Path, zoom: int = GRID_ZOOM) -> None:
    from PIL import Image  # only the trainer needs Pillow

    array = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    picture = Image.fromarray(array)
    picture = picture.resize((picture.width * zoom, picture.height * zoom), Image.NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    picture.save(path)


def write_assets(G_ema: Generator, assets_dir: Path, manifest: dict[str, Any],
                 grid: tuple[Tensor, Tensor]) -> None:
    """Weights + sidecar JSON (:func:`save_generator`), manifest and sample grid."""
    metrics = manifest["metrics"]
    training = {k: manifest[k] for k in ("data", "steps", "seed", "trainer", "scene_latent")}
    save_generator(G_ema.cpu(), assets_dir / WEIGHTS_NAME, training=training, metrics=metrics)
    G_ema.to(grid[0].device)
    write_json_atomic(assets_dir / MANIFEST_NAME, manifest)
    z, rendered = grid
    save_png(sample_grid(generate(G_ema, z).cpu(), rendered.float() / 255.0),
             assets_dir / SAMPLES_NAME)


# --------------------------------------------------------------------------------------------
# The run.


def warm_start(G: Generator, path: Path) -> dict[str, Any]:
    """Load the weights of the generator saved at ``path`` into ``G`` (same architecture, key
    for key, or a :class:`ConfigError` naming both); returns the manifest entry ``{path,
    sha256}`` of the weights file."""
    source = load_generator(path)
    theirs, ours = source.state_dict(), G.state_dict()
    mismatched = sorted(k for k in set(theirs) | set(ours)
                        if k not in theirs or k not in ours or theirs[k].shape != ours[k].shape)
    if mismatched:
        raise ConfigError(f"--init {path}: its generator does not match the config's model "
                          f"(e.g. {mismatched[0]}); {len(mismatched)} parameters differ")
    G.load_state_dict({k: v.to(ours[k].device) for k, v in theirs.items()})
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return {"path": str(path), "sha256": digest}


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="YAML config (unknown keys are errors)")
    parser.add_argument("--steps", type=int, default=None, help="override train.steps")
    parser.add_argument("--out", default="runs/generator", help="run folder")
    parser.add_argument("--device", default=None, help="override device (auto|cpu|cuda[:N])")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    parser.add_argument("--init", default=None,
                        help="start from the weights of a saved generator (ours: .safetensors + "
                             ".json, e.g. physlit_aug/assets/generator.safetensors) with a fresh "
                             "optimiser and schedule; ignored when --resume finds a checkpoint")
    return parser.parse_args(argv)


class CsvLog:
    """Append-only CSV with a fixed header; on resume rows after the checkpoint are dropped."""

    def __init__(self, path: Path, header: Sequence[str], resume_step: int | None) -> None:
        self.path, self.header = path, list(header)
        rows: list[dict[str, str]] = []
        if resume_step is not None and path.exists():
            with open(path) as handle:
                rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= resume_step]
        with open(path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.header)
            writer.writeheader()
            writer.writerows(rows)

    def write(self, values: dict[str, float | int]) -> None:
        with open(self.path, "a", newline="") as handle:
            csv.DictWriter(handle, fieldnames=self.header).writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in values.items()})


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run training; returns the final manifest."""
    args = parse_args(argv)
    config = load_config(args.config)
    if args.steps is not None:
        if args.steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {args.steps}")
        config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                       steps=args.steps))
    if args.device is not None:
        config = dataclasses.replace(config, device=args.device)
        validate_config(config)
    torch.set_num_threads(config.threads)
    device = pick_device(config.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    assets_dir = Path(config.output.assets_dir)
    log = RunLog(out)  # kept open for the whole run

    torch.manual_seed(config.seed)
    G = build_generator(config.model).to(device)
    size_mb = weights_megabytes(G)
    if size_mb > MAX_WEIGHTS_MB:
        raise ConfigError(f"model too large: {size_mb:.1f} MB of weights > {MAX_WEIGHTS_MB} MB")
    init: dict[str, Any] | None = None
    if args.init is not None and not (args.resume and (out / "checkpoint.pt").exists()):
        init = warm_start(G, Path(args.init))
        log(f"weights from {args.init} (sha256 {init['sha256'][:16]})")
    G_ema = copy.deepcopy(G).eval().requires_grad_(False)
    opt = torch.optim.Adam(G.parameters(), lr=config.train.lr,
                           betas=(config.train.beta1, config.train.beta2))
    log(f"device {device}, {config.threads} threads, weights {size_mb:.2f} MB, "
        f"channels {G.synthesis.channels}, z_dim {G.z_dim}, num_ws {G.num_ws}")

    # Held-out evaluation set and grid (never trained on: their own seeds).
    started = time.time()
    eval_z = scene_latent.latent_seed_z(range(config.eval.seed,
                                              config.eval.seed + config.eval.num_latents))
    eval_targets = render_targets(eval_z, config)
    grid_z = grid_latents()
    grid_targets = render_targets(grid_z, config)
    log(f"rendered {len(eval_z)} eval + {len(grid_z)} grid latents in "
        f"{time.time() - started:.0f} s")

    # The pool: z from the run's generator, rendered once and cached.
    checkpoint_path = out / "checkpoint.pt"
    pool_path = out / "pool.pt"
    resume = args.resume and checkpoint_path.exists()
    data_rng = torch.Generator().manual_seed(config.seed + POOL_SEED_OFFSET)
    step = 0
    train_seconds = 0.0
    if resume:
        state = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
        G.load_state_dict(state["G"])
        G_ema.load_state_dict(state["G_ema"])
        opt.load_state_dict(state["opt"])
        step, train_seconds = int(state["step"]), float(state["train_seconds"])
        pool_z, pool_images = state["pool_z"], state["pool_images"]
        data_rng.set_state(state["data_rng"])
        log(f"resumed from {checkpoint_path} at step {step}")
    elif pool_path.exists() and torch.load(pool_path, weights_only=True)["key"] == [
            config.seed, config.data.pool_size, config.model.resolution, config.data.supersample]:
        cached = torch.load(pool_path, weights_only=True)
        pool_z, pool_images = cached["z"], cached["images"]
        data_rng.set_state(cached["data_rng"])
        log(f"pool of {len(pool_z)} latents read from {pool_path}")
    else:
        started = time.time()
        pool_z = torch.randn(config.data.pool_size, scene_latent.Z_DIM, generator=data_rng)
        pool_images = render_targets(pool_z, config)
        torch.save({"key": [config.seed, config.data.pool_size, config.model.resolution,
                            config.data.supersample], "z": pool_z, "images": pool_images,
                    "data_rng": data_rng.get_state()}, pool_path)
        log(f"rendered a pool of {len(pool_z)} latents in {time.time() - started:.0f} s")
    mean_image = pool_images.float().mean(0, keepdim=True) / 255.0

    train_log = CsvLog(out / "train.csv", ["step", "seconds", "lr", "loss", "l1", "ssim",
                                           "gradient", "psnr_db"], step if resume else None)
    eval_log = CsvLog(out / "eval.csv", ["step", "seconds", "psnr_db", "ssim", "l1",
                                         "mean_image_psnr_db", "mean_image_ssim"],
                      step if resume else None)

    def manifest(metrics: dict[str, float]) -> dict[str, Any]:
        return {
            "name": "physlit_aug embedded generator",
            "data": {"source": "physlit_aug.latent.scene_latent.latent_image",
                     "pool_size": config.data.pool_size,
                     "refresh_per_step": config.data.refresh_per_step,
                     "supersample": config.data.supersample,
                     "latents_seen": config.data.pool_size + step * config.data.refresh_per_step,
                     "eval_seeds": [config.eval.seed, config.eval.seed + config.eval.num_latents]},
            "steps": step, "seed": config.seed,
            **({"init": init} if init is not None else {}),
            "train_seconds": round(train_seconds, 1),
            "metrics": metrics,
            "scene_latent": {"z_dim": scene_latent.Z_DIM,
                             "layout_dims": scene_latent.LAYOUT_DIMS,
                             "lighting_dims": scene_latent.LIGHTING_DIMS,
                             "fingerprint": scene_latent.scene_fingerprint(eval_z[:8]),
                             "fingerprint_seeds": [config.eval.seed, config.eval.seed + 8]},
            "trainer": {"script": "training/train_generator.py", "config": config_dict(config),
                        "device": str(device), "torch": torch.__version__,
                        "python": platform.python_version(),
                        "weights_mb": round(size_mb, 3)},
        }

    def checkpoint() -> None:
        state = {"G": G.state_dict(), "G_ema": G_ema.state_dict(), "opt": opt.state_dict(),
                 "step": step, "train_seconds": train_seconds, "pool_z": pool_z,
                 "pool_images": pool_images, "data_rng": data_rng.get_state()}
        save_checkpoint(checkpoint_path, state)

    def evaluate_and_log() -> dict[str, float]:
        metrics = evaluate(G_ema, eval_z.to(device), eval_targets, mean_image)
        eval_log.write({"step": step, "seconds": round(train_seconds, 1), **metrics})
        log(f"eval step {step}: PSNR {metrics['psnr_db']:.2f} dB (mean image "
            f"{metrics['mean_image_psnr_db']:.2f}), SSIM {metrics['ssim']:.3f}")
        return metrics

    def assets(metrics: dict[str, float]) -> None:
        write_assets(G_ema, assets_dir, manifest(metrics), (grid_z.to(device), grid_targets))
        log(f"assets written to {assets_dir} at step {step}")

    budget = config.train.time_budget_minutes * 60.0
    batch_rng = torch.Generator().manual_seed(config.seed + 17 + step)
    G.train()
    metrics: dict[str, float] = {}
    while step < config.train.steps:
        done = step / config.train.steps
        if budget > 0:
            done = max(done, train_seconds / budget)
        if done >= 1.0:
            log(f"time budget of {config.train.time_budget_minutes} min reached at step {step}")
            break
        tick = time.time()
        lr = config.train.lr * lr_factor(step, done, config.train)
        for group in opt.param_groups:
            group["lr"] = lr
        if config.data.refresh_per_step:  # fresh latents replace random pool entries
            fresh = torch.randn(config.data.refresh_per_step, scene_latent.Z_DIM,
                                generator=data_rng)
            slots = torch.randperm(len(pool_z), generator=data_rng)[:len(fresh)]
            pool_z[slots] = fresh
            pool_images[slots] = render_targets(fresh, config)
        index = torch.randperm(len(pool_z), generator=batch_rng)[:config.train.batch_size]
        z = pool_z[index].to(device)
        target = to_float(pool_images[index], device)
        generated = (G(z, noise_mode="const") + 1.0) * 0.5  # [0, 1], unclamped for gradients
        parts = regression_losses(generated, target, config.loss)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        parts = {k: v.detach() for k, v in parts.items()}
        opt.step()
        update_ema(G_ema, G, config.train.ema_beta)
        step += 1
        train_seconds += time.time() - tick
        if step % config.train.log_every == 0 or step == 1:
            with torch.no_grad():
                batch_psnr = float(psnr(generated.detach().clamp(0, 1), target).mean())
            train_log.write({"step": step, "seconds": round(train_seconds, 1), "lr": lr,
                             "loss": float(parts["total"]), "l1": float(parts["l1"]),
                             "ssim": float(parts["ssim"]), "gradient": float(parts["gradient"]),
                             "psnr_db": batch_psnr})
            log(f"step {step} ({train_seconds:.0f} s): loss {float(parts['total']):.4f} "
                f"L1 {float(parts['l1']):.4f} PSNR {batch_psnr:.2f} lr {lr:.2e}")
        if step % config.train.checkpoint_every == 0:
            checkpoint()
        if step % config.train.eval_every == 0:
            metrics = evaluate_and_log()
        if step % config.train.assets_every == 0:
            assets(metrics or evaluate_and_log())

    checkpoint()
    if step % config.train.eval_every or not metrics:
        metrics = evaluate_and_log()
    if step % config.train.assets_every:
        assets(metrics)
    log.close()
    return manifest(metrics)



if __name__ == "__main__":
    main()
