"""The direction trainer's configuration: one frozen dataclass per YAML section, checked where it
is read (unknown keys, wrong types and bad values are errors that name the key), and the
schedule and loss weights it implies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from physlit_aug.latent.directions import (
    CONDITIONS,
    WEIGHTINGS,
    WEIGHTS_PER,
)
from physlit_aug.latent.editing import BankPhysics
from training.config import parse_section, read_yaml, require

KINDS = ("impl1", "impl2", "baseline")
RENDERERS = ("sh_cook_torrance", "lambert_phong")
TERMS = ("albedo", "geometric", "photometric", "perceptual", "distinction", "diversity",
         "magnitude", "saturation", "lighting")


@dataclass(frozen=True)
class MethodConfig:
    kind: str = "impl2"
    num_directions: int = 8
    light_conditioned: bool = True
    direction_targets: bool = False   # each single direction owns a fixed relative lighting change
    coarse_layers: tuple[int, int] | None = None
    mid_layers: tuple[int, int] | None = None
    hidden_features: int = 64
    init_std: float = 0.05
    weighting: str = "softmax"        # softmax (convex combination) | linear (w(L) in R^K)
    condition: str = "lighting"       # lighting (target SH) | change (whole-lighting SH change)
    weights_per: str = "direction"    # direction (w(L) in R^K) | layer (R^{K x layers})
    light_encoder: bool = True
    train_generator: bool = False


@dataclass(frozen=True)
class EstimatorConfig:
    normals: str = "bundled"          # bundled (BundledDepth normals) | sobel
    intrinsics: str = "bundled"       # bundled | retinex
    retinex_iterations: int = 40
    sobel_strength: float = 4.0


TARGETS = BankPhysics()
"""The library's record of the physics a bank follows: the defaults of :class:`PhysicsConfig`'s
shared fields come from it, so a bank that records no value relights as it was trained."""


@dataclass(frozen=True)
class PhysicsConfig:
    renderer: str = "sh_cook_torrance"
    severity: int = TARGETS.severity
    severity_scale: int = TARGETS.severity_scale  # the severity table's version
    shadows: bool = TARGETS.shadows
    roughness: float = TARGETS.roughness  # Cook-Torrance targets: the scene's assumed roughness
    f0: float = TARGETS.f0
    ambient: float = 0.35             # Lambert/Phong (impl1)
    light_intensity: float = 1.2
    phong_ks: float = 0.15
    phong_exponent: float = 16.0
    elevation_deg: tuple[float, float] = (15.0, 60.0)
    keep_exposure: bool = TARGETS.keep_exposure  # targets without exposure change (stops 0)
    fit_smoothness: float = TARGETS.fit_smoothness  # smoothness prior of the fit of each
                                      # image's own lighting: the product's physics mode's
                                      # (0: no prior, the fit a bank that records none used)


@dataclass(frozen=True)
class TrainConfig:
    iterations: int = 500
    batch_size: int = 8
    optimizer: str = "adamw"          # adam | adamw
    lr: float = 0.01
    lr_schedule: str = "constant"     # constant | cosine (to 0 at train.iterations)
    weight_decay: float = 0.0
    alpha: tuple[float, float] = (1.0, 3.0)
    truncation_psi: float = 1.0
    time_budget_minutes: float = 0.0  # 0: no wall-time limit
    checkpoint_every: int = 50
    log_every: int = 10
    sample_every: int = 250
    validation_batches: int = 4       # fixed held-out batches scored at the start, every
                                      # sample_every iterations and at the end (0: none)


@dataclass(frozen=True)
class LossConfig:
    albedo: float = 1.0
    geometric: float = 0.1
    photometric: float = 1.0
    photometric_scale_invariant: bool = False
    perceptual: float = 1.0
    distinction: float = 0.2
    diversity: float = 0.2
    magnitude: float = 0.01
    saturation: float = 1.0
    lighting: float = 1.0
    vgg_weights: str | None = None
    lpips_weights: str | None = None


@dataclass(frozen=True)
class OutputConfig:
    out: str = "runs/directions"


@dataclass(frozen=True)
class Config:
    name: str = "impl2"
    seed: int = 0
    device: str = "auto"
    threads: int = 1
    generator: str | None = None      # None: the embedded generator
    method: MethodConfig = field(default_factory=MethodConfig)
    estimators: EstimatorConfig = field(default_factory=EstimatorConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


def validate_config(config: Config) -> None:
    """Range and consistency checks; raises :class:`ConfigError` naming the key."""
    m, e, p, t, lo = config.method, config.estimators, config.physics, config.train, config.loss

    require(m.kind in KINDS, f"method.kind must be one of {KINDS}, got {m.kind!r}")
    require(m.num_directions >= 2, "method.num_directions must be >= 2")
    require(m.weighting in WEIGHTINGS,
            f"method.weighting must be one of {WEIGHTINGS}, got {m.weighting!r}")
    require(m.weights_per in WEIGHTS_PER,
            f"method.weights_per must be one of {WEIGHTS_PER}, got {m.weights_per!r}")
    require(m.condition in CONDITIONS,
            f"method.condition must be one of {CONDITIONS}, got {m.condition!r}")
    require(m.condition == "lighting" or m.light_conditioned,
            f"method.condition {m.condition} needs method.light_conditioned: true")
    require(e.normals in ("bundled", "sobel"), "estimators.normals must be bundled or sobel")
    require(e.intrinsics in ("bundled", "retinex"),
            "estimators.intrinsics must be bundled or retinex")
    require(e.retinex_iterations >= 1, "estimators.retinex_iterations must be >= 1")
    require(p.renderer in RENDERERS, f"physics.renderer must be one of {RENDERERS}")
    require(1 <= p.severity <= 5, "physics.severity must be in 1..5")
    from physlit_aug.lighting.severity import SEVERITY_SCALES

    require(p.severity_scale in SEVERITY_SCALES,
            f"physics.severity_scale must be one of {sorted(SEVERITY_SCALES)}")
    require(not (p.renderer == "lambert_phong" and m.light_conditioned),
            "physics.renderer lambert_phong pairs each direction with a fixed light: "
            "method.light_conditioned must be false")
    require(t.iterations >= 1 and t.batch_size >= 2, "train.iterations >= 1, batch_size >= 2")
    require(t.optimizer in ("adam", "adamw"), "train.optimizer must be adam or adamw")
    require(t.lr_schedule in ("constant", "cosine"),
            f"train.lr_schedule must be constant or cosine, got {t.lr_schedule!r}")
    require(t.lr > 0 and t.weight_decay >= 0, "train.lr > 0 and weight_decay >= 0")
    require(0 <= t.alpha[0] <= t.alpha[1] and t.alpha[1] > 0, "train.alpha must be [low, high]")
    require(min(t.checkpoint_every, t.log_every, t.sample_every) >= 1,
            "train.checkpoint_every, log_every and sample_every must be >= 1")
    require(t.validation_batches >= 0, "train.validation_batches must be >= 0")
    require(t.time_budget_minutes >= 0, "train.time_budget_minutes must be >= 0")
    weights = {term: getattr(lo, term) for term in TERMS}
    require(all(w >= 0 for w in weights.values()), "loss weights must be >= 0")
    if m.kind == "baseline":
        physical = [t for t in ("geometric", "photometric", "perceptual") if weights[t] > 0]
        require(not physical and not m.light_conditioned,
                f"the purely latent baseline has no physics: loss {physical} must be 0 and "
                "method.light_conditioned false")
    require(not (m.direction_targets and p.renderer != "sh_cook_torrance"),
            "method.direction_targets needs physics.renderer sh_cook_torrance")
    require(not (lo.lpips_weights and not lo.vgg_weights),
            "loss.lpips_weights needs loss.vgg_weights (the VGG16 its linear layers weigh)")
    require(not (weights["lighting"] > 0 and not m.light_encoder),
            "loss.lighting > 0 needs method.light_encoder: true")
    require(config.device == "auto" or config.device == "cpu"
            or config.device.startswith("cuda"), "device must be auto, cpu or cuda[:N]")
    require(config.threads >= 1, "threads must be >= 1")


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config (unknown keys, wrong types and bad values are errors)."""
    config = parse_section(Config, read_yaml(path))
    validate_config(config)
    return config


def learning_rate(train: TrainConfig, step: int) -> float:
    """The learning rate of iteration ``step`` (0-based): ``train.lr``, or with ``cosine``
    ``lr (1 + cos(pi step / iterations)) / 2`` (Loshchilov & Hutter 2017, no restarts), a
    function of the iteration alone, so a resumed run continues the same schedule.

    Example:
        >>> learning_rate(TrainConfig(lr=0.1, lr_schedule="cosine", iterations=10), 5)
        0.05
    """
    if train.lr_schedule == "constant":
        return train.lr
    return train.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, train.iterations)
                                            / train.iterations))


def loss_weights(config: Config) -> dict[str, float]:
    return {term: float(getattr(config.loss, term)) for term in TERMS}
