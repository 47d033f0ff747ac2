"""Learn lighting directions in a StyleGAN2 W+ space with physics losses (the seed's two systems
and the purely latent baseline).

    python -m training.train_directions --config training/configs/impl2.yaml \\
        [--iterations N] [--out DIR] [--device D] [--generator PATH] [--resume]
    torchrun --nproc_per_node=2 -m training.train_directions --config ...   # data parallel

Every iteration draws latents ``z``, generates ``I = G(w+)`` (frozen generator, unless
``method.train_generator``), estimates its scene under ``no_grad`` and builds physics targets;
then two differentiable edits are generated:

* **light branch** (``method.light_conditioned``, Implementation 2): a target lighting ``L`` is
  drawn from the product's lighting prior at ``physics.severity`` relative to the image's own
  (``PhysicsRelight.make_params``), the physics target ``I_phys`` is the product's relight of
  ``I`` under ``L`` (SH + lamp + sun, Cook-Torrance specular), and the edit is
  ``w+ + alpha Delta W+(L)`` with the bank's light-conditioned weights, read from what
  ``method.condition`` names: the target SH (``lighting``), the change of the whole lighting
  (``change``), or that change and where the physics target (at strength 1) changes the image
  (``shading``, :func:`physlit_aug.latent.directions.shading_change`).
* **direction branch** (all methods): one direction ``k`` per sample, ``w+ + alpha D_k``. In
  Implementation 1 each direction owns a fixed directional light ``L_k`` and its target is the
  Lambert/Phong render with Sobel normals and Retinex albedo (the seed, Sec. 4.3); with
  ``method.direction_targets`` (Implementation 2) direction ``k`` owns a fixed relative lighting
  change and its target is the product's relight by it.

Strength: ``alpha`` is drawn from ``train.alpha`` and an edit of strength ``alpha`` is paired with
``alpha / alpha_ref`` of its lighting change (``alpha_ref`` the middle of ``train.alpha``;
:func:`physlit_aug.lighting.scale_change`): rotation, stops, mireds and lamp/sun intensity in
proportion, so ``w+ + alpha_ref Delta W+(L)`` aims at ``L`` itself and weaker or stronger edits at
proportionally smaller or larger changes, never at one target for every strength.

Losses (``training/losses.py``; a term with weight 0 is not computed): albedo consistency,
geometric, photometric, perceptual (VGG with ``loss.vgg_weights``, LPIPS with
``loss.lpips_weights`` too, otherwise MS-SSIM + gradient; the log says which), distinction (a
small classifier names ``k`` from ``I_k - I``), diversity, magnitude of ``alpha Delta W+``,
saturation, and (``method.light_encoder``) the light encoder
``g(z) -> SH`` fitted to the image's own lighting: the distribution of ``g(z)`` is the learned
lighting prior saved with the bank. Beside the terms, not in the total, rows and validation report
``photometric_light``: the photometric term of the light-conditioned edits alone
(``photometric`` averages both branches); the bank's metrics carry both validation reductions.

Gradient flow: the estimators run under ``no_grad`` on images detached from the graph; the relit
intrinsics are formed so that gradients reach the edit through the relit image only
(``S_relit = lin(I_relit) / A``, albedo fixed: the seed's refinement with ``A`` fixed;
``A_relit = lin(I_relit) / S_est(I_relit)`` with the decomposer's shading detached). Only the
bank, the classifier, the light encoder and (if enabled) the generator get gradients.

Outputs in ``--out``: ``checkpoint.pt`` (resumable: ``--resume``), ``train.csv`` (+ TensorBoard
in ``tb/`` when installed), ``curves.png``, ``samples_alpha.png`` (alpha sweep with amplified
difference maps), ``samples_grid.png`` (direction x alpha), ``directions.safetensors`` + ``.json``
(the direction bank, bound to the generator, with training config, metrics and lighting prior),
``log.txt``; with ``method.train_generator`` also ``generator.safetensors`` (the fine-tuned
generator the bank belongs to).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch
import torch.distributed as dist
from torch import nn

from physlit_aug.latent.directions import generator_identity
from physlit_aug.latent.loaders import load_generator, save_generator
from training import losses
from training.common import RunLog, pick_device, save_checkpoint
from training.config import ConfigError, as_dict
from training.directions_config import (
    KINDS,
    RENDERERS,
    TERMS,
    Config,
    EstimatorConfig,
    LossConfig,
    MethodConfig,
    OutputConfig,
    PhysicsConfig,
    TrainConfig,
    learning_rate,
    load_config,
    loss_weights,
    validate_config,
)
from training.directions_model import (
    ALBEDO_FLOOR,
    DIAGNOSTICS,
    DIFFERENCE_GAIN,
    SHADING_FLOOR,
    DirectionClassifier,
    DirectionModel,
    LightEncoder,
    edit_losses,
    image_shading,
    trainable_parameters,
    validate,
)
from training.directions_outputs import (
    CONDITION_PRIOR_DRAWS,
    CURVE_TERMS,
    PRIOR_SAMPLES,
    condition_prior,
    gaussian_sh,
    lighting_prior,
    plot_curves,
    sample_grids,
    summarize,
)
from training.directions_targets import (
    VALIDATION_SEED,
    Estimators,
    direction_params,
    draw_batch,
    fixed_lights,
    lambert_phong,
    make_estimators,
    validation_batches,
)
from training.scalars import ScalarLog

__all__ = [
    "ALBEDO_FLOOR",
    "CONDITION_PRIOR_DRAWS",
    "CURVE_TERMS",
    "DIAGNOSTICS",
    "DIFFERENCE_GAIN",
    "KINDS",
    "PRIOR_SAMPLES",
    "RENDERERS",
    "SHADING_FLOOR",
    "TERMS",
    "VALIDATION_SEED",
    "Config",
    "ConfigError",
    "DirectionClassifier",
    "DirectionModel",
    "EstimatorConfig",
    "Estimators",
    "LightEncoder",
    "LossConfig",
    "MethodConfig",
    "OutputConfig",
    "PhysicsConfig",
    "TrainConfig",
    "apply_overrides",
    "as_dict",
    "build_perceptual",
    "condition_prior",
    "direction_params",
    "draw_batch",
    "edit_losses",
    "fixed_lights",
    "gaussian_sh",
    "image_shading",
    "lambert_phong",
    "learning_rate",
    "lighting_prior",
    "load_config",
    "loss_weights",
    "main",
    "make_estimators",
    "parse_args",
    "plot_curves",
    "sample_grids",
    "summarize",
    "trainable_parameters",
    "validate",
    "validate_config",
    "validation_batches",
]
"""The trainer's parts live in ``training/directions_*.py``; their names stay importable here."""


# --- the run ------------------------------------------------------------------------------------

def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="YAML config (unknown keys are errors)")
    parser.add_argument("--iterations", type=int, default=None, help="override train.iterations")
    parser.add_argument("--out", default=None, help="override output.out (the run folder)")
    parser.add_argument("--device", default=None, help="override device (auto|cpu|cuda[:N])")
    parser.add_argument("--generator", default=None,
                        help="generator checkpoint (.pkl/.pt/.safetensors); default: embedded")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    return parser.parse_args(argv)


def apply_overrides(config: Config, args: argparse.Namespace) -> Config:
    if args.iterations is not None:
        if args.iterations < 1:
            raise ConfigError(f"--iterations must be >= 1, got {args.iterations}")
        config = dataclasses.replace(config, train=dataclasses.replace(
            config.train, iterations=args.iterations))
    if args.out is not None:
        config = dataclasses.replace(config, output=OutputConfig(out=args.out))
    if args.device is not None:
        config = dataclasses.replace(config, device=args.device)
    if args.generator is not None:
        config = dataclasses.replace(config, generator=args.generator)
    validate_config(config)
    return config


def build_perceptual(config: Config, device: torch.device,
                     log: Callable[[str], None]) -> losses.Perceptual | None:
    if config.loss.perceptual <= 0:
        return None
    if config.loss.vgg_weights and config.loss.lpips_weights:
        from physlit_aug.latent.inversion import LPIPS

        log(f"perceptual loss: LPIPS, VGG16 features from {config.loss.vgg_weights} weighed by "
            f"the linear layers in {config.loss.lpips_weights}")
        metric = LPIPS(config.loss.vgg_weights, config.loss.lpips_weights).to(device)
        return lambda x, y: metric(x, y).mean()
    if config.loss.vgg_weights:
        from physlit_aug.latent.inversion import VGGPerceptualLoss

        log(f"perceptual loss: VGG16 features from {config.loss.vgg_weights}")
        return VGGPerceptualLoss(config.loss.vgg_weights).to(device).eval().requires_grad_(False)
    log("perceptual loss: multi-scale SSIM + gradient L1 (no local VGG weights given)")
    return None


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run (or resume) training; returns the final metrics."""
    args = parse_args(argv)
    config = apply_overrides(load_config(args.config), args)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = pick_device(config.device, local_rank)
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.set_num_threads(config.threads)
    out = Path(config.output.out)
    main_process = rank == 0
    if main_process:
        out.mkdir(parents=True, exist_ok=True)
    log = RunLog(out if main_process else None)

    torch.manual_seed(config.seed)
    G = load_generator(config.generator, device=device)
    model = DirectionModel(G, config).to(device)
    estimators = make_estimators(config, seed=config.seed + 1000 * rank)
    perceptual = build_perceptual(config, device, log)
    lights = fixed_lights(config) if config.physics.renderer == "lambert_phong" else None
    params = trainable_parameters(model)
    optimizer_cls = torch.optim.AdamW if config.train.optimizer == "adamw" else torch.optim.Adam
    optimizer = optimizer_cls(params, lr=config.train.lr, weight_decay=config.train.weight_decay)
    weights = loss_weights(config)
    gen = torch.Generator().manual_seed(config.seed * 1009 + rank)
    step, train_seconds = 0, 0.0
    history: list[dict[str, float]] = []
    validation: dict[str, dict[str, float]] = {}  # "first" (before training) and "last" scores
    checkpoint_path = out / "checkpoint.pt"
    if args.resume and checkpoint_path.exists():
        state = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, train_seconds = int(state["step"]), float(state["train_seconds"])
        gen.set_state(state["rng"][rank] if rank < len(state["rng"]) else state["rng"][0])
        history = [dict(zip(state["history_keys"], row, strict=True)) for row in state["history"]]
        validation = state.get("validation", {})
        log(f"resumed from {checkpoint_path} at iteration {step}")
    runner: nn.Module = model
    if world > 1:
        # Parameters a zero-weight term would leave without a gradient.
        unused = weights["distinction"] == 0 or (model.light_encoder is not None
                                                 and weights["lighting"] == 0)
        runner = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=unused, broadcast_buffers=False)
    log(f"{config.name}: {config.method.kind}, K={config.method.num_directions}, device "
        f"{device}, world {world}, generator {config.generator or 'embedded'} "
        f"(num_ws {G.num_ws}, w_dim {G.w_dim}, {G.img_resolution}px), terms "
        f"{[t for t in TERMS if weights[t] > 0]}")
    scalars = ScalarLog(out, log) if main_process else None
    if scalars is not None:  # drop rows a killed run wrote after its last checkpoint (or all)
        scalars.truncate("train", step)
        scalars.truncate("validation", step)

    def checkpoint() -> None:
        rngs = [gen.get_state()]
        if world > 1:
            gathered: list[Any] = [None] * world
            dist.all_gather_object(gathered, gen.get_state())
            rngs = gathered
        if not main_process:
            return
        keys = sorted({k for row in history for k in row})
        state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                 "step": step, "train_seconds": train_seconds, "rng": rngs,
                 "history_keys": keys, "validation": validation,
                 "history": [[row.get(k, float("nan")) for k in keys] for row in history]}
        save_checkpoint(checkpoint_path, state)

    held_out = validation_batches(model, estimators, config, lights, device) if (
        main_process and config.train.validation_batches) else []

    def score(label: str) -> None:
        if not held_out:
            return
        model.eval()
        values = validate(model, held_out, weights, perceptual)
        model.train()
        if label == "first":
            validation["first"] = values
        validation["last"] = values
        if scalars is not None:
            scalars.write("validation", step, values)
        log(f"validation at iteration {step}: " + ", ".join(
            f"{k} {v:.4f}" for k, v in values.items()))

    if step == 0:
        score("first")
    budget = config.train.time_budget_minutes * 60.0
    model.train()
    while step < config.train.iterations:
        if budget > 0 and train_seconds >= budget:
            log(f"time budget of {config.train.time_budget_minutes} min reached at {step}")
            break
        tick = time.time()
        lr = learning_rate(config.train, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        batch = draw_batch(model, estimators, config, gen, lights, device)
        batch["scale_invariant"] = config.loss.photometric_scale_invariant
        parts = runner(batch, weights, perceptual)
        optimizer.zero_grad(set_to_none=True)
        parts["total"].backward()
        optimizer.step()
        step += 1
        train_seconds += time.time() - tick
        if step % config.train.log_every == 0 or step == 1:
            values = {name: float(value.detach()) for name, value in parts.items()}
            history.append({"step": float(step), **values})
            if scalars is not None:
                scalars.write("train", step, {"seconds": train_seconds, "lr": lr,
                                              **values})
            log(f"iteration {step} ({train_seconds:.0f} s): " + ", ".join(
                f"{k} {v:.4f}" for k, v in values.items()))
        if step % config.train.checkpoint_every == 0:
            checkpoint()
        if main_process and step % config.train.sample_every == 0:
            sample_grids(model, config, out, device)
            score("during")
    if step % config.train.sample_every:
        score("last")
    checkpoint()
    metrics = summarize(history, config.method.num_directions)
    for name, value in validation.get("first", {}).items():
        metrics[f"val_{name}_first"] = value
    for name, value in validation.get("last", {}).items():
        metrics[f"val_{name}_last"] = value
    for name in ("photometric", *DIAGNOSTICS):
        if metrics.get(f"val_{name}_first", 0.0) > 0:
            metrics[f"val_{name}_reduction"] = (
                1.0 - metrics[f"val_{name}_last"] / metrics[f"val_{name}_first"])
    metrics["iterations"] = float(step)
    metrics["train_seconds"] = round(train_seconds, 1)
    if main_process:
        sample_grids(model, config, out, device)
        plot_curves(out / "train.csv", out / "curves.png")
        bank = model.bank
        if config.method.train_generator:  # the bank belongs to the fine-tuned generator
            save_generator(G, out / "generator.safetensors",
                           training={"script": "training/train_directions.py",
                                     "base": config.generator or "embedded"})
        bank.generator_identity = generator_identity(G)
        bank.training_config = {"config": as_dict(config), "script":
                                "training/train_directions.py", "world_size": world,
                                "torch": torch.__version__,
                                "python": platform.python_version(),
                                "fixed_lights": lights.tolist() if lights is not None else None}
        bank.metrics = metrics
        bank.lighting_prior = lighting_prior(model, config.seed + 99, device)
        bank.condition_prior = condition_prior(model, estimators, config, device)
        bank.save(out / "directions.safetensors")
        log(f"wrote {out / 'directions.safetensors'}; metrics {metrics}")
    log.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return metrics


if __name__ == "__main__":
    main()
