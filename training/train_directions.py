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
import functools
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug.estimators.api import estimate
from physlit_aug.estimators.base import get_decomposer
from physlit_aug.latent.directions import (
    CONDITIONS,
    WEIGHTINGS,
    WEIGHTS_PER,
    DirectionBank,
    generator_identity,
)
from physlit_aug.latent.loaders import load_generator, save_generator
from physlit_aug.latent.relight import physics_draw
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.lighting import RelightParams, scale_change
from physlit_aug.physics.color import linear_to_srgb, srgb_to_linear
from physlit_aug.physics.geometry import sobel_normals
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import FIT_SMOOTHNESS
from physlit_aug.transforms import PhysicsRelight
from training import losses
from training.config import ConfigError, as_dict, parse_section, read_yaml
from training.scalars import ScalarLog

KINDS = ("impl1", "impl2", "baseline")
RENDERERS = ("sh_cook_torrance", "lambert_phong")
TERMS = ("albedo", "geometric", "photometric", "perceptual", "distinction", "diversity",
         "magnitude", "saturation", "lighting")
ALBEDO_FLOOR = 0.02
"""Albedo below this is clamped when dividing by it (relit shading ``lin(I) / A``)."""
SHADING_FLOOR = 1e-3
DIFFERENCE_GAIN = 4.0
"""Amplification of difference maps in the sample grids."""
PRIOR_SAMPLES = 1024
"""Latents whose light-encoder outputs define the saved lighting prior."""
CONDITION_PRIOR_DRAWS = 256
"""Target draws (on generated images) whose conditions define a ``change`` bank's prior."""
VALIDATION_SEED = 4_000_000
"""Generator seed of the fixed validation latents (disjoint from training draws)."""
CURVE_TERMS = ("total", "photometric", "distinction", "albedo", "perceptual")
DIAGNOSTICS = ("photometric_light",)
"""Values :func:`edit_losses` reports beside the terms, not in the total: the photometric term
of the light-conditioned edits alone (``photometric`` averages both branches)."""


# --- config -------------------------------------------------------------------------------------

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


@dataclass(frozen=True)
class PhysicsConfig:
    renderer: str = "sh_cook_torrance"
    severity: int = 4
    shadows: bool = True
    roughness: float = 0.4            # Cook-Torrance targets: the scene's assumed roughness
    f0: float = 0.04
    ambient: float = 0.35             # Lambert/Phong (impl1)
    light_intensity: float = 1.2
    phong_ks: float = 0.15
    phong_exponent: float = 16.0
    elevation_deg: tuple[float, float] = (15.0, 60.0)
    keep_exposure: bool = False       # targets without exposure change (stops 0)
    fit_smoothness: float = FIT_SMOOTHNESS  # smoothness prior of the fit of each image's own
                                      # lighting: the product's physics mode's (0: the fit the
                                      # banks before this release were trained with)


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

    def require(ok: bool, message: str) -> None:
        if not ok:
            raise ConfigError(message)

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


# --- models -------------------------------------------------------------------------------------

class DirectionClassifier(nn.Module):
    """Names the direction of an edit from its effect ``I_k - I`` (the distinction term)."""

    def __init__(self, num_directions: int, width: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, width, 3, stride=2, padding=1), nn.SiLU(),
            nn.Conv2d(width, width, 3, stride=2, padding=1), nn.SiLU(),
            nn.Conv2d(width, width, 3, stride=2, padding=1), nn.SiLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(width, num_directions))

    def forward(self, effect: Tensor) -> Tensor:
        return self.net(effect * DIFFERENCE_GAIN)


class LightEncoder(nn.Module):
    """``g(z) -> SH (B,9,3)``: the lighting of the scene ``G(z)`` (the seed, Sec. 5.3)."""

    def __init__(self, z_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(z_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden),
                                 nn.SiLU(), nn.Linear(hidden, 27))

    def forward(self, z: Tensor) -> Tensor:
        return self.net(z).view(-1, 9, 3)


class DirectionModel(nn.Module):
    """Everything the optimiser sees (and DDP synchronises): bank, classifier, light encoder,
    and the generator (trainable only with ``method.train_generator``)."""

    def __init__(self, G: Generator, config: Config) -> None:
        super().__init__()
        m = config.method
        self.G = G
        self.G.requires_grad_(m.train_generator)
        self.bank = DirectionBank(m.num_directions, G.num_ws, G.w_dim, m.coarse_layers,
                                  m.mid_layers, m.hidden_features, m.init_std,
                                  weighting=m.weighting, condition=m.condition,
                                  weights_per=m.weights_per)
        if not m.light_conditioned:
            self.bank.encoder.requires_grad_(False)  # one-hot edits only
        self.classifier = DirectionClassifier(m.num_directions)
        self.light_encoder = LightEncoder(G.z_dim) if m.light_encoder else None

    def train(self, mode: bool = True) -> DirectionModel:
        """The generator stays in eval mode: in training mode its mapping network would move
        ``w_avg`` (and so its identity, which the bank records)."""
        super().train(mode)
        self.G.eval()
        return self

    def synthesize(self, ws: Tensor) -> Tensor:
        """Generator output mapped to ``[0, 1]`` *unclamped* (the saturation term sees it)."""
        return (self.G.synthesis(ws, noise_mode="const") + 1.0) * 0.5

    def forward(self, batch: dict[str, Any], weights: dict[str, float],
                perceptual: losses.Perceptual | None) -> dict[str, Tensor]:
        return edit_losses(self, batch, weights, perceptual)


def trainable_parameters(model: DirectionModel) -> list[nn.Parameter]:
    return [p for p in model.parameters() if p.requires_grad]


# --- targets (no gradients) ---------------------------------------------------------------------

@dataclass
class Estimators:
    """The frozen scene estimators of a run."""

    config: EstimatorConfig
    relighter: PhysicsRelight
    decomposer: Any

    def scene(self, image: Tensor, physics: PhysicsConfig) -> SceneEstimate:
        """Scene of ``image`` (sRGB, ``[0, 1]``) under ``no_grad``."""
        with torch.no_grad():
            image = image.detach().clamp(0.0, 1.0)
            if self.config.normals == "sobel":
                normals = sobel_normals(image, self.config.sobel_strength)
                albedo, shading = self.decomposer(image, normals)
                depth = torch.ones_like(image[:, :1]) * 3.0
                scene = SceneEstimate(depth=depth, normals=normals, albedo=albedo,
                                      shading=shading, K=_default_K(image))
            else:
                scene = estimate(image, depth="bundled", intrinsics=self.decomposer)
            if physics.renderer == "sh_cook_torrance":
                scene = scene.with_uniform_materials(physics.roughness, physics.f0)
        return scene

    def shading(self, image: Tensor, normals: Tensor) -> Tensor:
        """The decomposer's shading of an image, detached."""
        with torch.no_grad():
            return self.decomposer(image.detach().clamp(0.0, 1.0), normals)[1]


def _default_K(image: Tensor) -> Tensor:
    from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov

    return intrinsics_from_fov(DEFAULT_FOV_DEG, image.shape[-2], image.shape[-1],
                               batch_size=image.shape[0], device=image.device)


def make_estimators(config: Config, seed: int) -> Estimators:
    e = config.estimators
    if e.intrinsics == "retinex":
        from physlit_aug.estimators.retinex import RetinexDecomposer

        decomposer: Any = RetinexDecomposer(iterations=e.retinex_iterations)
    else:
        decomposer = get_decomposer("bundled")
    relighter = PhysicsRelight(severity=config.physics.severity, seed=seed,
                               intrinsics=decomposer, shadows=config.physics.shadows,
                               fit_smoothness=config.physics.fit_smoothness)
    return Estimators(config=e, relighter=relighter, decomposer=decomposer)


def fixed_lights(config: Config) -> Tensor:
    """Implementation 1: one unit light direction per W+ direction (camera frame, pointing from
    the surface to the light), elevations in ``physics.elevation_deg`` above the view axis,
    azimuths spread around it; a function of ``seed`` only."""
    k = config.method.num_directions
    gen = torch.Generator().manual_seed(config.seed + 77)
    low, high = config.physics.elevation_deg
    elevation = torch.deg2rad(low + (high - low) * torch.rand(k, generator=gen))
    azimuth = (torch.arange(k) + torch.rand(k, generator=gen)) * (2 * math.pi / k)
    # Light from in front of the surfaces (toward the camera: -z), tilted by (90 - elevation).
    tilt = math.pi / 2 - elevation
    return torch.stack([tilt.sin() * azimuth.cos(), tilt.sin() * azimuth.sin(), -tilt.cos()], 1)


@functools.lru_cache(maxsize=4)
def direction_params(config: Config) -> RelightParams:
    """``method.direction_targets``: one fixed lighting change per direction (batch ``K``), relative
    to each image's own lighting: environment rotation, exposure (none with
    ``physics.keep_exposure``) and colour temperature at the
    bounds of ``physics.severity`` (no lamp or sun: those depend on the scene), a function of
    ``seed`` only. Direction ``k``'s target is the product's relight of the image by change
    ``k``."""
    from physlit_aug.lighting import identity_params, severity_level

    k = config.method.num_directions
    level = severity_level(config.physics.severity)
    gen = torch.Generator().manual_seed(config.seed + 78)
    params = identity_params(k)
    azimuth = (torch.arange(k) + 0.5) * (2.0 * level.rotation_deg / k) - level.rotation_deg
    sign = torch.where(torch.rand(k, generator=gen) < 0.5, -1.0, 1.0)
    elevation = sign * level.elevation_deg * (0.5 + 0.5 * torch.rand(k, generator=gen))
    stops = level.stops * (2.0 * torch.rand(k, generator=gen) - 1.0)
    if config.physics.keep_exposure:
        stops = torch.zeros_like(stops)
    return dataclasses.replace(
        params, azimuth_deg=azimuth.float(), elevation_deg=elevation, stops=stops,
        mired_shift=level.mireds * (2.0 * torch.rand(k, generator=gen) - 1.0))


def lambert_phong(scene: SceneEstimate, light: Tensor, physics: PhysicsConfig
                  ) -> tuple[Tensor, Tensor]:
    """The seed's prototype renderer: ``S = k_a + I_L max(0, n.l)`` and the image
    ``A S + k_s max(0, n.h)^n_s`` (linear), for one light direction per sample ``(B,3)``."""
    n = scene.normals
    l_dir = light[:, :, None, None].to(n)
    view = torch.zeros_like(l_dir)
    view[:, 2] = -1.0
    half = F.normalize(l_dir + view, dim=1)
    shading = physics.ambient + physics.light_intensity * (n * l_dir).sum(1, True).clamp_min(0)
    specular = physics.phong_ks * (n * half).sum(1, True).clamp_min(0) ** physics.phong_exponent
    return shading, scene.albedo * shading + specular


def image_shading(image: Tensor, albedo: Tensor) -> Tensor:
    """Shading of an sRGB image in ``[0, 1]`` over the *original* image's albedo (the seed's
    refinement: the albedo is held fixed, so an edit can only change the shading)."""
    return srgb_to_linear(image.clamp_min(1e-6)) / albedo.clamp_min(ALBEDO_FLOOR)


@torch.no_grad()
def draw_batch(model: DirectionModel, estimators: Estimators, config: Config,
               gen: torch.Generator, lights: Tensor | None, device: torch.device
               ) -> dict[str, Any]:
    """Latents, images, scenes and physics targets of one iteration (no gradients)."""
    t, m = config.train, config.method
    B, K = t.batch_size, m.num_directions
    z = torch.randn(B, model.G.z_dim, generator=gen).to(device)
    ws = model.G.mapping(z, truncation_psi=t.truncation_psi)
    image = model.synthesize(ws).clamp(0.0, 1.0)
    scene = estimators.scene(image, config.physics)
    alpha = t.alpha[0] + (t.alpha[1] - t.alpha[0]) * torch.rand(B, generator=gen)
    # Distinct directions within the batch (needed by the diversity term).
    k = (torch.randperm(K, generator=gen).repeat(B // K + 1)[:B]).to(device)
    batch: dict[str, Any] = {"z": z, "ws": ws, "image": image, "scene": scene, "k": k,
                             "alpha": alpha.to(device), "linear": srgb_to_linear(image)}
    relighter = estimators.relighter
    if m.light_conditioned or m.light_encoder or m.direction_targets:
        context = relighter.prepare(image, scene)
        batch["own_sh"] = context.base.sh
    # An edit of strength alpha makes alpha / alpha_ref of its lighting change (alpha_ref: the
    # middle of train.alpha), so the targets are consistent across the drawn strengths.
    strength = (alpha / (0.5 * (t.alpha[0] + t.alpha[1]))).to(device)
    if m.light_conditioned:
        params, lighting, centre = physics_draw(relighter, scene, context,
                                                config.physics.keep_exposure)
        target = relighter.transform(image, scene, scale_change(params, strength),
                                     context=context)
        # A shading bank reads the whole change (strength 1), like its SH part: alpha scales it.
        reference = (relighter.transform(image, scene, params, context=context)
                     if model.bank.condition == "shading" else None)
        batch["target_sh"] = model.bank.condition_of(lighting, context.base, centre,
                                                     image=image, relit=reference)
        batch["target"] = target
        batch["target_shading"] = image_shading(target, scene.albedo)
    if m.direction_targets:  # each sample's direction has its own fixed lighting change
        chosen = direction_params(config).select(k.cpu())
        target_k = relighter.transform(image, scene, scale_change(chosen.to(device), strength),
                                       context=context)
        batch["k_target"] = target_k
        batch["k_target_shading"] = image_shading(target_k, scene.albedo)
    if lights is not None:  # Implementation 1: the fixed light of each sample's direction
        shading, radiance = lambert_phong(scene, lights.to(device)[k], config.physics)
        batch["k_target_shading"] = shading
        batch["k_target"] = linear_to_srgb(radiance.clamp(0.0, 1.0))
    batch["estimators"] = estimators
    return batch


# --- losses -------------------------------------------------------------------------------------

def _relit_terms(model: DirectionModel, batch: dict[str, Any], raw: Tensor,
                 weights: dict[str, float], target: Tensor | None,
                 target_shading: Tensor | None, scale_invariant: bool,
                 perceptual: losses.Perceptual | None) -> dict[str, Tensor]:
    """Albedo, geometric, photometric, perceptual and saturation terms of one edited batch."""
    scene: SceneEstimate = batch["scene"]
    relit = raw.clamp(0.0, 1.0)
    linear = srgb_to_linear(relit.clamp_min(1e-6))
    terms: dict[str, Tensor] = {}
    shading = image_shading(relit, scene.albedo)
    if weights["albedo"] > 0:
        estimated = batch["estimators"].shading(relit, scene.normals)
        albedo = linear / estimated.clamp_min(SHADING_FLOOR)
        terms["albedo"] = losses.albedo_consistency(albedo.clamp(0.0, 1.5), scene.albedo)
    if weights["geometric"] > 0:
        terms["geometric"] = losses.geometric_loss(shading, scene.normals)
    if weights["photometric"] > 0 and target_shading is not None:
        if scale_invariant:  # Implementation 1: Retinex albedo has an arbitrary scale
            log_ratio = (torch.log(shading + losses.LOG_EPS)
                         - torch.log(target_shading + losses.LOG_EPS))
            terms["photometric"] = (log_ratio - log_ratio.mean((1, 2, 3), True)).abs().mean()
        else:
            terms["photometric"] = losses.photometric_loss(shading, target_shading)
    if weights["perceptual"] > 0 and target is not None:
        terms["perceptual"] = losses.perceptual_loss(relit, target, perceptual)
    if weights["saturation"] > 0:
        terms["saturation"] = losses.saturation_penalty(raw)
    return terms


def edit_losses(model: DirectionModel, batch: dict[str, Any], weights: dict[str, float],
                perceptual: losses.Perceptual | None) -> dict[str, Tensor]:
    """All configured terms and their weighted ``total`` for one batch."""
    ws, image, alpha, k = batch["ws"], batch["image"], batch["alpha"], batch["k"]
    terms: dict[str, list[Tensor]] = {}

    def add(parts: dict[str, Tensor]) -> None:
        for name, value in parts.items():
            terms.setdefault(name, []).append(value)

    scale_invariant = bool(batch.get("scale_invariant", False))
    # Direction branch: one W+ direction per sample.
    delta_k = model.bank.delta(k)
    raw_k = model.synthesize(ws + alpha.view(-1, 1, 1) * delta_k)
    add(_relit_terms(model, batch, raw_k, weights, batch.get("k_target"),
                     batch.get("k_target_shading"), scale_invariant, perceptual))
    effect = raw_k.clamp(0.0, 1.0) - image
    if weights["distinction"] > 0:
        add({"distinction": losses.distinction_loss(model.classifier(effect), k)})
    if weights["diversity"] > 0:
        add({"diversity": losses.diversity_loss(effect, k)})
    deltas = [alpha.view(-1, 1, 1) * delta_k]
    diagnostics: dict[str, Tensor] = {}
    # Light branch: light-conditioned weights over the bank.
    if "target_sh" in batch:
        delta_l = model.bank.delta(batch["target_sh"])
        raw_l = model.synthesize(ws + alpha.view(-1, 1, 1) * delta_l)
        light = _relit_terms(model, batch, raw_l, weights, batch["target"],
                             batch["target_shading"], False, perceptual)
        add(light)
        if "photometric" in light:
            diagnostics["photometric_light"] = light["photometric"].detach()
        deltas.append(alpha.view(-1, 1, 1) * delta_l)
    if weights["magnitude"] > 0:
        add({"magnitude": torch.stack([losses.magnitude_penalty(d) for d in deltas]).mean()})
    if weights["lighting"] > 0 and model.light_encoder is not None:
        add({"lighting": (model.light_encoder(batch["z"]) - batch["own_sh"]).abs().mean()})
    out = {name: torch.stack(values).mean() for name, values in terms.items()}
    total = image.new_zeros(())
    for name, value in out.items():
        total = total + weights[name] * value
    out["total"] = total
    return {**out, **diagnostics}


@torch.no_grad()
def validation_batches(model: DirectionModel, estimators: Estimators, config: Config,
                       lights: Tensor | None, device: torch.device) -> list[dict[str, Any]]:
    """``train.validation_batches`` fixed batches of held-out latents with their targets: their
    own seed, and the relighter's random stream is left as it was (training draws unchanged)."""
    gen = torch.Generator().manual_seed(VALIDATION_SEED + config.seed)
    stream = estimators.relighter.generator
    state = stream.get_state()
    stream.manual_seed(VALIDATION_SEED + config.seed + 1)
    batches = [draw_batch(model, estimators, config, gen, lights, device)
               for _ in range(config.train.validation_batches)]
    stream.set_state(state)
    for batch in batches:
        batch["scale_invariant"] = config.loss.photometric_scale_invariant
    return batches


@torch.no_grad()
def validate(model: DirectionModel, batches: list[dict[str, Any]], weights: dict[str, float],
             perceptual: losses.Perceptual | None) -> dict[str, float]:
    """Mean of every loss term over the fixed validation batches (noise-free progress)."""
    sums: dict[str, float] = {}
    for batch in batches:
        for name, value in model(batch, weights, perceptual).items():
            sums[name] = sums.get(name, 0.0) + float(value)
    return {name: value / len(batches) for name, value in sums.items()}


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


# --- outputs ------------------------------------------------------------------------------------

@torch.no_grad()
def lighting_prior(model: DirectionModel, seed: int, device: torch.device) -> dict[str, Any]:
    """Mean and Cholesky factor of the light encoder's SH over :data:`PRIOR_SAMPLES` latents."""
    if model.light_encoder is None:
        return {}
    z = torch.randn(PRIOR_SAMPLES, model.G.z_dim,
                    generator=torch.Generator().manual_seed(seed)).to(device)
    return gaussian_sh(model.light_encoder(z))


def gaussian_sh(sh: Tensor) -> dict[str, Any]:
    """The ``gaussian_sh`` prior (mean and Cholesky factor of the covariance) of SH samples
    ``(N,9,3)``, as :func:`physlit_aug.latent.relight.sample_prior_sh` reads it."""
    flat = sh.flatten(1).double().cpu()
    cov = torch.cov(flat.T) + 1e-8 * torch.eye(flat.shape[1], dtype=flat.dtype)
    return {"kind": "gaussian_sh", "samples": int(flat.shape[0]), "shape": [9, 3],
            "mean": flat.mean(0).tolist(), "cholesky": torch.linalg.cholesky(cov).tolist()}


@torch.no_grad()
def condition_prior(model: DirectionModel, estimators: Estimators, config: Config,
                    device: torch.device) -> dict[str, Any]:
    """A ``change`` bank's prior: the conditions of :data:`CONDITION_PRIOR_DRAWS` target draws
    on generated images (fixed seeds; the relighter's random stream is left as it was)."""
    if model.bank.condition != "change":
        return {}
    gen = torch.Generator().manual_seed(config.seed + 98)
    stream = estimators.relighter.generator
    state = stream.get_state()
    stream.manual_seed(config.seed + 97)
    conditions = []
    for _ in range(CONDITION_PRIOR_DRAWS // 32):
        z = torch.randn(32, model.G.z_dim, generator=gen).to(device)
        image = model.synthesize(model.G.mapping(z, truncation_psi=config.train.truncation_psi))
        image = image.clamp(0.0, 1.0)
        scene = estimators.scene(image, config.physics)
        context = estimators.relighter.prepare(image, scene)
        _, lighting, centre = physics_draw(estimators.relighter, scene, context,
                                           config.physics.keep_exposure)
        conditions.append(model.bank.condition_of(lighting, context.base, centre))
    stream.set_state(state)
    return gaussian_sh(torch.cat(conditions))


@torch.no_grad()
def sample_grids(model: DirectionModel, config: Config, out: Path, device: torch.device) -> None:
    """``samples_alpha.png``: rows of (original, edits at increasing alpha) over their amplified
    difference maps for 4 held-out latents; ``samples_grid.png``: direction x alpha on one."""
    from torchvision.utils import save_image

    gen = torch.Generator().manual_seed(config.seed + 4242)
    z = torch.randn(4, model.G.z_dim, generator=gen).to(device)
    ws = model.G.mapping(z, truncation_psi=config.train.truncation_psi)
    base = model.synthesize(ws).clamp(0, 1)
    alphas = torch.linspace(0.0, 2.0 * config.train.alpha[1], 5).tolist()[1:]
    rows = []
    for i in range(4):
        k = torch.tensor([i % model.bank.num_directions], device=device)
        edits = [model.synthesize(ws[i:i + 1] + a * model.bank.delta(k)).clamp(0, 1)
                 for a in alphas]
        rows.append(torch.cat([base[i:i + 1], *edits]))
        rows.append(torch.cat([torch.zeros_like(base[i:i + 1]),
                               *[((e - base[i:i + 1]).abs() * DIFFERENCE_GAIN).clamp(0, 1)
                                 for e in edits]]))
    save_image(torch.cat(rows), out / "samples_alpha.png", nrow=len(alphas) + 1, padding=1)
    cells = []
    for a in alphas:
        for k_index in range(model.bank.num_directions):
            k = torch.tensor([k_index], device=device)
            cells.append(model.synthesize(ws[:1] + a * model.bank.delta(k)).clamp(0, 1))
    save_image(torch.cat(cells), out / "samples_grid.png", nrow=model.bank.num_directions,
               padding=1)


def plot_curves(csv_path: Path, png_path: Path) -> None:
    """Training curves of the main terms (matplotlib, headless)."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    for name in CURVE_TERMS:
        if name in rows[0] and rows[0][name] != "":
            ax.plot(steps, [float(r[name]) for r in rows], label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(png_path.parent.name)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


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


def pick_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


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


def summarize(history: list[dict[str, float]], num_directions: int) -> dict[str, float]:
    """Convergence metrics from the logged rows: first/last means of the main terms."""
    if not history:
        return {}
    n = max(1, len(history) // 10)
    out: dict[str, float] = {"logged_rows": float(len(history))}
    for name in ("total", "photometric", "distinction", "albedo", "perceptual", "diversity"):
        values = [row[name] for row in history if name in row]
        if values:
            out[f"{name}_first"] = sum(values[:n]) / len(values[:n])
            out[f"{name}_last"] = sum(values[-n:]) / len(values[-n:])
    if "photometric_first" in out and out["photometric_first"] > 0:
        out["photometric_reduction"] = 1.0 - out["photometric_last"] / out["photometric_first"]
    out["ln_K"] = math.log(num_directions)
    return out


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
    log_file = open(out / "log.txt", "a") if main_process else None

    def log(message: str) -> None:
        if log_file is None:
            return
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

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
        tmp = checkpoint_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, checkpoint_path)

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
    if log_file is not None:
        log_file.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return metrics


if __name__ == "__main__":
    main()
