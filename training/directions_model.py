"""What the direction trainer optimises and how an edit is scored: the direction bank with its
classifier and light encoder around the frozen generator (:class:`DirectionModel`), and the
loss terms of one batch of edits (:func:`edit_losses`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.scene import SceneEstimate
from training import losses
from training.directions_config import Config

ALBEDO_FLOOR = 0.02
"""Albedo below this is clamped when dividing by it (relit shading ``lin(I) / A``)."""
SHADING_FLOOR = 1e-3
"""Estimated shading below this is clamped when dividing by it (relit albedo ``lin(I) / S``)."""
DIFFERENCE_GAIN = 4.0
"""Amplification of difference maps: the effect the classifier sees, and the sample grids."""
DIAGNOSTICS = ("photometric_light",)
"""Values :func:`edit_losses` reports beside the terms, not in the total: the photometric term
of the light-conditioned edits alone (``photometric`` averages both branches)."""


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


def image_shading(image: Tensor, albedo: Tensor) -> Tensor:
    """Shading of an sRGB image in ``[0, 1]`` over the *original* image's albedo (the seed's
    refinement: the albedo is held fixed, so an edit can only change the shading)."""
    return srgb_to_linear(image.clamp_min(1e-6)) / albedo.clamp_min(ALBEDO_FLOOR)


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
def validate(model: DirectionModel, batches: list[dict[str, Any]], weights: dict[str, float],
             perceptual: losses.Perceptual | None) -> dict[str, float]:
    """Mean of every loss term over the fixed validation batches (noise-free progress)."""
    sums: dict[str, float] = {}
    for batch in batches:
        for name, value in model(batch, weights, perceptual).items():
            sums[name] = sums.get(name, 0.0) + float(value)
    return {name: value / len(batches) for name, value in sums.items()}
