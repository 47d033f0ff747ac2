"""Resampling a depth map with holes (what the torchvision adapter's ``Depth`` and ``SceneMaps``
tv_tensors do where a v2 transform interpolates): normalised convolution, so a hole never pulls
its neighbours toward zero.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["MIN_VALID_FRACTION", "resample_depth"]

MIN_VALID_FRACTION = 0.5
"""A resampled depth pixel is valid when at least this fraction of its footprint was valid."""


def resample_depth(depth: Tensor, warp: Any) -> Tensor:
    """Warp a depth map by normalised convolution: ``warp(d * v) / warp(v)`` where ``warp(v)``
    (the valid fraction of the footprint, ``v = depth > 0``) is at least
    :data:`MIN_VALID_FRACTION`, else ``0`` (a hole).

    Args:
        depth: ``(..., H, W)`` floating point; ``<= 0`` or non-finite pixels are holes.
        warp: a linear map of ``(N, 2, H, W)`` images, filling with ``0`` outside the input.

    Returns:
        ``(..., H', W')``.

    Reference:
        H. Knutsson, C.-F. Westin, "Normalized and Differential Convolution", CVPR 1993.

    Example:
        >>> import torch
        >>> from torchvision.transforms.v2 import functional as F
        >>> d = torch.tensor([[2.0, 4.0], [0.0, 4.0]])
        >>> half = lambda x: F.resize_image(x, [1, 1], antialias=True)
        >>> resample_depth(d, half).tolist()  # the hole is left out of the average
        [[3.3333332538604736]]
    """
    height, width = depth.shape[-2:]
    flat = depth.reshape(-1, height, width)
    valid = torch.isfinite(flat) & (flat > 0)
    weight = valid.to(flat.dtype)
    stacked = torch.stack([torch.where(valid, flat, torch.zeros_like(flat)), weight], dim=1)
    warped = warp(stacked)
    total, coverage = warped[:, 0], warped[:, 1]
    out = torch.where(coverage >= MIN_VALID_FRACTION,
                      total / coverage.clamp_min(MIN_VALID_FRACTION), torch.zeros_like(total))
    return out.reshape(*depth.shape[:-2], *out.shape[-2:])
