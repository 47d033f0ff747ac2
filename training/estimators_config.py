"""Configuration of :mod:`training.train_estimators`: frozen dataclasses read from strict YAML
(unknown keys, wrong types and bad values are :class:`~training.config.ConfigError`).

The ``data`` keys beyond the procedural room pool: ``camera_pitch_deg`` / ``camera_roll_deg``
(uniform jitter of the room cameras, re-rendered exactly), ``fov_range`` (the rooms' horizontal
field of view drawn from it; ``[0, 0]`` keeps each room's own), ``photo_textures`` (size of the
bank of natural-photo albedo textures, train split of :mod:`physlit_aug.scenes.photo_textures`),
``mitsuba_dir`` / ``mitsuba_fraction`` / ``mitsuba_refresh_steps`` (path-traced shards mixed into
every batch, the folder re-read for new shards every that many steps).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from training.common import load_validated
from training.config import ConfigError, require
from training.eval_estimators import EVAL_SEEDS

TRAINABLE = {"both": ("depth", "intrinsics"), "depth": ("depth",),
             "intrinsics": ("intrinsics",), "sky": ("sky",)}
"""``train.nets``: which nets a run trains (the others are frozen, in eval mode); ``sky`` trains
only the depth net's sky head (the rest of the depth net frozen: its depth and normals stay
exactly those of the weights it started from)."""


@dataclass(frozen=True)
class DataConfig:
    train_seeds: tuple[int, int] = (0, 256)
    lightings_per_room: int = 2
    render_size: tuple[int, int] = (128, 160)
    render_batch: int = 16
    val_seeds: tuple[int, int] = (500000, 500016)
    shapes_fraction: float = 0.3
    shapes_pool: int = 384
    camera_pitch_deg: float = 0.0
    camera_roll_deg: float = 0.0
    fov_range: tuple[float, float] = (0.0, 0.0)
    photo_textures: int = 0
    mitsuba_dir: str = ""
    mitsuba_fraction: float = 0.0
    mitsuba_refresh_steps: int = 200


@dataclass(frozen=True)
class ModelConfig:
    depth_channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    intrinsic_channels: tuple[int, ...] = (16, 32, 64, 96)
    sky_head: bool = False        # the depth net also predicts where no surface is (sky, void)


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
    depth_ssi_weight: float = 0.0
    depth_ssi_gradient_weight: float = 0.0
    depth_normal_weight: float = 0.0
    albedo_gradient_weight: float = 0.0
    sky_weight: float = 0.0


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
    vignetting_prob: float = 0.0
    vignetting_strength: tuple[float, float] = (0.1, 0.5)
    photo_texture_prob: float = 0.0
    sky_prob: float = 0.0         # replace a crop's sky by a random one (randomise_sky)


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
    require(d.camera_pitch_deg >= 0.0 and d.camera_roll_deg >= 0.0,
            "data.camera_pitch_deg and data.camera_roll_deg must be >= 0")
    require(d.fov_range == (0.0, 0.0) or 0.0 < d.fov_range[0] <= d.fov_range[1] < 180.0,
            f"data.fov_range must be [0, 0] (the rooms' own) or within (0, 180): {d.fov_range}")
    require(d.photo_textures >= 0, "data.photo_textures must be >= 0")
    require(0.0 <= d.mitsuba_fraction <= 1.0 and d.shapes_fraction + d.mitsuba_fraction <= 1.0,
            "data.mitsuba_fraction must be in [0, 1] and, with data.shapes_fraction, <= 1")
    require(d.mitsuba_fraction == 0.0 or d.mitsuba_dir != "",
            "data.mitsuba_fraction > 0 needs data.mitsuba_dir")
    require(d.mitsuba_refresh_steps >= 1, "data.mitsuba_refresh_steps must be >= 1")
    require(a.photo_texture_prob == 0.0 or d.photo_textures > 0,
            "augment.photo_texture_prob > 0 needs data.photo_textures > 0")
    require(0.0 <= a.vignetting_strength[0] <= a.vignetting_strength[1] < 1.0,
            f"augment.vignetting_strength must be within [0, 1): {a.vignetting_strength}")
    require(t.time_budget_minutes >= 0.0, "train.time_budget_minutes must be >= 0")
    require(t.nets in TRAINABLE, f"train.nets must be one of {sorted(TRAINABLE)}, got {t.nets!r}")
    require(config.model.sky_head or (t.nets != "sky" and config.loss.sky_weight == 0.0),
            "train.nets: sky and loss.sky_weight > 0 need model.sky_head: true")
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
    for name in ("albedo_pair_weight", "depth_ssi_weight", "depth_ssi_gradient_weight",
                 "depth_normal_weight", "albedo_gradient_weight"):
        require(getattr(lo, name) >= 0.0, f"loss.{name} must be >= 0")
    rooms_per_batch = (t.batch_size - round(t.batch_size * d.shapes_fraction)
                       - round(t.batch_size * d.mitsuba_fraction))
    require(lo.albedo_pair_weight == 0.0 or (d.lightings_per_room >= 2 and rooms_per_batch >= 2),
            "loss.albedo_pair_weight > 0 needs data.lightings_per_room >= 2 and at least 2 "
            f"room crops per batch (got {d.lightings_per_room} lightings, {rooms_per_batch} "
            "room crops)")
    require(lo.predicted_normals_prob + lo.flat_normals_prob <= 1.0,
            "loss.predicted_normals_prob + loss.flat_normals_prob must be <= 1")
    for name in ("flip_prob", "recolor_prob", "blur_prob", "jpeg_prob", "assumed_fov_prob",
                 "vignetting_prob", "photo_texture_prob"):
        require(0.0 <= getattr(a, name) <= 1.0, f"augment.{name} must be in [0, 1]")


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config; unknown keys, wrong types and bad values are errors."""
    return load_validated(Config, path, validate_config)


def config_dict(config: Config) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


__all__ = ["TRAINABLE", "AugmentConfig", "Config", "ConfigError", "DataConfig", "LossConfig",
           "ModelConfig", "OutputConfig", "TrainConfig", "config_dict", "load_config",
           "validate_config"]
