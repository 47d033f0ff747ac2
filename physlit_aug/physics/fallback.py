"""Graceful failure: where the scene estimate is unreliable, keep only the smooth part of a relight.

A relight multiplies each pixel by the change of its shading. Where the estimated normals or
depth are wrong, that change carries the estimate's errors (blotches, false edges) into the
image. :func:`smooth_change` keeps the change as computed where the scene's ``confidence`` is 1
and replaces it by its low-passed version where the confidence is 0, on the sRGB ratio
``relit / image``, so a uniform gain passes unchanged and the image's own texture is never
blurred (only the change is).

The confidence comes from the estimators' agreement with themselves
(:func:`mirror_confidence`): the scene is estimated from the image and from its mirror image,
and pixels whose two normals disagree are not trusted. On the path-traced evaluation scenes the
disagreement ranks the normals' true error (Spearman 0.48; the quarter of pixels trusted least
have a median error of 26 deg against 9 deg elsewhere, ``benchmarks/results/transfer_eval.md``).

Pixels that show no surface (the scene's ``mask`` is ``False``: sky, void, holes in a given
depth) keep their values: they emit or are unknown, and no light added to the scene changes
them (:class:`Fallback` with ``surface``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

CONFIDENCE_DEG = 10.0
"""Angle between the two normal estimates at which the confidence is ``exp(-1)``."""

SMOOTH_CELLS = 20
"""The smooth part of a change is its average over cells of ``1 / SMOOTH_CELLS`` of the image's
longer side (8 pixels at 160), bilinearly interpolated: shading from lights, not from surface
detail."""

RATIO_EPS = 1.0 / 64.0
"""Offset of the sRGB values in the log ratio (dark pixels' ratios stay finite and tame)."""


def mirror_confidence(normals: Tensor, mirrored: Tensor) -> Tensor:
    """Per-pixel confidence ``exp(-(angle / CONFIDENCE_DEG)^2)`` in ``[0, 1]``, ``(B,1,H,W)``.

    Args:
        normals: unit normals ``(B,3,H,W)`` estimated from the image.
        mirrored: unit normals estimated from the left-right mirrored image, mirrored back
            (pixels and the x component), ``(B,3,H,W)``.
    """
    cosine = (normals * mirrored).sum(dim=1, keepdim=True).clamp(-1.0, 1.0)
    angle = torch.rad2deg(torch.arccos(cosine))
    return torch.exp(-(angle / CONFIDENCE_DEG).square())


def mirror_back(normals: Tensor) -> Tensor:
    """Normals of a left-right mirrored image brought back to the original: pixels flipped,
    the x component negated."""
    back = normals.flip(-1)
    return torch.cat([-back[:, :1], back[:, 1:]], dim=1)


@functools.lru_cache(maxsize=32)
def cell_interpolation(size: int, cell: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``(size, cells)`` matrix interpolating cell values linearly between the cells' centres
    (constant beyond the first and last centre); the last cell may be partial."""
    cells = -(-size // cell)
    if cells == 1:
        return torch.ones(size, 1, dtype=dtype, device=device)
    starts = torch.arange(cells, dtype=torch.float64) * cell
    centres = (starts + (starts + cell).clamp(max=size) - 1.0) / 2.0
    x = torch.arange(size, dtype=torch.float64)
    k = (torch.searchsorted(centres, x, right=True) - 1).clamp(0, cells - 2)
    w = ((x - centres[k]) / (centres[k + 1] - centres[k])).clamp(0.0, 1.0)
    matrix = torch.zeros(size, cells, dtype=torch.float64)
    rows = torch.arange(size)
    matrix[rows, k] = 1.0 - w
    matrix[rows, k + 1] += w
    return matrix.to(dtype=dtype, device=device)


def low_pass(x: Tensor) -> Tensor:
    """The smooth part of ``x`` ``(B,C,H,W)``: cell averages (:data:`SMOOTH_CELLS` over the
    longer side), interpolated linearly between the cells' centres back to ``(H, W)`` (two small
    matrix products: a quarter of the cost of ``F.interpolate`` on the CPU)."""
    height, width = x.shape[-2:]
    cell = max(1, round(max(height, width) / SMOOTH_CELLS))
    if cell == 1:
        return x
    small = F.avg_pool2d(x, cell, cell, ceil_mode=True, count_include_pad=False)
    rows = cell_interpolation(height, cell, x.dtype, x.device)
    columns = cell_interpolation(width, cell, x.dtype, x.device)
    return (rows @ small) @ columns.T  # the large product last: one matrix product over rows


@dataclass(frozen=True)
class Fallback:
    """What a relight's last step needs of an image and its scene, computed once per scene (a
    transform keeps it in its context): the ``image``, ``base`` the offset image ``image + e``,
    ``distrust`` ``1 - confidence`` spread over the three channels (dense, so the blend does not
    broadcast; None: the scene is trusted) and ``outside`` the bool ``(B,1,H,W)`` pixels without
    a surface (None: there are none), which keep their values."""

    image: Tensor
    base: Tensor
    distrust: Tensor | None
    outside: Tensor | None = None

    @classmethod
    def of(cls, image: Tensor, confidence: Tensor | None,
           surface: Tensor | None = None) -> Fallback:
        distrust = (None if confidence is None
                    else (1.0 - confidence.to(image.dtype)).expand_as(image).contiguous())
        return cls(image=image, base=image + RATIO_EPS, distrust=distrust,
                   outside=None if surface is None else ~surface)

    @classmethod
    def of_scene(cls, image: Tensor, confidence: Tensor | None,
                 mask: Tensor | None) -> Fallback | None:
        """The fallback of an image whose scene has this ``confidence`` and surface ``mask``;
        None when it would change nothing (no confidence, every pixel a surface). Checking the
        mask is a host synchronisation: once per scene."""
        surface = None if mask is None or bool(mask.all()) else mask
        if confidence is None and surface is None:
            return None
        return cls.of(image, confidence, surface)

    def __call__(self, relit: Tensor) -> Tensor:
        """:func:`smooth_change` of ``relit`` (the relight of this image), with the pixels
        without a surface put back."""
        if self.distrust is not None:
            base = self.base.to(relit.dtype)
            ratio = (relit + RATIO_EPS).div_(base)
            if self.outside is not None:  # no change comes from the sky into the smooth part
                ratio.masked_fill_(self.outside, 1.0)
            smooth = low_pass(ratio) - ratio  # not in place: low_pass may return ratio itself
            blended = ratio.addcmul_(self.distrust.to(relit.dtype), smooth)
            relit = blended.mul_(base).sub_(RATIO_EPS).clamp_(0.0, 1.0)
        if self.outside is not None:
            relit = torch.where(self.outside, self.image.to(relit.dtype), relit)
        return relit


def smooth_change(image: Tensor, relit: Tensor, confidence: Tensor | None,
                  surface: Tensor | None = None) -> Tensor:
    """``relit`` with its change from ``image`` falling back to the smooth part where
    ``confidence`` is low, and ``image`` itself where ``surface`` is ``False``.

    ``out = (image + e) * (c * r + (1 - c) * low_pass(r)) - e`` with the ratio
    ``r = (relit + e) / (image + e)`` (sRGB, ``e`` = :data:`RATIO_EPS`), clipped to ``[0, 1]``:
    no transcendental function, so it costs a few passes over the image.

    Args:
        image: the input sRGB batch ``(B,3,H,W)`` in ``[0, 1]``.
        relit: its relight, same shape.
        confidence: ``(B,1,H,W)`` in ``[0, 1]`` (1: the relight as computed), or None.
        surface: bool ``(B,1,H,W)``, ``False`` where the image shows no surface, or None.

    Returns:
        sRGB ``(B,3,H,W)`` in ``[0, 1]``, the dtype of ``relit``.

    Example:
        >>> image = torch.rand(1, 3, 16, 16)
        >>> relit = (image + RATIO_EPS) * 0.7 - RATIO_EPS  # one gain of the offset values
        >>> out = smooth_change(image, relit, torch.zeros(1, 1, 16, 16))
        >>> bool(torch.allclose(out, relit.clamp(0, 1), atol=1e-6))  # its own smooth part
        True
    """
    return Fallback.of(image.to(relit.dtype), confidence, surface)(relit)
