"""The physics targets of the direction trainer (no gradients): the frozen scene estimators,
each direction's fixed light or lighting change, and one iteration's batch of latents, images,
scenes and relit targets (:func:`draw_batch`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.estimators.api import estimate
from physlit_aug.estimators.base import get_decomposer
from physlit_aug.latent.relight import physics_draw
from physlit_aug.lighting import RelightParams, scale_change
from physlit_aug.physics.color import linear_to_srgb, srgb_to_linear
from physlit_aug.physics.geometry import sobel_normals
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.transforms import PhysicsRelight
from training.directions_config import Config, EstimatorConfig, PhysicsConfig
from training.directions_model import DirectionModel, image_shading

VALIDATION_SEED = 4_000_000
"""Generator seed of the fixed validation latents (disjoint from training draws)."""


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
    relighter = PhysicsRelight(severity=config.physics.severity,
                               severity_scale=config.physics.severity_scale, seed=seed,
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
    level = severity_level(config.physics.severity, config.physics.severity_scale)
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
