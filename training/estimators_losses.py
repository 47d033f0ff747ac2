"""Losses of the bundled estimators and the forward pass that computes them for one batch.

Depth: the log-depth scale-invariant loss (Eigen et al. 2014) with multi-scale gradient matching
of the log error (Li & Snavely 2018); the scale-and-shift-invariant loss on disparity with its own
multi-scale gradient matching (Ranftl et al. 2020, MiDaS: what transfers across datasets whose
depth scale and shift differ); the normals of the predicted depth against the true normals
(depth-normal consistency, away from depth edges). Normals: mean angular error. Albedo:
scale-invariant MSE (Grosse et al. 2009), a small absolute term and the multi-scale gradient of
the log albedo (edges, not brightness), the cross-lighting consistency of Li & Snavely 2018;
shading: log scale-invariant loss + tint L1; reconstruction ``albedo * shading ~ diffuse``.
Every term is restricted to the pixels with ground truth (``valid``).

References:
    D. Eigen, C. Puhrsch, R. Fergus, NIPS 2014 (scale-invariant log loss).
    Z. Li, N. Snavely, "MegaDepth", CVPR 2018 (multi-scale gradient matching).
    R. Ranftl et al., "Towards Robust Monocular Depth Estimation: Mixing Datasets for Zero-shot
    Cross-dataset Transfer", TPAMI 2020 (scale-and-shift-invariant loss).
    R. Grosse et al., ICCV 2009 (scale-invariant MSE).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.estimators.nets import (
    SKY_HEAD,
    UNet,
    decode_geometry,
    decode_intrinsics,
    depth_net_input,
    normalize_input,
)
from physlit_aug.physics.color import luminance
from training.estimators_config import Config

EPS = 1e-6
LOG_FLOOR = 1e-4
"""Added before logs of shading, albedo and reconstruction (linear image units)."""
PLANAR_COSINE = math.cos(math.radians(15.0))
"""The depth-normal term counts pixels whose true depth's normals agree with the true normals
this well (away from depth edges and resampling seams)."""


def _masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return x.mean()
    mask = mask.expand_as(x).to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def angular_loss(predicted: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean angle (radians) between unit normals ``(B,3,H,W)`` (over ``mask`` ``(B,1,H,W)``)."""
    cosine = (predicted * target).sum(dim=1, keepdim=True).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
    return _masked_mean(torch.acos(cosine), mask)


def scale_invariant_log_loss(predicted_log: Tensor, target_log: Tensor,
                             lam: float, mask: Tensor | None = None) -> Tensor:
    """``mean(d^2) - lam * mean(d)^2`` per image, averaged (Eigen et al. 2014)."""
    d = (predicted_log - target_log).flatten(1)
    if mask is None:
        return (d.square().mean(1) - lam * d.mean(1).square()).mean()
    m = mask.expand_as(predicted_log).flatten(1).to(d.dtype)
    count = m.sum(1).clamp_min(1.0)
    mean = (d * m).sum(1) / count
    return ((d.square() * m).sum(1) / count - lam * mean.square()).mean()


def gradient_matching_loss(predicted_log: Tensor, target_log: Tensor, scales: int = 4,
                           mask: Tensor | None = None) -> Tensor:
    """Multi-scale L1 of the gradient of the log error (Li & Snavely 2018); with ``mask`` only
    differences between two valid pixels count."""
    return _gradient_l1(predicted_log - target_log, scales, mask)


def _gradient_l1(d: Tensor, scales: int, mask: Tensor | None) -> Tensor:
    total = d.new_zeros(())
    m = None if mask is None else mask.expand_as(d).to(d.dtype)
    for k in range(scales):
        step = 2**k
        sub = d[..., ::step, ::step]
        if min(sub.shape[-2:]) < 2:
            break
        dx, dy = sub[..., :, 1:] - sub[..., :, :-1], sub[..., 1:, :] - sub[..., :-1, :]
        if m is None:
            total = total + dx.abs().mean() + dy.abs().mean()
            continue
        ms = m[..., ::step, ::step]
        mx, my = ms[..., :, 1:] * ms[..., :, :-1], ms[..., 1:, :] * ms[..., :-1, :]
        total = total + (dx.abs() * mx).sum() / mx.sum().clamp_min(1.0)
        total = total + (dy.abs() * my).sum() / my.sum().clamp_min(1.0)
    return total


def scale_invariant_mse(predicted: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """MSE after the per-image least-squares scale of ``predicted`` (Grosse et al. 2009)."""
    p, t = predicted.flatten(1), target.flatten(1)
    m = (torch.ones_like(p) if mask is None
         else mask.expand_as(predicted).flatten(1).to(p.dtype))
    scale = (m * p * t).sum(1, keepdim=True) / (m * p.square()).sum(1, keepdim=True).clamp_min(EPS)
    if mask is None:
        return (scale * p - t).square().mean()
    return ((scale * p - t).square() * m).sum() / m.sum().clamp_min(1.0)


def align_scale_shift(predicted: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """``s * predicted + b`` with the per-image least-squares ``(s, b)`` over ``mask``.

    Example:
        >>> p = torch.arange(4.0).view(1, 1, 2, 2)
        >>> align_scale_shift(p, 3 * p + 1, torch.ones_like(p)).flatten().tolist()
        [1.0, 4.0, 7.0, 10.0]
    """
    m = mask.expand_as(predicted).to(predicted.dtype).flatten(1)
    p, t = predicted.flatten(1), target.flatten(1)
    n, sp, st = m.sum(1), (m * p).sum(1), (m * t).sum(1)
    spp, spt = (m * p * p).sum(1), (m * p * t).sum(1)
    det = n * spp - sp * sp
    scale = torch.where(det.abs() > EPS, (n * spt - sp * st) / det.clamp_min(EPS),
                        torch.zeros_like(det))
    shift = (st - scale * sp) / n.clamp_min(1.0)
    return predicted * scale.view(-1, 1, 1, 1) + shift.view(-1, 1, 1, 1)


def ssi_disparity_loss(predicted_log_depth: Tensor, target_log_depth: Tensor, mask: Tensor,
                       scales: int = 4) -> tuple[Tensor, Tensor]:
    """Scale-and-shift-invariant disparity loss and its multi-scale gradient matching (MiDaS).

    Disparity ``1 / depth`` of the prediction is aligned to the target's by least squares per
    image; the residual, divided by the target's mean disparity (so images of any depth scale
    weigh alike), gives the mean absolute error and the gradient term.

    Returns:
        ``(l1, gradient)``.
    """
    predicted, target = torch.exp(-predicted_log_depth), torch.exp(-target_log_depth)
    m = mask.to(predicted.dtype)
    norm = ((target * m).sum(dim=(1, 2, 3), keepdim=True)
            / m.sum(dim=(1, 2, 3), keepdim=True).clamp_min(1.0)).clamp_min(EPS)
    residual = (align_scale_shift(predicted, target, m) - target) / norm
    return _masked_mean(residual.abs(), m), _gradient_l1(residual, scales, m)


def normals_from_depth(log_depth: Tensor, rays: Tensor) -> Tensor:
    """Camera-facing unit normals of the surface ``depth * (x, y, 1)`` (``rays`` ``(B,2,H,W)``,
    z-depth), from central differences (one-sided at the border).

    Example:
        >>> rays = torch.stack(torch.meshgrid(torch.linspace(-1, 1, 5), torch.linspace(-1, 1, 5),
        ...                                   indexing="xy"), 0)[None]
        >>> n = normals_from_depth(torch.zeros(1, 1, 5, 5), rays)  # the plane z = 1
        >>> [round(v, 4) for v in n[0, :, 2, 2].tolist()]
        [0.0, 0.0, -1.0]
    """
    depth = log_depth.exp()
    points = torch.cat([rays, torch.ones_like(depth)], dim=1) * depth
    padded = F.pad(points, (1, 1, 1, 1), mode="replicate")
    dx = padded[:, :, 1:-1, 2:] - padded[:, :, 1:-1, :-2]
    dy = padded[:, :, 2:, 1:-1] - padded[:, :, :-2, 1:-1]
    normal = -torch.linalg.cross(dx, dy, dim=1)
    return normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-9)


def depth_normal_loss(predicted_log_depth: Tensor, target_log_depth: Tensor,
                      target_normals: Tensor, rays: Tensor, mask: Tensor) -> Tensor:
    """``1 - cos`` between the normals of the predicted depth and the true normals, over the
    valid pixels where the true depth's own normals agree with the true normals
    (:data:`PLANAR_COSINE`: no depth edge in the difference stencil). Invariant to the depth's
    scale."""
    with torch.no_grad():
        own = (normals_from_depth(target_log_depth, rays) * target_normals).sum(1, keepdim=True)
        keep = (own > PLANAR_COSINE).to(mask.dtype) * mask
    cosine = (normals_from_depth(predicted_log_depth, rays) * target_normals).sum(1, keepdim=True)
    return _masked_mean(1.0 - cosine, keep)


@dataclass
class Nets:
    """The two nets and what is trained of them: ``depth``, ``intrinsics`` and ``sky`` (the
    depth net's sky head alone: the rest of the depth net is frozen, gradients stop at the
    head)."""

    depth: UNet
    intrinsics: UNet
    trainable: tuple[str, ...] = ("depth", "intrinsics")

    def __post_init__(self) -> None:
        if "sky" in self.trainable and SKY_HEAD not in self.depth.config.heads:
            raise ValueError("training the sky head needs a depth net with one")
        if "sky" in self.trainable and "depth" not in self.trainable:
            self.depth.requires_grad_(False)
            for module in self.sky_modules():
                module.requires_grad_(True)

    def sky_modules(self) -> list[torch.nn.Module]:
        return [self.depth.decoders[SKY_HEAD], self.depth.outputs[SKY_HEAD]]

    def part_parameters(self, name: str) -> list[torch.nn.Parameter]:
        """The parameters of one trainable part."""
        if name == "sky":
            return [p for module in self.sky_modules() for p in module.parameters()]
        return list(getattr(self, name).parameters())

    def parameters(self) -> list[torch.nn.Parameter]:
        """The parameters being trained."""
        return [p for name in self.trainable for p in self.part_parameters(name)]

    def train(self, mode: bool = True) -> None:
        """Train mode for the trained nets (frozen ones always stay in eval mode)."""
        for name in ("depth", "intrinsics"):
            getattr(self, name).train(mode and name in self.trainable)
        if "sky" in self.trainable and "depth" not in self.trainable:
            for module in self.sky_modules():
                module.train(mode)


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
    valid = batch.get("valid")
    with torch.set_grad_enabled("depth" in nets.trainable or "sky" in nets.trainable):
        heads = nets.depth(depth_net_input(nets.depth, image, batch["rays"]))
    log_depth, normals = decode_geometry(_upsample(heads["geometry"], size))
    loss_sky = zero
    if SKY_HEAD in heads and lo.sky_weight > 0.0:
        loss_sky = F.binary_cross_entropy_with_logits(_upsample(heads[SKY_HEAD], size),
                                                      batch["sky"])
    target_log = batch["log_depth"]
    loss_normals = angular_loss(normals, batch["normals"], valid)
    loss_depth = scale_invariant_log_loss(log_depth, target_log, lo.depth_si_lambda, valid)
    loss_gradient = gradient_matching_loss(log_depth, target_log, mask=valid)
    mask = torch.ones_like(log_depth) if valid is None else valid
    loss_ssi = loss_ssi_gradient = loss_depth_normals = zero
    if lo.depth_ssi_weight > 0.0 or lo.depth_ssi_gradient_weight > 0.0:
        loss_ssi, loss_ssi_gradient = ssi_disparity_loss(log_depth, target_log, mask)
    if lo.depth_normal_weight > 0.0:
        rays = batch.get("true_rays", batch["rays"])
        loss_depth_normals = depth_normal_loss(log_depth, target_log, batch["normals"], rays,
                                               mask)
    depth_total = (lo.normal_weight * loss_normals + lo.depth_weight * loss_depth
                   + lo.gradient_weight * loss_gradient + lo.depth_ssi_weight * loss_ssi
                   + lo.depth_ssi_gradient_weight * loss_ssi_gradient
                   + lo.depth_normal_weight * loss_depth_normals)
    if "depth" not in nets.trainable:  # frozen: only the sky head learns
        depth_total = zero
    depth_total = depth_total + lo.sky_weight * loss_sky
    with torch.no_grad():
        degrees = torch.rad2deg(torch.acos((normals * batch["normals"]).sum(1, keepdim=True)
                                           .clamp(-1, 1)))
        degrees = degrees[mask > 0.5] if bool((mask > 0.5).any()) else degrees
    losses = {"normals": loss_normals, "depth": loss_depth, "gradient": loss_gradient,
              "ssi": loss_ssi, "ssi_gradient": loss_ssi_gradient,
              "depth_normals": loss_depth_normals, "sky": loss_sky,
              "normals_median_deg": degrees.median()}
    if "intrinsics" not in nets.trainable:
        return {"loss": depth_total, **losses, "albedo": zero, "albedo_gradient": zero,
                "shading": zero, "tint": zero, "recon": zero, "albedo_pair": zero}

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
    loss_albedo = (scale_invariant_mse(albedo, batch["albedo"], valid)
                   + lo.albedo_abs_weight * _masked_mean((albedo - batch["albedo"]).abs(),
                                                         valid))
    loss_albedo_gradient = zero
    if lo.albedo_gradient_weight > 0.0:
        loss_albedo_gradient = gradient_matching_loss(
            (albedo + LOG_FLOOR).log(), (batch["albedo"] + LOG_FLOOR).log(), mask=mask)
    paired = (batch["partner"] >= 0).nonzero()[:, 0]  # compose_batch always gives partners
    loss_pair = (scale_invariant_mse(albedo[paired], albedo[batch["partner"][paired]])
                 if len(paired) else zero)
    loss_shading = scale_invariant_log_loss(log_shading, (target_lum + LOG_FLOOR).log(), 1.0,
                                            valid)
    lit = (target_lum > 1e-3).to(mask.dtype) * mask
    chroma = batch["shading"] / target_lum.clamp_min(1e-3)
    loss_tint = ((tint - chroma).abs() * lit).sum() / (3 * lit.sum()).clamp_min(1)
    product = albedo * log_shading.exp() * tint
    recon = ((product + LOG_FLOOR).log() - (batch["diffuse"] + LOG_FLOOR).log()).abs()
    keep = batch["unclipped"].float()
    loss_recon = (recon * keep).sum() / (3 * keep.sum()).clamp_min(1.0)
    total = (lo.albedo_weight * loss_albedo + lo.shading_weight * loss_shading
             + lo.tint_weight * loss_tint + lo.recon_weight * loss_recon
             + lo.albedo_pair_weight * loss_pair
             + lo.albedo_gradient_weight * loss_albedo_gradient)
    total = total + depth_total
    return {"loss": total, **losses, "albedo": loss_albedo,
            "albedo_gradient": loss_albedo_gradient, "shading": loss_shading,
            "tint": loss_tint, "recon": loss_recon, "albedo_pair": loss_pair}


__all__ = ["Nets", "align_scale_shift", "angular_loss", "compute_losses", "depth_normal_loss",
           "gradient_matching_loss", "normals_from_depth", "scale_invariant_log_loss",
           "scale_invariant_mse", "ssi_disparity_loss"]
