"""Loss terms of physics-guided direction learning (the seed document, Secs. 4.4 and 5.6).

One function per term; each returns a scalar and is differentiable in its first argument(s).
Images are ``(B,3,H,W)``; shading ``(B,1|3,H,W)`` linear; normals ``(B,3,H,W)`` unit.

* :func:`albedo_consistency` ``|A_relit - A|_1``: the edit keeps the materials.
* :func:`geometric_loss`: relit shading gradients, damped where the geometry is flat (normals
  constant between neighbours) and free across creases.
* :func:`photometric_loss`: relit shading against the physics shading of the target lighting.
* :func:`perceptual_loss`: VGG features when local weights are given, otherwise multi-scale SSIM
  plus an image-gradient L1 (:func:`structural_loss`).
* :func:`distinction_loss`: cross-entropy of a classifier that names the direction from its edit.
* :func:`diversity_loss`: squared correlation between the effects of different directions.
* :func:`magnitude_penalty` ``mean |Delta W+|^2`` and :func:`saturation_penalty` (pixel values
  pushed outside ``[0, 1]``).

References:
    The seed document (physics-guided latent relighting), Secs. 4.4 and 5.6.
    Z. Wang, E. P. Simoncelli, A. C. Bovik, "Multiscale structural similarity", 2003.
    J. Johnson, A. Alahi, L. Fei-Fei, "Perceptual losses for real-time style transfer", 2016.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.latent.inversion import multiscale_ssim_loss

FLAT_NORMAL_SCALE = 0.1
"""Normal change between neighbours (``|n_p - n_q|``) at which a region stops counting as flat."""
LOG_EPS = 1e-3
"""Offset inside logarithms of shading."""

Perceptual = Callable[[Tensor, Tensor], Tensor]


def albedo_consistency(albedo_relit: Tensor, albedo: Tensor) -> Tensor:
    """Mean absolute difference of the two albedos.

    Example:
        >>> albedo_consistency(torch.ones(1, 3, 2, 2), torch.zeros(1, 3, 2, 2)).item()
        1.0
    """
    return (albedo_relit - albedo).abs().mean()


def _differences(x: Tensor) -> tuple[Tensor, Tensor]:
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


def flatness_weights(normals: Tensor, scale: float = FLAT_NORMAL_SCALE) -> tuple[Tensor, Tensor]:
    """``exp(-|n_p - n_q| / scale)`` for horizontal and vertical neighbours: 1 on planes,
    -> 0 across creases and object boundaries.

    Example:
        >>> n = torch.zeros(1, 3, 2, 3); n[:, 2] = -1.0
        >>> [w.min().item() for w in flatness_weights(n)]
        [1.0, 1.0]
    """
    dx, dy = _differences(normals)
    return (torch.exp(-(dx * dx).sum(1, keepdim=True).sqrt() / scale),
            torch.exp(-(dy * dy).sum(1, keepdim=True).sqrt() / scale))


def geometric_loss(shading_relit: Tensor, normals: Tensor,
                   scale: float = FLAT_NORMAL_SCALE) -> Tensor:
    """Gradients of log relit shading, weighted by :func:`flatness_weights` of the normals.

    Shading on a plane lit by distant light varies slowly; a change of the geometry (a crease) is
    where it may jump. Texture-like shading on flat regions is penalised.

    Example:
        >>> n = torch.zeros(1, 3, 4, 4); n[:, 2] = -1.0
        >>> geometric_loss(torch.ones(1, 1, 4, 4), n).item()
        0.0
    """
    log_s = torch.log(shading_relit.clamp_min(0.0) + LOG_EPS)
    gx, gy = _differences(log_s)
    wx, wy = flatness_weights(normals, scale)
    return 0.5 * ((wx * gx.abs()).mean() + (wy * gy.abs()).mean())


def photometric_loss(shading_relit: Tensor, shading_physics: Tensor,
                     per_image: bool = False) -> Tensor:
    """L1 between log shadings (relative error: bright and dark regions count alike); with
    ``per_image`` one value per batch element ``(B,)`` (their mean is the loss).

    Example:
        >>> s = torch.rand(2, 1, 3, 3) + 0.1
        >>> photometric_loss(s, s).item()
        0.0
        >>> photometric_loss(s, s.flip(0), per_image=True).shape
        torch.Size([2])
    """
    error = (torch.log(shading_relit.clamp_min(0.0) + LOG_EPS)
             - torch.log(shading_physics.clamp_min(0.0) + LOG_EPS)).abs()
    return error.flatten(1).mean(1) if per_image else error.mean()


def image_gradient_loss(x: Tensor, y: Tensor) -> Tensor:
    """L1 between the horizontal and vertical finite differences of two images.

    Example:
        >>> image_gradient_loss(torch.ones(1, 3, 4, 4), 2 * torch.ones(1, 3, 4, 4)).item()
        0.0
    """
    (xx, xy), (yx, yy) = _differences(x), _differences(y)
    return 0.5 * ((xx - yx).abs().mean() + (xy - yy).abs().mean())


def structural_loss(x: Tensor, y: Tensor, scales: int = 3) -> Tensor:
    """The fallback perceptual loss: ``(1 - MS-SSIM) + gradient L1`` (images in ``[0, 1]``).

    Example:
        >>> x = torch.rand(1, 3, 16, 16)
        >>> round(structural_loss(x, x).item(), 6)
        0.0
    """
    return multiscale_ssim_loss(x, y, scales=scales) + image_gradient_loss(x, y)


def perceptual_loss(x: Tensor, y: Tensor, features: Perceptual | None = None) -> Tensor:
    """Perceptual distance of relit images ``x`` to physics renders ``y`` (``[0, 1]``).

    Args:
        x: relit images.
        y: targets.
        features: a perceptual distance ``(x, y) -> scalar`` built from local VGG/LPIPS weights
            (e.g. ``physlit_aug.latent.inversion.VGGPerceptualLoss``); ``None``:
            :func:`structural_loss`.

    Example:
        >>> x = torch.rand(1, 3, 16, 16)
        >>> perceptual_loss(x, x).abs().item() < 1e-6
        True
    """
    if features is None:
        return structural_loss(x, y)
    return features(x, y)


def distinction_loss(logits: Tensor, directions: Tensor) -> Tensor:
    """Cross-entropy of a classifier naming the direction ``k`` of each edit.

    ``ln K`` at chance; the seed's target is well below it.

    Example:
        >>> round(distinction_loss(torch.zeros(2, 4), torch.tensor([0, 3])).item(), 4)  # ln 4
        1.3863
    """
    return F.cross_entropy(logits, directions)


def diversity_loss(effects: Tensor, directions: Tensor) -> Tensor:
    """Mean squared cosine similarity between effects of *different* directions.

    Args:
        effects: ``(B, ...)`` what each edit did (e.g. relit minus original image).
        directions: ``(B,)`` the direction of each edit.

    Returns:
        Scalar in ``[0, 1]``; 0 when effects of different directions are orthogonal (or when all
        edits used one direction).

    Example:
        >>> e = torch.tensor([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0], [1.0, -1.0, 0.0]])
        >>> round(diversity_loss(e, torch.tensor([0, 1, 2])).item(), 6)  # cos^2: 1/4, 1, 1/4
        0.5
    """
    flat = effects.flatten(1)
    flat = flat - flat.mean(dim=1, keepdim=True)
    flat = flat / (flat * flat).sum(dim=1, keepdim=True).clamp_min(1e-12).sqrt()
    cosine = flat @ flat.T
    different = directions[:, None] != directions[None, :]
    if not bool(different.any()):
        return cosine.sum() * 0.0
    return cosine[different].square().mean()


def magnitude_penalty(delta: Tensor) -> Tensor:
    """Mean over the batch of ``|Delta W+|^2`` (summed over layers and channels, per layer
    count: the mean squared offset of one W+ layer).

    Example:
        >>> magnitude_penalty(torch.ones(2, 4, 3)).item()
        3.0
    """
    return delta.square().sum(dim=-1).mean()


def saturation_penalty(image: Tensor) -> Tensor:
    """How far pixel values go outside ``[0, 1]`` (mean of ``relu(x - 1) + relu(-x)``): an edit
    that blows out to white or crushes to black is a clipped, unphysical one.

    Example:
        >>> saturation_penalty(torch.tensor([-0.5, 0.5, 1.5])).item()
        0.3333333432674408
    """
    return (F.relu(image - 1.0) + F.relu(-image)).mean()


__all__ = [
    "albedo_consistency",
    "distinction_loss",
    "diversity_loss",
    "flatness_weights",
    "geometric_loss",
    "image_gradient_loss",
    "magnitude_penalty",
    "perceptual_loss",
    "photometric_loss",
    "saturation_penalty",
    "structural_loss",
]
