"""Train the bundled estimators: the depth + normals net and the intrinsics net.

    python -m training.train_estimators --config training/configs/estimators.yaml \\
        [--steps N] [--out DIR] [--device D] [--resume] [--assets-dir DIR] [--pool-dir DIR]
        [--init-from RUN/checkpoint.pt|ASSETS_DIR] [--nets both|depth|intrinsics]
        [--time-budget-minutes M]

Data: a pool of procedural rooms (:mod:`physlit_aug.scenes`, seeds ``data.train_seeds``, disjoint
from the validation and evaluation seeds), each rendered under ``data.lightings_per_room``
lightings, rendered once into float16 chunks under ``<out>/pool`` (a killed run keeps the chunks
it finished), plus procedural curved shapes (ellipsoids in front of planes, procedural textures,
SH + sun + lamp lighting with screen-space shadows) generated on the fly for
``data.shapes_fraction`` of every batch. The rooms are boxes only; the shapes teach curved
surfaces. Every sample is re-composed from its exact buffers (``radiance = albedo * shading +
specular``) with domain randomisation: crops and zoom, horizontal flips (normal x negated),
per-object albedo recolouring, exposure, white balance, gamma, saturation, contrast, blur, noise
and JPEG.

Losses: log-depth scale-invariant loss (Eigen et al. 2014) + multi-scale gradient matching
(Li & Snavely 2018); mean angular error of the normals; albedo scale-invariant MSE (Grosse et al.
2009) + a small absolute term; when ``loss.albedo_pair_weight > 0`` the room crops come in pairs
(the same crop, flip and recolouring under two of the room's lightings, each with its own
exposure, white balance and camera tone) and the albedos predicted for the two are pulled together
(scale-invariant MSE: the cross-illumination consistency of Li & Snavely 2018, "Learning
intrinsic image decomposition from watching the world"); log-shading scale-invariant loss + tint
L1; log reconstruction ``albedo * shading ~ diffuse image`` on unclipped pixels. Both nets train
together with one AdamW (linear warm-up, cosine decay); the intrinsics net sees ground-truth,
predicted (detached) or no normals.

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
    J. Tobin et al., "Domain Randomization for Transferring Deep Neural Networks from Simulation
    to the Real World", IROS 2017.
    I. Loshchilov, F. Hutter, "SGDR: Stochastic Gradient Descent with Warm Restarts", ICLR 2017.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.estimators.bundled import (
    DEPTH_WEIGHTS_FILE,
    INTRINSICS_WEIGHTS_FILE,
    MANIFEST_FILE,
    BundledDepth,
    BundledIntrinsics,
    UNet,
    decode_geometry,
    decode_intrinsics,
    depth_net_config,
    depth_net_input,
    intrinsic_net_config,
    load_net,
    normalize_input,
    ray_channels,
    save_net,
    sha256_file,
)
from physlit_aug.physics.color import kelvin_to_rgb, linear_to_srgb, luminance, srgb_to_linear
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.sh import sh_project_directional
from physlit_aug.physics.shading import diffuse_shading, specular_radiance
from physlit_aug.physics.shadows import screen_space_visibility
from physlit_aug.scenes import (
    auto_exposure,
    cat_lightings,
    render_room,
    sample_room_lighting,
    sample_rooms,
)
from training.config import ConfigError, parse_section, read_yaml
from training.eval_estimators import EVAL_SEEDS, prediction_metrics, si_mse
from training.scalars import ScalarLog

EPS = 1e-6
DEPTH_RANGE = (1e-2, 1e2)
"""Target depths are clamped to this range before the log (a guard against bad buffers)."""
LOG_FLOOR = 1e-4
"""Added before logs of shading and reconstruction (linear image units)."""
POOL_FORMAT = 1
MAX_OBJECTS = 256
"""Object ids are stored as uint8."""
SHAPES_MAX_OBJECTS = 6
SHAPES_MAX_DEPTH = 30.0
"""Planes met farther than this (grazing rays) count as missed: the far wall takes over."""
SHAPES_FAR_WALL = 12.0
SHAPES_FORMAT = 3
"""Version of :func:`shapes_batch` output in the shapes cache key (bump when it changes)."""
TRAINABLE = {"both": ("depth", "intrinsics"), "depth": ("depth",),
             "intrinsics": ("intrinsics",)}
"""``train.nets``: which nets a run trains (the others are frozen, in eval mode)."""
MAX_BAD_STEPS = 20
"""Consecutive non-finite losses or gradients that abort the run (each one is skipped)."""


# --- config --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataConfig:
    train_seeds: tuple[int, int] = (0, 256)
    lightings_per_room: int = 2
    render_size: tuple[int, int] = (128, 160)
    render_batch: int = 16
    val_seeds: tuple[int, int] = (500000, 500016)
    shapes_fraction: float = 0.3
    shapes_pool: int = 384


@dataclass(frozen=True)
class ModelConfig:
    depth_channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    intrinsic_channels: tuple[int, ...] = (16, 32, 64, 96)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 4000
    batch_size: int = 12
    crop_size: int = 96
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    min_lr_fraction: float = 0.05
    checkpoint_every: int = 50
    log_every: int = 10
    eval_every: int = 200
    time_budget_minutes: float = 35.0
    nets: str = "both"


@dataclass(frozen=True)
class LossConfig:
    normal_weight: float = 1.0
    depth_weight: float = 1.0
    depth_si_lambda: float = 0.85
    gradient_weight: float = 0.5
    albedo_weight: float = 4.0
    albedo_abs_weight: float = 0.5
    shading_weight: float = 0.5
    tint_weight: float = 1.0
    recon_weight: float = 0.25
    predicted_normals_prob: float = 0.5
    flat_normals_prob: float = 0.15
    albedo_pair_weight: float = 0.0


@dataclass(frozen=True)
class AugmentConfig:
    flip_prob: float = 0.5
    zoom_range: tuple[float, float] = (0.875, 1.5)
    exposure_stops: tuple[float, float] = (-1.5, 1.0)
    white_balance: float = 0.25
    recolor_prob: float = 0.5
    gamma_range: tuple[float, float] = (0.8, 1.25)
    saturation_range: tuple[float, float] = (0.6, 1.3)
    contrast_range: tuple[float, float] = (0.8, 1.2)
    noise_std_max: float = 0.03
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    jpeg_prob: float = 0.4
    jpeg_quality: tuple[int, int] = (30, 95)
    assumed_fov_prob: float = 0.5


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
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


def validate_config(config: Config) -> None:
    """Value checks across fields (ranges, disjoint seeds); raises :class:`ConfigError`."""
    d, t, a, lo = config.data, config.train, config.augment, config.loss

    def require(ok: bool, message: str) -> None:
        if not ok:
            raise ConfigError(message)

    require(d.train_seeds[0] < d.train_seeds[1], f"data.train_seeds empty: {d.train_seeds}")
    require(d.val_seeds[0] < d.val_seeds[1], f"data.val_seeds empty: {d.val_seeds}")
    for name, (lo_s, hi_s) in (("data.val_seeds", d.val_seeds),
                               ("evaluation seeds", (EVAL_SEEDS.start, EVAL_SEEDS.stop))):
        require(hi_s <= d.train_seeds[0] or lo_s >= d.train_seeds[1],
                f"data.train_seeds {d.train_seeds} overlap the {name} [{lo_s}, {hi_s})")
    require(d.lightings_per_room >= 1, "data.lightings_per_room must be >= 1")
    require(min(d.render_size) >= 16, f"data.render_size too small: {d.render_size}")
    require(d.render_batch >= 1, "data.render_batch must be >= 1")
    require(0.0 <= d.shapes_fraction <= 1.0, "data.shapes_fraction must be in [0, 1]")
    require(d.shapes_pool >= 1, "data.shapes_pool must be >= 1")
    require(t.time_budget_minutes >= 0.0, "train.time_budget_minutes must be >= 0")
    require(t.nets in TRAINABLE, f"train.nets must be one of {sorted(TRAINABLE)}, got {t.nets!r}")
    for name in ("depth_channels", "intrinsic_channels"):
        channels = getattr(config.model, name)
        require(2 <= len(channels) <= 5 and min(channels) >= 1,
                f"model.{name} must be 2 to 5 positive widths, got {channels}")
        require(t.crop_size % 2 ** len(channels) == 0,
                f"train.crop_size must be a multiple of 2**len(model.{name})")
    require(t.steps >= 1 and t.batch_size >= 1, "train.steps and train.batch_size must be >= 1")
    require(t.crop_size % 16 == 0 and t.crop_size >= 16,
            f"train.crop_size must be a multiple of 16, got {t.crop_size}")
    require(t.lr > 0 and t.checkpoint_every >= 1 and t.log_every >= 1 and t.eval_every >= 1,
            "train.lr, checkpoint_every, log_every, eval_every must be positive")
    require(0.0 < t.min_lr_fraction <= 1.0, "train.min_lr_fraction must be in (0, 1]")
    require(0.0 < a.zoom_range[0] <= a.zoom_range[1], f"augment.zoom_range {a.zoom_range}")
    require(1 <= a.jpeg_quality[0] <= a.jpeg_quality[1] <= 100,
            f"augment.jpeg_quality {a.jpeg_quality}")
    require(lo.albedo_pair_weight >= 0.0, "loss.albedo_pair_weight must be >= 0")
    rooms_per_batch = t.batch_size - round(t.batch_size * d.shapes_fraction)
    require(lo.albedo_pair_weight == 0.0 or (d.lightings_per_room >= 2 and rooms_per_batch >= 2),
            "loss.albedo_pair_weight > 0 needs data.lightings_per_room >= 2 and at least 2 "
            f"room crops per batch (got {d.lightings_per_room} lightings, {rooms_per_batch} "
            "room crops)")
    require(lo.predicted_normals_prob + lo.flat_normals_prob <= 1.0,
            "loss.predicted_normals_prob + loss.flat_normals_prob must be <= 1")
    for name in ("flip_prob", "recolor_prob", "blur_prob", "jpeg_prob", "assumed_fov_prob"):
        require(0.0 <= getattr(a, name) <= 1.0, f"augment.{name} must be in [0, 1]")


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config; unknown keys, wrong types and bad values are errors."""
    config = parse_section(Config, read_yaml(path))
    validate_config(config)
    return config


def config_dict(config: Config) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


# --- data: the room pool -------------------------------------------------------------------------


@dataclass
class Pool:
    """Pre-rendered rooms (float16 on the CPU): geometry per room, radiance per lighting."""

    depth: Tensor       # (N,1,H,W)
    normals: Tensor     # (N,3,H,W)
    albedo: Tensor      # (N,3,H,W)
    object_id: Tensor   # (N,1,H,W) uint8
    radiance: Tensor    # (N,L,3,H,W)
    shading: Tensor     # (N,L,3,H,W)
    exposure: Tensor    # (N,L) float32
    K: Tensor           # (N,3,3) float32 intrinsics at (H, W)

    @property
    def rooms(self) -> int:
        return int(self.depth.shape[0])

    @property
    def lightings(self) -> int:
        return int(self.radiance.shape[1])


def _pool_key(seeds: Sequence[int], lightings: int, size: tuple[int, int], seed: int) -> str:
    text = json.dumps({"format": POOL_FORMAT, "seeds": [seeds[0], seeds[-1], len(seeds)],
                       "lightings": lightings, "size": list(size), "seed": seed})
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _lighting_seed(seed: int, room: int, lighting: int) -> int:
    digest = hashlib.sha256(f"{seed}/{room}/{lighting}".encode()).digest()
    return int.from_bytes(digest[:7], "little")


def render_chunk(seeds: Sequence[int], lightings: int, size: tuple[int, int], seed: int,
                 device: torch.device) -> dict[str, Tensor]:
    """Render rooms under ``lightings`` lightings each (lighting ``k`` of room ``s`` is drawn from
    a generator seeded by ``(seed, s, k)`` so chunks do not depend on the batching)."""
    rooms = sample_rooms(list(seeds), size=size, device=device)
    radiance, shading, exposure = [], [], []
    geometry = None
    first = None
    for k in range(lightings):
        parts = []
        for s in seeds:
            generator = torch.Generator().manual_seed(_lighting_seed(seed, int(s), k))
            parts.append(sample_room_lighting(sample_rooms([s], size=(4, 4)), generator))
        lighting = cat_lightings(parts)
        out = render_room(rooms, lighting, geometry=geometry)
        geometry = out.geometry if geometry is None else geometry
        first = out if first is None else first
        radiance.append(out.radiance.half().cpu())
        shading.append(out.shading.half().cpu())
        exposure.append(out.exposure.float().cpu())
    assert first is not None
    return {"K": first.K.float().cpu(),
            "depth": first.depth.half().cpu(), "normals": first.normals.half().cpu(),
            "albedo": first.albedo.half().cpu(),
            "object_id": first.object_id.clamp(0, MAX_OBJECTS - 1).to(torch.uint8).cpu(),
            "radiance": torch.stack(radiance, 1), "shading": torch.stack(shading, 1),
            "exposure": torch.stack(exposure, 1)}


def _cached_chunks(folder: Path, count: int, make: Callable[[int], dict[str, Tensor]],
                   label: str, log: Callable[[str], None],
                   fill_K: Callable[[], Tensor] | None = None) -> Pool:
    """Load or make ``count`` chunks under ``folder``; each finished chunk is saved at once, so a
    killed run keeps what it rendered."""
    folder.mkdir(parents=True, exist_ok=True)
    chunks = []
    start = time.time()
    for index in range(count):
        path = folder / f"chunk_{index:04d}.pt"
        if path.is_file():
            chunks.append(torch.load(path, weights_only=True))
            continue
        chunk = make(index)
        tmp = path.with_suffix(".tmp")
        torch.save(chunk, tmp)
        os.replace(tmp, path)
        chunks.append(chunk)
        log(f"{label}: chunk {index + 1}/{count} ({time.time() - start:.0f} s)")
    keys = set.intersection(*(set(c) for c in chunks))
    merged = {key: torch.cat([c[key] for c in chunks]) for key in keys}
    if "K" not in merged and fill_K is not None:  # chunks cached before K was stored
        merged["K"] = fill_K()
    return Pool(**merged)


def build_pool(seeds: Sequence[int], lightings: int, size: tuple[int, int], seed: int,
               batch: int, cache_dir: Path, device: torch.device,
               log: Callable[[str], None]) -> Pool:
    """Render (or load the cached chunks of) the room pool."""
    folder = cache_dir / f"rooms_{_pool_key(seeds, lightings, size, seed)}"
    count = math.ceil(len(seeds) / batch)

    def make(index: int) -> dict[str, Tensor]:
        return render_chunk(seeds[index * batch:(index + 1) * batch], lightings, size, seed,
                            device)

    return _cached_chunks(folder, count, make, f"rooms ({len(seeds)} x {lightings} lightings)",
                          log, fill_K=lambda: sample_rooms(list(seeds), size=size).K.float())


def build_shapes_pool(total: int, size: int, seed: int, batch: int, cache_dir: Path,
                      log: Callable[[str], None]) -> Pool:
    """Pre-generate :func:`shapes_batch` samples (chunk ``i`` from its own seeded generator)."""
    # Chunk i depends on (seed, i, size, batch) only, so a larger pool reuses a smaller one's.
    key = hashlib.sha256(json.dumps({"format": POOL_FORMAT, "shapes": SHAPES_FORMAT,
                                     "size": size, "seed": seed,
                                     "batch": batch}).encode()).hexdigest()[:12]
    count = math.ceil(total / batch)

    def make(index: int) -> dict[str, Tensor]:
        generator = torch.Generator().manual_seed(_lighting_seed(seed, -1, index))
        n = min(batch, total - index * batch)
        raw = shapes_batch(n, size, generator)
        K = raw.pop("K").float()
        out = {k: (v.half() if v.is_floating_point() else v) for k, v in raw.items()}
        out["K"] = K
        out["radiance"], out["shading"] = out["radiance"][:, None], out["shading"][:, None]
        out["exposure"] = raw["exposure"].float()[:, None]
        return out

    return _cached_chunks(cache_dir / f"shapes_{key}", count, make, f"shapes ({total})", log)


# --- data: procedural shapes ----------------------------------------------------------------------


def _uniform(generator: torch.Generator, low: float, high: float, *shape: int) -> Tensor:
    return low + (high - low) * torch.rand(*shape, generator=generator)


def _random_rotation(generator: torch.Generator, count: int) -> Tensor:
    """Uniform random rotations ``(count,3,3)`` (QR of a Gaussian matrix, sign-fixed)."""
    q, r = torch.linalg.qr(torch.randn(count, 3, 3, generator=generator))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    det = torch.det(q)
    q[:, :, 0] = q[:, :, 0] * det[:, None]
    return q


NOISE_LATTICE = 32
NOISE_OCTAVES = 3


def lattice_noise(u: Tensor, v: Tensor, table: Tensor, index: Tensor) -> Tensor:
    """Fractal value noise in [0, 1]: smoothstep-interpolated random lattices, 3 octaves.

    Args:
        u, v: ``(N,)`` coordinates in lattice cells.
        table: ``(T, L, L)`` random values, one lattice per texture (wraps around).
        index: ``(N,)`` long, the texture of each coordinate.
    """
    size = table.shape[-1]
    flat = table.reshape(-1)
    total = torch.zeros_like(u)
    norm = 0.0
    for octave in range(NOISE_OCTAVES):
        scale, amplitude = 2.0**octave, 0.5**octave
        x, y = u * scale + 17.0 * octave, v * scale + 31.0 * octave
        ix, iy = torch.floor(x), torch.floor(y)
        fx, fy = x - ix, y - iy
        sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        ix, iy = ix.long() % size, iy.long() % size
        jx, jy = (ix + 1) % size, (iy + 1) % size
        base = index * size * size

        def at(row: Tensor, col: Tensor, base: Tensor = base) -> Tensor:
            return flat[base + row * size + col]

        bottom = at(iy, ix) + (at(iy, jx) - at(iy, ix)) * sx
        top = at(jy, ix) + (at(jy, jx) - at(jy, ix)) * sx
        total = total + amplitude * (bottom + (top - bottom) * sy)
        norm += amplitude
    return total / norm


def _random_colors(generator: torch.Generator, *shape: int) -> Tensor:
    """Linear albedo colours: a random hue mixed with grey at random saturation and value."""
    base = torch.rand(*shape, 3, generator=generator)
    grey = base.mean(-1, keepdim=True)
    saturation = torch.rand(*shape, 1, generator=generator)
    value = _uniform(generator, 0.08, 0.9, *shape, 1)
    rgb = grey + saturation * (base - grey)
    rgb = rgb / rgb.amax(-1, keepdim=True).clamp_min(EPS) * value
    return srgb_to_linear(rgb.clamp(0.0, 1.0))


def shapes_batch(count: int, size: int, generator: torch.Generator) -> dict[str, Tensor]:
    """Ellipsoids in front of one or two planes, textured and lit; exact buffers.

    Returns the fields of a pool sample at ``(size, size)``: depth, normals, albedo, object_id,
    radiance, shading (``(B,C,H,W)``), exposure ``(B,)`` and the intrinsics ``K`` ``(B,3,3)``.
    """
    height = width = size
    fov = _uniform(generator, 35.0, 85.0, count)
    K = intrinsics_from_fov(fov, height, width)
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                          torch.arange(width, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None],
                        (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None],
                        torch.ones(count, height, width)], dim=1)  # z = 1: t is z-depth
    inf = torch.full((count, 1, height, width), float("inf"))
    depth, normals = inf.clone(), torch.zeros(count, 3, height, width)
    object_id = torch.zeros(count, 1, height, width, dtype=torch.long)
    local = torch.zeros(count, 3, height, width)

    # Background planes: a wall-like plane and, half of the time, a floor-like one.
    for plane in range(2):
        normal = torch.randn(count, 3, generator=generator) * 0.35
        normal[:, 2] = -1.0
        if plane == 1:
            normal = torch.stack([normal[:, 0] * 0.3, -torch.ones(count),
                                  normal[:, 2] * 0.6], 1)
        normal = normal / normal.norm(dim=1, keepdim=True)
        anchor = torch.stack([torch.zeros(count), _uniform(generator, 0.6, 1.5, count),
                              _uniform(generator, 2.5, 9.0, count)], 1)
        if plane == 0:
            anchor[:, 1] = 0.0
        denominator = (normal[:, :, None, None] * rays).sum(1, keepdim=True)
        t = (normal * anchor).sum(1)[:, None, None, None] / denominator.clamp(max=-EPS)
        keep = (t > 0) & (t < depth) & (t < SHAPES_MAX_DEPTH)
        if plane == 1:
            keep &= (torch.rand(count, generator=generator) < 0.5)[:, None, None, None]
        depth = torch.where(keep, t, depth)
        normals = torch.where(keep, normal[:, :, None, None].expand_as(normals), normals)
        object_id = torch.where(keep, torch.full_like(object_id, plane), object_id)
        local = torch.where(keep, rays * t, local)

    # Ellipsoids: |S^-1 R^T (p - c)| = 1, normal ~ R S^-2 R^T (p - c).
    objects = torch.randint(1, SHAPES_MAX_OBJECTS + 1, (count,), generator=generator)
    for index in range(SHAPES_MAX_OBJECTS):
        z = _uniform(generator, 1.2, 6.0, count)
        half_w = z * (width / 2.0) / K[:, 0, 0]
        centre = torch.stack([_uniform(generator, -1.0, 1.0, count) * half_w,
                              _uniform(generator, -1.0, 1.0, count) * half_w, z], 1)
        radius = z * _uniform(generator, 0.08, 0.35, count)
        axes = radius[:, None] * _uniform(generator, 0.4, 1.0, count, 3)
        spheres = torch.rand(count, generator=generator) < 0.35
        axes = torch.where(spheres[:, None], radius[:, None].expand(-1, 3), axes)
        rotation = _random_rotation(generator, count)
        to_local = rotation.transpose(1, 2) / axes[:, :, None]  # S^-1 R^T
        origin = torch.einsum("bij,bj->bi", to_local, -centre)[:, :, None, None]
        direction = torch.einsum("bij,bjhw->bihw", to_local, rays)
        a = (direction * direction).sum(1, keepdim=True)
        b = (origin * direction).sum(1, keepdim=True)
        c = (origin * origin).sum(1, keepdim=True) - 1.0
        disc = b * b - a * c
        t = (-b - disc.clamp_min(0.0).sqrt()) / a
        keep = (disc > 0) & (t > 0.05) & (t < depth) & (index < objects)[:, None, None, None]
        local_point = origin + direction * t
        gradient = torch.einsum("bij,bjhw->bihw", to_local.transpose(1, 2), local_point)
        gradient = gradient / gradient.norm(dim=1, keepdim=True).clamp_min(EPS)
        depth = torch.where(keep, t, depth)
        normals = torch.where(keep, gradient, normals)
        object_id = torch.where(keep, torch.full_like(object_id, 2 + index), object_id)
        local = torch.where(keep, local_point * radius[:, None, None, None], local)

    # Rays that escaped both planes (or met them beyond SHAPES_MAX_DEPTH): a far wall.
    escaped = ~torch.isfinite(depth)
    depth = torch.where(escaped, torch.full_like(depth, SHAPES_FAR_WALL), depth)
    normals = torch.where(escaped, torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
                          .expand_as(normals), normals)
    points = rays * depth
    local = torch.where(escaped, points, local)
    # Facing the camera (the ellipsoid gradient can point away at silhouettes numerically).
    flip = (normals * points).sum(1, keepdim=True) > 0
    normals = torch.where(flip, -normals, normals)

    # Materials: two colours per object mixed by fbm noise, spots or stripes.
    slots = SHAPES_MAX_OBJECTS + 2
    color_a = _random_colors(generator, count, slots)
    color_b = _random_colors(generator, count, slots)
    kind = torch.randint(0, 4, (count, slots), generator=generator)
    frequency = _uniform(generator, 1.0, 8.0, count, slots)
    table = torch.rand(count * slots, NOISE_LATTICE, NOISE_LATTICE, generator=generator)
    flat_id = object_id[:, 0]
    batch_index = torch.arange(count)[:, None, None].expand_as(flat_id)

    def per_pixel(values: Tensor) -> Tensor:
        return values[batch_index, flat_id]

    freq = per_pixel(frequency)
    uu = (local[:, 0] + 0.7 * local[:, 2]) * freq
    vv = (local[:, 1] - 0.4 * local[:, 2]) * freq
    texture = batch_index * slots + flat_id
    noise = lattice_noise(uu.reshape(-1), vv.reshape(-1), table,
                          texture.reshape(-1)).view_as(uu)
    kinds = per_pixel(kind)
    mix = torch.where(kinds == 0, noise, torch.zeros_like(noise))
    mix = torch.where(kinds == 1, (noise > 0.55).float(), mix)
    mix = torch.where(kinds == 2, (torch.sin(uu * 3.0) > 0.3).float(), mix)
    mix = torch.where(kinds == 3, 0.15 * noise, mix)  # nearly plain
    a_col = per_pixel(color_a).permute(0, 3, 1, 2)
    b_col = per_pixel(color_b).permute(0, 3, 1, 2)
    albedo = a_col + (b_col - a_col) * mix[:, None]
    roughness = per_pixel(_uniform(generator, 0.15, 1.0, count, slots))[:, None]
    f0 = per_pixel(torch.where(torch.rand(count, slots, generator=generator) < 0.6,
                               torch.full((count, slots), 0.04),
                               torch.zeros(count, slots)))[:, None].expand(-1, 3, -1, -1)

    # Lighting: sky-like SH + a sun (screen-space shadows) + sometimes a point lamp.
    sky_direction = torch.randn(count, 3, generator=generator)
    sky_direction[:, 1] = -sky_direction[:, 1].abs() - 0.5  # mostly from above (-y is up)
    sky_direction = sky_direction / sky_direction.norm(dim=1, keepdim=True)
    sky_color = kelvin_to_rgb(_uniform(generator, 4000.0, 11000.0, count)).float()
    ambient = _uniform(generator, 0.05, 0.6, count)[:, None] * sky_color
    sh = sh_project_directional(sky_direction, ambient * math.pi * _uniform(
        generator, 0.3, 1.0, count)[:, None])
    sh[:, 0] = sh[:, 0] + ambient * math.sqrt(4.0 * math.pi) * 0.5  # uniform part: L00
    sun_direction = torch.randn(count, 3, generator=generator)
    sun_direction[:, 2] = -sun_direction[:, 2].abs() - 0.2  # toward the camera side
    sun_direction = sun_direction / sun_direction.norm(dim=1, keepdim=True)
    sun_color = kelvin_to_rgb(_uniform(generator, 2700.0, 6500.0, count)).float()
    sun_power = _uniform(generator, 1.0, 6.0, count) * (torch.rand(count, generator=generator)
                                                        < 0.85).float()
    sun = DirectionalLights(direction=sun_direction[:, None],
                            irradiance=(sun_power[:, None] * sun_color)[:, None])
    lamp_position = torch.stack([_uniform(generator, -2.0, 2.0, count),
                                 _uniform(generator, -2.0, 0.5, count),
                                 _uniform(generator, 0.0, 3.0, count)], 1)
    lamp_color = kelvin_to_rgb(_uniform(generator, 2500.0, 4000.0, count)).float()
    lamp_power = _uniform(generator, 0.5, 4.0, count) * (torch.rand(count, generator=generator)
                                                        < 0.4).float()
    lamp = PointLights(position=lamp_position[:, None],
                       intensity=(lamp_power[:, None] * lamp_color)[:, None])
    lighting = Lighting(sh=sh, point_lights=lamp, directional_lights=sun)
    sun_visible = screen_space_visibility(points, depth, K, sun_direction[:, :, None, None],
                                          torch.full((count, 1, 1, 1), 6.0), steps=16)
    visibility = torch.cat([torch.ones_like(sun_visible), sun_visible], dim=1)
    shading = diffuse_shading(normals, lighting, points, visibility)
    specular = specular_radiance(normals, points, lighting, roughness, f0, visibility)
    radiance = albedo * shading + specular
    return {"depth": depth, "normals": normals, "albedo": albedo,
            "object_id": object_id.to(torch.uint8), "radiance": radiance, "shading": shading,
            "exposure": auto_exposure(radiance), "K": K}


# --- data: sampling and domain randomisation -----------------------------------------------------


def _crop_resize(x: Tensor, top: int, left: int, side: int, size: int, mode: str) -> Tensor:
    patch = x[:, :, top:top + side, left:left + side].float()
    if side == size:
        return patch
    if mode == "nearest":
        return F.interpolate(patch, size=(size, size), mode="nearest")
    return F.interpolate(patch, size=(size, size), mode="bilinear", align_corners=False,
                         antialias=side > size)


def pool_samples(pool: Pool, count: int, config: Config, generator: torch.Generator,
                 pairs: bool = False) -> dict[str, Tensor]:
    """``count`` random crops (random room, lighting, zoom and position) of the pool.

    With ``pairs`` the second half repeats the first half's crops under another of the room's
    lightings; ``partner`` (``(count,)`` long) holds, for such a repeat, the index of the crop it
    repeats, and -1 elsewhere (:func:`compose_batch` gives partners the same flip and
    recolouring)."""
    size = config.train.crop_size
    height, width = pool.depth.shape[-2:]
    zoom_low, zoom_high = config.augment.zoom_range
    assumed = intrinsics_from_fov(DEFAULT_FOV_DEG, height, width)
    first = count // 2 if pairs else count  # the crops that get a partner (pairs) or all
    crops = []
    for _ in range(first + (count % 2 if pairs else 0)):
        room = int(torch.randint(pool.rooms, (1,), generator=generator))
        light = int(torch.randint(pool.lightings, (1,), generator=generator))
        zoom = float(_uniform(generator, zoom_low, zoom_high, 1))
        side = round(size / zoom * min(height, width) / 128)
        side = max(8, min(side, height, width))
        top = int(torch.randint(height - side + 1, (1,), generator=generator))
        left = int(torch.randint(width - side + 1, (1,), generator=generator))
        # The rays the net is told: the true camera's, or (as at inference, where the camera is
        # unknown) those of the default field of view.
        use_true = float(torch.rand(1, generator=generator)) >= config.augment.assumed_fov_prob
        crops.append((room, light, side, top, left, use_true))
    partner = [-1] * len(crops)
    if pairs:  # the partners, after the odd one out when count is odd
        for index in range(first):
            room, light, side, top, left, use_true = crops[index]
            other = int(torch.randint(pool.lightings - 1, (1,), generator=generator))
            crops.append((room, other + (other >= light), side, top, left, use_true))
            partner.append(index)
    fields: dict[str, list[Tensor]] = {k: [] for k in ("depth", "normals", "albedo", "object_id",
                                                       "radiance", "shading", "exposure",
                                                       "rays")}
    for room, light, side, top, left, use_true in crops:
        maps = {"depth": pool.depth[room:room + 1], "normals": pool.normals[room:room + 1],
                "albedo": pool.albedo[room:room + 1],
                "radiance": pool.radiance[room:room + 1, light],
                "shading": pool.shading[room:room + 1, light]}
        for key, value in maps.items():
            fields[key].append(_crop_resize(value, top, left, side, size, "bilinear"))
        fields["object_id"].append(_crop_resize(pool.object_id[room:room + 1].float(), top, left,
                                                side, size, "nearest").to(torch.uint8))
        fields["exposure"].append(pool.exposure[room:room + 1, light])
        K = pool.K[room:room + 1] if use_true else assumed
        fields["rays"].append(_crop_resize(ray_channels(K.float(), height, width), top, left,
                                           side, size, "bilinear"))
    out = {key: torch.cat(values) for key, values in fields.items()}
    out["normals"] = out["normals"] / out["normals"].norm(dim=1, keepdim=True).clamp_min(EPS)
    out["partner"] = torch.tensor(partner, dtype=torch.long)
    return out


def _gaussian_blur(image: Tensor, sigma: float) -> Tensor:
    radius = max(1, math.ceil(2.5 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    channels = image.shape[1]
    padded = F.pad(image, (radius, radius, radius, radius), mode="reflect")
    out = F.conv2d(padded, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
    return F.conv2d(out, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)


def _jpeg(image: Tensor, quality: int) -> Tensor:
    """JPEG round trip of a ``(3,H,W)`` image in [0, 1] (Pillow's encoder, 4:2:0 chroma)."""
    import io

    import numpy as np
    from PIL import Image

    array = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="JPEG", quality=quality)
    decoded = np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))
    return torch.from_numpy(decoded.copy()).permute(2, 0, 1).float() / 255.0


def compose_batch(raw: dict[str, Tensor], config: Config, generator: torch.Generator,
                  recolor: bool) -> dict[str, Tensor]:
    """Domain randomisation of exact buffers -> network input and targets.

    Returns ``image`` (sRGB, what the nets see), ``normals``, ``log_depth``, ``albedo``,
    ``shading`` (image units, 3 channels), ``diffuse`` (``albedo * shading``), ``unclipped`` and
    ``partner`` (from ``raw`` when given, else all -1). A crop with a partner takes the
    partner's flip and recolouring (the same surfaces); its exposure, white balance and camera
    tone are its own.
    """
    aug = config.augment
    count = raw["depth"].shape[0]
    partner = raw.get("partner", torch.full((count,), -1, dtype=torch.long))
    source = torch.where(partner >= 0, partner, torch.arange(count))
    normals, depth = raw["normals"].float(), raw["depth"].float()
    albedo, shading = raw["albedo"].float(), raw["shading"].float()
    radiance, object_id = raw["radiance"].float(), raw["object_id"].long()
    rays = raw["rays"].float() if "rays" in raw else ray_channels(
        raw["K"].float(), *raw["depth"].shape[-2:])
    flip = (torch.rand(count, generator=generator) < aug.flip_prob)[source]
    if bool(flip.any()):
        def flipped(x: Tensor) -> Tensor:
            return torch.where(flip[:, None, None, None], x.flip(-1), x)

        normals, depth, albedo = flipped(normals), flipped(depth), flipped(albedo)
        shading, radiance, object_id = flipped(shading), flipped(radiance), flipped(object_id)
        rays = flipped(rays)
        # A mirrored image is the view of a mirrored camera: x of normals and rays changes sign.
        normals = torch.cat([torch.where(flip[:, None, None, None], -normals[:, :1],
                                         normals[:, :1]), normals[:, 1:]], dim=1)
        rays = torch.cat([torch.where(flip[:, None, None, None], -rays[:, :1], rays[:, :1]),
                          rays[:, 1:]], dim=1)
    specular = (radiance - albedo * shading).clamp_min(0.0)
    if recolor:
        gains = torch.exp(0.45 * torch.randn(count, MAX_OBJECTS, 3, generator=generator))
        apply = (torch.rand(count, generator=generator) < aug.recolor_prob).float()
        gains = (1.0 + apply[:, None, None] * (gains - 1.0))[source]
        batch_index = torch.arange(count)[:, None, None].expand_as(object_id[:, 0])
        per_pixel = gains[batch_index, object_id[:, 0]].permute(0, 3, 1, 2)
        albedo = (albedo * per_pixel).clamp(0.0, 0.95)
    stops = _uniform(generator, *aug.exposure_stops, count)
    exposure = raw["exposure"].float() * torch.pow(2.0, stops)
    red_blue = _uniform(generator, -aug.white_balance, aug.white_balance, count)
    green = 0.05 * torch.randn(count, generator=generator)
    balance = torch.exp(torch.stack([red_blue, green, -red_blue], 1))
    balance = balance / luminance(balance[:, :, None, None]).view(count, 1)
    scale = (exposure[:, None] * balance)[:, :, None, None]
    shading_image = shading * scale
    diffuse = albedo * shading_image
    linear = diffuse + specular * scale
    unclipped = (linear.amax(dim=1, keepdim=True) < 1.0) & (specular.amax(1, keepdim=True)
                                                             * exposure[:, None, None, None]
                                                             < 0.05)
    image = linear_to_srgb(linear.clamp(0.0, 1.0))

    # Camera-like tone changes on the encoded image (targets unchanged: robustness only).
    gamma = _uniform(generator, *aug.gamma_range, count)[:, None, None, None]
    image = image.clamp_min(0.0) ** gamma
    grey = image.mean(dim=1, keepdim=True)
    saturation = _uniform(generator, *aug.saturation_range, count)[:, None, None, None]
    image = grey + saturation * (image - grey)
    mean = image.mean(dim=(1, 2, 3), keepdim=True)
    contrast = _uniform(generator, *aug.contrast_range, count)[:, None, None, None]
    image = (mean + contrast * (image - mean)).clamp(0.0, 1.0)
    rows = []
    for b in range(count):
        x = image[b:b + 1]
        if float(torch.rand(1, generator=generator)) < aug.blur_prob:
            x = _gaussian_blur(x, float(_uniform(generator, *aug.blur_sigma, 1)))
        sigma = float(torch.rand(1, generator=generator)) * aug.noise_std_max
        x = x + sigma * torch.randn(x.shape, generator=generator) * (0.5 + x)
        if float(torch.rand(1, generator=generator)) < aug.jpeg_prob:
            low, high = aug.jpeg_quality
            quality = int(torch.randint(low, high + 1, (1,), generator=generator))
            x = _jpeg(x[0], quality)[None]
        rows.append(x.clamp(0.0, 1.0))
    return {"image": torch.cat(rows), "normals": normals,
            "log_depth": depth.clamp(DEPTH_RANGE[0], DEPTH_RANGE[1]).log(),
            "albedo": albedo, "shading": shading_image, "diffuse": diffuse,
            "unclipped": unclipped, "rays": rays, "partner": partner}


def sample_batch(rooms: Pool, shapes: Pool, config: Config,
                 generator: torch.Generator) -> dict[str, Tensor]:
    """One training batch: room crops and shape crops, composed and randomised."""
    count = config.train.batch_size
    from_shapes = round(count * config.data.shapes_fraction)
    pairs = config.loss.albedo_pair_weight > 0.0
    raw = [pool_samples(pool, n, config, generator, pairs=pairs and pool is rooms)
           for pool, n in ((rooms, count - from_shapes), (shapes, from_shapes)) if n > 0]
    merged = {key: torch.cat([r[key] for r in raw]) for key in raw[0]}
    # Partners index the merged batch; the room crops come first.
    return compose_batch(merged, config, generator, recolor=True)


# --- losses --------------------------------------------------------------------------------------


def angular_loss(predicted: Tensor, target: Tensor) -> Tensor:
    """Mean angle (radians) between unit normals ``(B,3,H,W)``."""
    cosine = (predicted * target).sum(dim=1).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
    return torch.acos(cosine).mean()


def scale_invariant_log_loss(predicted_log: Tensor, target_log: Tensor,
                             lam: float) -> Tensor:
    """``mean(d^2) - lam * mean(d)^2`` per image, averaged (Eigen et al. 2014)."""
    d = (predicted_log - target_log).flatten(1)
    return (d.square().mean(1) - lam * d.mean(1).square()).mean()


def gradient_matching_loss(predicted_log: Tensor, target_log: Tensor, scales: int = 4) -> Tensor:
    """Multi-scale L1 of the gradient of the log error (Li & Snavely 2018)."""
    d = predicted_log - target_log
    total = predicted_log.new_zeros(())
    for k in range(scales):
        step = 2**k
        sub = d[..., ::step, ::step]
        if min(sub.shape[-2:]) < 2:
            break
        total = total + (sub[..., :, 1:] - sub[..., :, :-1]).abs().mean()
        total = total + (sub[..., 1:, :] - sub[..., :-1, :]).abs().mean()
    return total


def scale_invariant_mse(predicted: Tensor, target: Tensor) -> Tensor:
    """MSE after the per-image least-squares scale of ``predicted`` (Grosse et al. 2009)."""
    p, t = predicted.flatten(1), target.flatten(1)
    scale = (p * t).sum(1, keepdim=True) / p.square().sum(1, keepdim=True).clamp_min(EPS)
    return (scale * p - t).square().mean()


@dataclass
class Nets:
    depth: UNet
    intrinsics: UNet
    trainable: tuple[str, ...] = ("depth", "intrinsics")

    def parameters(self) -> list[torch.nn.Parameter]:
        """The parameters being trained."""
        return [p for name in self.trainable for p in getattr(self, name).parameters()]

    def train(self, mode: bool = True) -> None:
        """Train mode for the trained nets (frozen ones always stay in eval mode)."""
        for name in ("depth", "intrinsics"):
            getattr(self, name).train(mode and name in self.trainable)


def _upsample(x: Tensor, size: Sequence[int]) -> Tensor:
    """Network outputs to the image size (raw outputs, before decoding, as at inference the
    decoded maps are upsampled: bilinear either way)."""
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


def compute_losses(nets: Nets, batch: dict[str, Tensor], config: Config,
                   generator: torch.Generator) -> dict[str, Tensor]:
    """All loss terms (and the weighted total under ``"loss"``) for one batch."""
    lo = config.loss
    image = batch["image"]
    size = image.shape[-2:]
    zero = image.new_zeros(())
    with torch.set_grad_enabled("depth" in nets.trainable):
        log_depth, normals = decode_geometry(_upsample(
            nets.depth(depth_net_input(nets.depth, image, batch["rays"]))["geometry"], size))
    loss_normals = angular_loss(normals, batch["normals"])
    loss_depth = scale_invariant_log_loss(log_depth, batch["log_depth"], lo.depth_si_lambda)
    loss_gradient = gradient_matching_loss(log_depth, batch["log_depth"])
    depth_total = (lo.normal_weight * loss_normals + lo.depth_weight * loss_depth
                   + lo.gradient_weight * loss_gradient)
    with torch.no_grad():
        degrees = torch.rad2deg(torch.acos((normals * batch["normals"]).sum(1).clamp(-1, 1)))
    losses = {"normals": loss_normals, "depth": loss_depth, "gradient": loss_gradient,
              "normals_median_deg": degrees.median()}
    if "intrinsics" not in nets.trainable:
        return {"loss": depth_total, **losses, "albedo": zero, "shading": zero, "tint": zero,
                "recon": zero, "albedo_pair": zero}

    count = image.shape[0]
    pick = torch.rand(count, generator=generator)
    use_predicted = (pick < lo.predicted_normals_prob)[:, None, None, None].to(image.device)
    use_flat = ((pick >= lo.predicted_normals_prob)
                & (pick < lo.predicted_normals_prob + lo.flat_normals_prob))[:, None, None, None]
    flat = torch.zeros_like(normals)
    flat[:, 2] = -1.0
    normals_in = torch.where(use_predicted, normals.detach(), batch["normals"])
    normals_in = torch.where(use_flat.to(image.device), flat, normals_in)
    out = nets.intrinsics(torch.cat([normalize_input(image), normals_in], dim=1))
    albedo, log_shading, tint = decode_intrinsics(_upsample(out["albedo"], size),
                                                  _upsample(out["shading"], size))
    target_lum = luminance(batch["shading"]).clamp_min(0.0)
    loss_albedo = (scale_invariant_mse(albedo, batch["albedo"])
                   + lo.albedo_abs_weight * (albedo - batch["albedo"]).abs().mean())
    paired = (batch["partner"] >= 0).nonzero()[:, 0]  # compose_batch always gives partners
    loss_pair = (scale_invariant_mse(albedo[paired], albedo[batch["partner"][paired]])
                 if len(paired) else zero)
    loss_shading = scale_invariant_log_loss(log_shading, (target_lum + LOG_FLOOR).log(), 1.0)
    lit = target_lum > 1e-3
    chroma = batch["shading"] / target_lum.clamp_min(1e-3)
    loss_tint = ((tint - chroma).abs() * lit).sum() / (3 * lit.sum()).clamp_min(1)
    product = albedo * log_shading.exp() * tint
    recon = ((product + LOG_FLOOR).log() - (batch["diffuse"] + LOG_FLOOR).log()).abs()
    keep = batch["unclipped"].float()
    loss_recon = (recon * keep).sum() / (3 * keep.sum()).clamp_min(1.0)
    total = (lo.albedo_weight * loss_albedo + lo.shading_weight * loss_shading
             + lo.tint_weight * loss_tint + lo.recon_weight * loss_recon
             + lo.albedo_pair_weight * loss_pair)
    if "depth" in nets.trainable:
        total = total + depth_total
    return {"loss": total, **losses, "albedo": loss_albedo, "shading": loss_shading,
            "tint": loss_tint, "recon": loss_recon, "albedo_pair": loss_pair}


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
        target = {key: value.to(device) for key, value in val.items()}
        metrics = prediction_metrics(prediction.depth, prediction.normals, albedo, shading,
                                     target)
        metrics["albedo_pair_si_mse"] = float(si_mse(albedo_other, albedo).mean())
        return metrics
    finally:
        nets.train(True)


# --- the run -------------------------------------------------------------------------------------


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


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


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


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
    log_file = open(out / "log.txt", "a")

    def log(message: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

    device = pick_device(config.device)
    if device.type == "cpu":
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    log(f"device {device}, threads {torch.get_num_threads()}, config {args.config}, out {out}")
    start_time = time.time()
    seeds = list(range(*config.data.train_seeds))
    pool_dir = Path(args.pool_dir) if args.pool_dir is not None else out / "pool"
    pool = build_pool(seeds, config.data.lightings_per_room, config.data.render_size,
                      config.seed, config.data.render_batch, pool_dir, device, log)
    shapes = build_shapes_pool(config.data.shapes_pool, min(config.data.render_size),
                               config.seed, config.data.render_batch, pool_dir, log)
    val = render_val_set(config, pool_dir, device, log)
    pool_seconds = time.time() - start_time
    log(f"pool ready: {pool.rooms} rooms x {pool.lightings} lightings, val {len(val['image'])}"
        f" rooms ({pool_seconds:.0f} s)")

    nets = Nets(UNet(depth_net_config(config.model.depth_channels)).to(device),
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
            if {k: tuple(v.shape) for k, v in source[key].items()} != expected or \
                    source["model"][field_name] != model[field_name]:
                log(f"--init-from: the {name} net differs in architecture: starts fresh")
                continue
            net.load_state_dict(source[key])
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
        batch = {k: v.to(device)
                 for k, v in sample_batch(pool, shapes, config, generator).items()}
        losses = compute_losses(nets, batch, config, generator)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        # Each net clipped on its own: one net's large gradient does not shrink the other's step.
        gradient_norms = [torch.nn.utils.clip_grad_norm_(getattr(nets, name).parameters(), 5.0)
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
                            "source": "training.train_estimators.shapes_batch (ellipsoids "
                                      "and planes, procedural textures, SH + sun + lamp)"},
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
    log_file.close()
    return manifest


if __name__ == "__main__":
    main()


__all__ = ["Config", "ConfigError", "load_config", "main", "shapes_batch"]
