"""Train the bundled estimators: the depth + normals net and the intrinsics net.

    python -m training.train_estimators --config training/configs/estimators.yaml \\
        [--steps N] [--out DIR] [--device D] [--resume] [--assets-dir DIR] [--pool-dir DIR]
        [--init-from RUN/checkpoint.pt|ASSETS_DIR] [--nets both|depth|intrinsics]
        [--time-budget-minutes M]

Modules: :mod:`training.estimators_config` (the YAML config), :mod:`training.estimators_data`
(pools, crops, domain randomisation), :mod:`training.estimators_shapes` (procedural curved
shapes), :mod:`training.estimators_mitsuba` (path-traced shards), :mod:`training.estimators_losses`
(losses and the forward pass); this module runs the loop, validation and the assets.

Data: a pool of procedural rooms (:mod:`physlit_aug.scenes`, seeds ``data.train_seeds``, disjoint
from the validation and evaluation seeds), each rendered under ``data.lightings_per_room``
lightings, rendered once into float16 chunks under ``<out>/pool`` (a killed run keeps the chunks
it finished), plus procedural curved shapes (ellipsoids in front of planes, procedural textures,
SH + sun + lamp lighting with screen-space shadows) generated on the fly for
``data.shapes_fraction`` of every batch. The rooms are boxes only; the shapes teach curved
surfaces. Every sample is re-composed from its exact buffers (``radiance = albedo * shading +
specular``) with domain randomisation: crops and zoom, horizontal flips (normal x negated),
per-object albedo recolouring, exposure, white balance, gamma, saturation, contrast, blur, noise
and JPEG; optionally cameras with jittered pitch, roll and field of view (``data.camera_*``,
``data.fov_range``), natural-photo albedo textures (train split) mapped on the surfaces, vignetting,
and path-traced scenes (``data.mitsuba_dir``, ``data.mitsuba_fraction`` of every batch; shards that
the renderer adds while training runs join at the next ``data.mitsuba_refresh_steps``).

Losses: log-depth scale-invariant loss (Eigen et al. 2014) + multi-scale gradient matching
(Li & Snavely 2018); mean angular error of the normals; albedo scale-invariant MSE (Grosse et al.
2009) + a small absolute term; when ``loss.albedo_pair_weight > 0`` the room crops come in pairs
(the same crop, flip and recolouring under two of the room's lightings, each with its own
exposure, white balance and camera tone) and the albedos predicted for the two are pulled together
(scale-invariant MSE: the cross-illumination consistency of Li & Snavely 2018, "Learning
intrinsic image decomposition from watching the world"); log-shading scale-invariant loss + tint
L1; log reconstruction ``albedo * shading ~ diffuse image`` on unclipped pixels; optionally the
scale-and-shift-invariant disparity loss with gradient matching (MiDaS), the normals of the
predicted depth against the true normals and the gradient of the log albedo
(:mod:`training.estimators_losses`). Pixels without ground truth (``mask``) never count.
Both nets train together with one AdamW (linear warm-up, cosine decay); the intrinsics net
sees ground-truth, predicted (detached) or no normals.

Outputs in ``--out`` (default ``runs/estimators``): ``checkpoint.pt`` every
``train.checkpoint_every`` steps (``--resume`` continues from it, step counter included),
``train.csv`` and ``val.csv``, TensorBoard scalars under ``tb/`` when tensorboard is installed.
At the end the weights and ``bundled_estimators.json`` (data, steps, seed, metrics, config) go to
``output.assets_dir`` (``--assets-dir``).

Phases: ``--init-from`` starts a run from another run's weights (its ``checkpoint.pt``, or an
assets folder such as ``physlit_aug/assets``: the released nets) with a fresh optimizer and
schedule (a warm restart, Loshchilov & Hutter 2017), ``--nets`` trains one net with the other
frozen; the manifest lists every phase (nets, steps, seconds, and the data and loss settings it
ran with) and the total steps per net. Each net's gradient is clipped on its own. The
run stops at ``train.steps`` or after ``train.time_budget_minutes`` of training, whichever comes
first, the cosine schedule following whichever is ahead (on a shared CPU the step rate varies).

References:
    D. Eigen, C. Puhrsch, R. Fergus, NIPS 2014 (scale-invariant log loss).
    Z. Li, N. Snavely, "MegaDepth", CVPR 2018 (multi-scale gradient matching).
    Z. Li, N. Snavely, "Learning Intrinsic Image Decomposition from Watching the World", CVPR
    2018 (albedo consistency across illuminations).
    R. Grosse et al., "Ground truth dataset and baseline evaluations for intrinsic image
    algorithms", ICCV 2009 (scale-invariant MSE).
    R. Ranftl et al., "Towards Robust Monocular Depth Estimation: Mixing Datasets for Zero-shot
    Cross-dataset Transfer", TPAMI 2020 (scale-and-shift-invariant loss).
    J. Tobin et al., "Domain Randomization for Transferring Deep Neural Networks from Simulation
    to the Real World", IROS 2017.
    I. Loshchilov, F. Hutter, "SGDR: Stochastic Gradient Descent with Warm Restarts", ICLR 2017.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from physlit_aug.estimators.bundled import (
    DEPTH_WEIGHTS_FILE,
    INTRINSICS_WEIGHTS_FILE,
    MANIFEST_FILE,
    BundledDepth,
    BundledIntrinsics,
    load_net,
    save_net,
    sha256_file,
)
from physlit_aug.estimators.nets import SKY_HEAD, UNet, depth_net_config, intrinsic_net_config
from physlit_aug.physics.color import linear_to_srgb
from training.common import RunLog, pick_device, save_checkpoint
from training.config import ConfigError
from training.estimators_config import (
    TRAINABLE,
    AugmentConfig,
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    OutputConfig,
    TrainConfig,
    config_dict,
    load_config,
    validate_config,
)
from training.estimators_data import (
    Pool,
    build_pool,
    build_shapes_pool,
    build_texture_bank,
    compose_batch,
    pool_samples,
    render_chunk,
    sample_batch,
)
from training.estimators_losses import (
    Nets,
    angular_loss,
    compute_losses,
    gradient_matching_loss,
    scale_invariant_log_loss,
    scale_invariant_mse,
)
from training.estimators_mitsuba import MitsubaSource
from training.estimators_shapes import shapes_batch
from training.eval_estimators import EVAL_SEEDS, prediction_metrics, si_mse
from training.scalars import ScalarLog

MAX_BAD_STEPS = 20
"""Consecutive non-finite losses or gradients that abort the run (each one is skipped)."""


# --- validation ----------------------------------------------------------------------------------


def render_val_set(config: Config, cache_dir: Path, device: torch.device,
                   log: Callable[[str], None]) -> dict[str, Tensor]:
    """Validation rooms at the pool's size, cached: ``image`` under one lighting (the metrics'
    ground truth is for it) and ``image_other`` under a second (for the albedo's consistency
    across lightings)."""
    seeds = list(range(*config.data.val_seeds))
    pool = build_pool(seeds, 2, config.data.render_size, config.seed + 1,
                      config.data.render_batch, cache_dir, device, log)
    exposure = pool.exposure.float()[:, :, None, None, None]
    images = linear_to_srgb((exposure * pool.radiance.float()).clamp(0.0, 1.0))
    return {"image": images[:, 0], "image_other": images[:, 1], "depth": pool.depth.float(),
            "normals": pool.normals.float(), "albedo": pool.albedo.float(),
            "shading": pool.shading[:, 0].float() * exposure[:, 0]}


@torch.no_grad()
def validate(nets: Nets, val: dict[str, Tensor], device: torch.device) -> dict[str, float]:
    """Metrics of the nets through the inference path on the validation rooms, and
    ``albedo_pair_si_mse``: the scale-invariant MSE between the albedos of each room under its
    two lightings (0 for a decomposition that lighting does not change)."""
    nets.train(False)
    try:
        depth_estimator = BundledDepth(net=nets.depth)
        decomposer = BundledIntrinsics(net=nets.intrinsics)
        outputs = []
        for key in ("image", "image_other"):
            image = val[key].to(device)
            prediction = depth_estimator(image)
            assert prediction.normals is not None
            outputs.append((prediction, *decomposer(image, prediction.normals)))
        (prediction, albedo, shading), (_, albedo_other, _) = outputs
        assert prediction.normals is not None
        target = {key: value.to(device) for key, value in val.items()}
        metrics = prediction_metrics(prediction.depth, prediction.normals, albedo, shading,
                                     target)
        metrics["albedo_pair_si_mse"] = float(si_mse(albedo_other, albedo).mean())
        return metrics
    finally:
        nets.train(True)


# --- the run -------------------------------------------------------------------------------------


def progress(step: int, train_seconds: float, config: TrainConfig) -> float:
    """Fraction of the run done: by steps, or by the time budget when that comes first."""
    done = step / config.steps
    if config.time_budget_minutes > 0:
        done = max(done, train_seconds / (60.0 * config.time_budget_minutes))
    return min(1.0, done)


def lr_factor(step: int, done: float, config: TrainConfig) -> float:
    """Linear warm-up over ``warmup_steps``, then cosine decay to ``min_lr_fraction`` as
    ``done`` (:func:`progress`) goes from the end of the warm-up to 1."""
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    start = min(config.warmup_steps / config.steps, 0.5)
    fraction = min(1.0, max(0.0, (done - start) / (1.0 - start)))
    low = config.min_lr_fraction
    return low + (1.0 - low) * 0.5 * (1.0 + math.cos(math.pi * fraction))


def init_source(path: Path, device: torch.device) -> dict[str, Any]:
    """What ``--init-from`` starts from: a run's ``checkpoint.pt``, or an assets folder written
    by :func:`write_assets` (its weights, model config and phases; the last phase gets the
    manifest's data and loss settings when it does not record its own)."""
    if not path.is_dir():
        return dict(torch.load(path, weights_only=True, map_location=device))
    manifest_path = path / MANIFEST_FILE
    if not manifest_path.is_file():
        raise FileNotFoundError(f"--init-from: {path} is a folder without {MANIFEST_FILE}")
    manifest = json.loads(manifest_path.read_text())
    *earlier, last = manifest["phases"]
    last = {"data": manifest["config"]["data"], "loss": manifest["config"]["loss"], **last}
    return {"depth_net": load_net(path / DEPTH_WEIGHTS_FILE).state_dict(),
            "intrinsic_net": load_net(path / INTRINSICS_WEIGHTS_FILE).state_dict(),
            "model": manifest["config"]["model"], "phase": last, "lineage": earlier}


def write_assets(nets: Nets, assets_dir: Path, manifest: dict[str, Any]) -> None:
    """Weights (safetensors) and the manifest JSON, with the weights' SHA-256."""
    assets_dir.mkdir(parents=True, exist_ok=True)
    files = {DEPTH_WEIGHTS_FILE: nets.depth, INTRINSICS_WEIGHTS_FILE: nets.intrinsics}
    for name, net in files.items():
        save_net(net, assets_dir / name, extra={"trained_steps": str(manifest["steps"])})
        os.chmod(assets_dir / name, 0o644)  # package data: world-readable like the manifest
    manifest["files"] = {name: {"sha256": sha256_file(assets_dir / name),
                                "bytes": (assets_dir / name).stat().st_size} for name in files}
    (assets_dir / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def total_steps(phases: Sequence[dict[str, Any]]) -> dict[str, int]:
    """Steps each net was trained for, across the phases its current weights went through
    (newest first, back to the phase where it started from scratch).

    Example:
        >>> total_steps([{"nets": "both", "steps": 5, "fresh_nets": ["depth", "intrinsics"]},
        ...              {"nets": "depth", "steps": 3, "fresh_nets": []},
        ...              {"nets": "both", "steps": 2, "fresh_nets": ["depth"]}])
        {'depth': 2, 'intrinsics': 7}
    """
    totals = {}
    for name in ("depth", "intrinsics"):
        total = 0
        for phase in reversed(phases):
            if name in TRAINABLE[phase["nets"]]:
                total += int(phase["steps"])
            if name in phase.get("fresh_nets", ("depth", "intrinsics")):
                break
        totals[name] = total
    return totals


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m training.train_estimators",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="YAML config")
    parser.add_argument("--steps", type=int, default=None, help="override train.steps")
    parser.add_argument("--out", default="runs/estimators", help="run folder")
    parser.add_argument("--device", default=None, help="override device (auto|cpu|cuda[:N])")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    parser.add_argument("--assets-dir", default=None, help="override output.assets_dir")
    parser.add_argument("--pool-dir", default=None,
                        help="where the rendered pools are cached (default <out>/pool)")
    parser.add_argument("--init-from", default=None,
                        help="start both nets from another run's checkpoint.pt or from an assets "
                             "folder (e.g. physlit_aug/assets: the released nets) with a fresh "
                             "optimizer and schedule; recorded in the manifest's phases")
    parser.add_argument("--nets", default=None, choices=sorted(TRAINABLE),
                        help="override train.nets (which nets to train)")
    parser.add_argument("--time-budget-minutes", type=float, default=None,
                        help="override train.time_budget_minutes (0: steps only)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run training; returns the manifest written next to the weights."""
    args = parse_args(argv)
    config = load_config(args.config)
    if args.steps is not None:
        if args.steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {args.steps}")
        config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                       steps=args.steps))
    if args.device is not None:
        config = dataclasses.replace(config, device=args.device)
    if args.nets is not None:
        config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                       nets=args.nets))
    if args.time_budget_minutes is not None:
        config = dataclasses.replace(config, train=dataclasses.replace(
            config.train, time_budget_minutes=args.time_budget_minutes))
    if args.resume and args.init_from is not None:
        raise ConfigError("--resume and --init-from exclude each other")
    validate_config(config)
    if args.assets_dir is not None:
        config = dataclasses.replace(config, output=OutputConfig(assets_dir=args.assets_dir))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = RunLog(out)

    device = pick_device(config.device)
    if device.type == "cpu":
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    log(f"device {device}, threads {torch.get_num_threads()}, config {args.config}, out {out}")
    start_time = time.time()
    seeds = list(range(*config.data.train_seeds))
    pool_dir = Path(args.pool_dir) if args.pool_dir is not None else out / "pool"
    pool = build_pool(seeds, config.data.lightings_per_room, config.data.render_size,
                      config.seed, config.data.render_batch, pool_dir, device, log, config.data)
    shapes = build_shapes_pool(config.data.shapes_pool, min(config.data.render_size),
                               config.seed, config.data.render_batch, pool_dir, log)
    textures = build_texture_bank(config.data.photo_textures, config.seed)
    mitsuba = (MitsubaSource(config.data.mitsuba_dir, log, config.data.render_size)
               if config.data.mitsuba_fraction > 0.0 else None)
    if mitsuba is not None and mitsuba.pool is None:
        log(f"mitsuba: no shard in {config.data.mitsuba_dir} yet: rooms take its share until "
            "one appears")
    val = render_val_set(config, pool_dir, device, log)
    pool_seconds = time.time() - start_time
    log(f"pool ready: {pool.rooms} rooms x {pool.lightings} lightings, val {len(val['image'])}"
        f" rooms, {0 if textures is None else len(textures)} photo textures, "
        f"{0 if mitsuba is None else mitsuba.scenes} path-traced scenes ({pool_seconds:.0f} s)")

    nets = Nets(UNet(depth_net_config(config.model.depth_channels,
                                      sky=config.model.sky_head)).to(device),
                UNet(intrinsic_net_config(config.model.intrinsic_channels)).to(device),
                TRAINABLE[config.train.nets])
    # Earlier runs whose weights this one starts from (--init-from), oldest first.
    lineage: list[dict[str, Any]] = []
    fresh_nets = ["depth", "intrinsics"]
    if args.init_from is not None and not args.resume:
        source = init_source(Path(args.init_from), device)
        model = config_dict(config)["model"]
        loaded = []
        for name, key, field_name in (("depth", "depth_net", "depth_channels"),
                                      ("intrinsics", "intrinsic_net", "intrinsic_channels")):
            net = getattr(nets, name)
            expected = {k: tuple(v.shape) for k, v in net.state_dict().items()}
            # A sky head the source lacks starts fresh on the source's trunk.
            new_head = {k for k in expected if k.split(".")[1:2] == [SKY_HEAD]
                        and k not in source[key]}
            if {k: tuple(v.shape) for k, v in source[key].items()} != {
                    k: v for k, v in expected.items() if k not in new_head} or \
                    source["model"][field_name] != model[field_name]:
                log(f"--init-from: the {name} net differs in architecture: starts fresh")
                continue
            net.load_state_dict(source[key], strict=not new_head)
            if new_head:
                log(f"--init-from: the {name} net's sky head starts fresh")
            loaded.append(name)
        if not loaded:
            raise ConfigError("--init-from: no net of the checkpoint matches the config")
        # (checkpoints written before phases were recorded trained both nets)
        source_phase = source.get("phase") or {"nets": "both", "steps": int(source["step"]),
                                               "train_seconds": round(float(
                                                   source["train_seconds"]), 1)}
        source_phase.setdefault("fresh_nets", ["depth", "intrinsics"])
        lineage = [*source.get("lineage", []), source_phase]
        fresh_nets = [name for name in ("depth", "intrinsics") if name not in loaded]
        log(f"initialised {', '.join(loaded)} from {args.init_from} ({source_phase})")
    optimizer = torch.optim.AdamW(nets.parameters(), lr=config.train.lr,
                                  weight_decay=config.train.weight_decay)
    generator = torch.Generator().manual_seed(config.seed)
    step = 0
    elapsed_before = 0.0
    checkpoint_path = out / "checkpoint.pt"
    scalars = ScalarLog(out, log)
    if args.resume:
        if not checkpoint_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint_path}")
        state = torch.load(checkpoint_path, weights_only=True, map_location=device)
        if state["model"] != config_dict(config)["model"]:
            raise ConfigError("--resume: the checkpoint's model config differs from the config")
        nets.depth.load_state_dict(state["depth_net"])
        nets.intrinsics.load_state_dict(state["intrinsic_net"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        step = int(state["step"])
        elapsed_before = float(state["train_seconds"])
        lineage = list(state.get("lineage", []))
        fresh_nets = list(state.get("phase", {}).get("fresh_nets", fresh_nets))
        for name in ("train", "val"):
            scalars.truncate(name, step)
        log(f"resumed from {checkpoint_path} at step {step}")
    else:  # a fresh run starts fresh curves
        for name in ("train", "val"):
            scalars.truncate(name, 0)

    def phase() -> dict[str, Any]:
        return {"nets": config.train.nets, "steps": step, "fresh_nets": fresh_nets,
                "train_seconds": round(elapsed_before + time.time() - train_start, 1),
                "batch_size": config.train.batch_size, "crop_size": config.train.crop_size,
                "lr": config.train.lr, "data": config_dict(config)["data"],
                "loss": config_dict(config)["loss"]}

    def checkpoint() -> None:
        save_checkpoint(checkpoint_path, {
            "step": step, "depth_net": nets.depth.state_dict(),
            "intrinsic_net": nets.intrinsics.state_dict(), "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(), "model": config_dict(config)["model"],
            "train_seconds": elapsed_before + time.time() - train_start,
            "phase": phase(), "lineage": lineage})

    nets.train(True)
    train_start = time.time()
    running: dict[str, float] = {}
    running_count = 0
    bad_steps = 0
    last_val: dict[str, float] = {}
    while True:
        done = progress(step, elapsed_before + time.time() - train_start, config.train)
        if done >= 1.0:
            break
        for group in optimizer.param_groups:
            group["lr"] = config.train.lr * lr_factor(step, done, config.train)
        if mitsuba is not None and step % config.data.mitsuba_refresh_steps == 0:
            mitsuba.refresh()
        batch = {k: v.to(device) for k, v in sample_batch(
            pool, shapes, config, generator, None if mitsuba is None else mitsuba.pool,
            textures).items()}
        losses = compute_losses(nets, batch, config, generator)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        # Each net clipped on its own: one net's large gradient does not shrink the other's step.
        gradient_norms = [torch.nn.utils.clip_grad_norm_(nets.part_parameters(name), 5.0)
                          for name in nets.trainable]
        if not (torch.isfinite(losses["loss"]) and all(map(torch.isfinite, gradient_norms))):
            bad_steps += 1
            log(f"step {step + 1}: non-finite loss or gradient, skipped ({bad_steps} in a row)")
            if bad_steps >= MAX_BAD_STEPS:
                raise RuntimeError(f"{bad_steps} non-finite steps in a row; the last "
                                   f"checkpoint ({checkpoint_path}) is from before them")
            continue
        bad_steps = 0
        optimizer.step()
        step += 1
        for key, value in losses.items():
            running[key] = running.get(key, 0.0) + float(value.detach())
        running_count += 1
        finished = progress(step, elapsed_before + time.time() - train_start,
                            config.train) >= 1.0
        if step % config.train.log_every == 0 or finished:
            values = {k: v / running_count for k, v in running.items()}
            values["lr"] = optimizer.param_groups[0]["lr"]
            values["wall_s"] = elapsed_before + time.time() - train_start
            scalars.write("train", step, values)
            log(f"step {step}/{config.train.steps} loss {values['loss']:.4f} normals "
                f"{values['normals_median_deg']:.1f} deg depth {values['depth']:.4f} albedo "
                f"{values['albedo']:.4f} ({values['wall_s'] / max(step, 1):.2f} s/step)")
            running, running_count = {}, 0
        if step % config.train.eval_every == 0 or finished:
            last_val = validate(nets, val, device)
            scalars.write("val", step, last_val)
            log("val " + ", ".join(f"{k} {v:.4g}" for k, v in last_val.items()))
        if step % config.train.checkpoint_every == 0 or finished:
            checkpoint()
    train_seconds = elapsed_before + time.time() - train_start
    if not last_val:
        last_val = validate(nets, val, device)
    nets.train(False)
    manifest = {
        "format": "physlit_aug.bundled_estimators/1",
        "description": "BundledDepth (log depth + camera-frame normals) and BundledIntrinsics "
                       "(albedo + tinted shading) U-Nets, physlit_aug/estimators/bundled.py",
        "data": {"rooms": {"seeds": list(config.data.train_seeds),
                           "lightings_per_room": config.data.lightings_per_room,
                           "render_size": list(config.data.render_size),
                           "source": "physlit_aug.scenes sample_rooms / sample_room_lighting / "
                                     "render_room"},
                 "shapes": {"count": config.data.shapes_pool,
                            "fraction_of_batch": config.data.shapes_fraction,
                            "source": "training.estimators_shapes.shapes_batch (ellipsoids "
                                      "and planes, procedural textures, SH + sun + lamp)"},
                 "photo_textures": {"count": config.data.photo_textures,
                                    "split": "train",
                                    "source": "physlit_aug.scenes.photo_textures.texture_bank",
                                    "probability_per_object":
                                        config.augment.photo_texture_prob},
                 "cameras": {"pitch_deg": config.data.camera_pitch_deg,
                             "roll_deg": config.data.camera_roll_deg,
                             "fov_range": list(config.data.fov_range)},
                 "path_traced": {"folder": config.data.mitsuba_dir,
                                 "fraction_of_batch": config.data.mitsuba_fraction,
                                 "scenes_at_end": 0 if mitsuba is None else mitsuba.scenes,
                                 "source": "training/render_mitsuba.py (Mitsuba 3)"},
                 "validation_seeds": list(config.data.val_seeds),
                 "held_out_eval_seeds": [EVAL_SEEDS.start, EVAL_SEEDS.stop]},
        "steps": step,
        "total_steps": total_steps([*lineage, phase()]),
        "phases": [*lineage, phase()],
        "seed": config.seed,
        "metrics": {"validation_rooms": last_val},
        "config": config_dict(config),
        "training": {"device": str(device), "threads": torch.get_num_threads(),
                     "train_seconds": round(train_seconds, 1),
                     "pool_seconds_this_run": round(pool_seconds, 1),
                     "torch": torch.__version__, "python": platform.python_version(),
                     "command": "python -m training.train_estimators " + " ".join(
                         sys.argv[1:] if argv is None else list(argv))},
    }
    write_assets(nets, Path(config.output.assets_dir), manifest)
    log(f"wrote weights and {MANIFEST_FILE} to {config.output.assets_dir} "
        f"({train_seconds:.0f} s of training)")
    log.close()
    return manifest


if __name__ == "__main__":
    main()


__all__ = [
    "AugmentConfig", "Config", "ConfigError", "DataConfig", "LossConfig", "ModelConfig", "Nets",
    "OutputConfig", "Pool", "TrainConfig", "angular_loss", "build_pool", "build_shapes_pool",
    "compose_batch", "compute_losses", "gradient_matching_loss", "load_config", "lr_factor",
    "main", "pool_samples", "progress", "render_chunk", "sample_batch",
    "scale_invariant_log_loss", "scale_invariant_mse", "shapes_batch", "validate_config",
]
