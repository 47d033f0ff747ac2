"""Image and geometry metrics the evaluations share: PSNR, the angle between normals, depth
AbsRel after a least-squares scale and shift, scale-invariant MSE. All return one value per
image of the batch.
"""

from __future__ import annotations

import torch
from torch import Tensor

EPS = 1e-6
"""Floor of the denominators (depth in AbsRel, the prediction's energy in the scale fit)."""


def psnr(x: Tensor, y: Tensor) -> Tensor:
    """Per-image PSNR in dB of images in ``[0, 1]``, ``(B,...) -> (B,)`` (the mean squared error
    floored at 1e-10, so equal images score 100 dB).

    Example:
        >>> x, y = torch.zeros(2, 3, 2, 2), torch.full((2, 3, 2, 2), 0.1)
        >>> [round(value, 3) for value in psnr(x, y).tolist()]
        [20.0, 20.0]
    """
    return 10.0 * torch.log10(1.0 / (x - y).square().flatten(1).mean(1).clamp_min(1e-10))

def angular_error_deg(predicted: Tensor, target: Tensor) -> Tensor:
    """Per-pixel angle in degrees between unit normals ``(B,3,H,W)`` -> ``(B,H,W)``.

    Example:
        >>> n = torch.zeros(1, 3, 1, 1); n[:, 2] = -1
        >>> m = torch.zeros(1, 3, 1, 1); m[:, 0] = 1
        >>> angular_error_deg(n, m).item()
        90.0
    """
    cosine = (predicted * target).sum(dim=1).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cosine))

def aligned_absrel(predicted: Tensor, target: Tensor) -> Tensor:
    """Per-image AbsRel after the least-squares scale and shift of ``predicted``, ``(B,)``.

    Example:
        >>> d = torch.rand(2, 1, 4, 4) + 1
        >>> bool(aligned_absrel(3 * d + 1, d).max() < 1e-4)
        True
    """
    p, t = predicted.flatten(1).double(), target.flatten(1).double()
    design = torch.stack([p, torch.ones_like(p)], dim=-1)
    solution = torch.linalg.lstsq(design, t[..., None]).solution
    aligned = (design @ solution)[..., 0]
    return ((aligned - t).abs() / t.clamp_min(EPS)).mean(1).float()

def si_mse(predicted: Tensor, target: Tensor) -> Tensor:
    """Per-image scale-invariant MSE, ``(B,)``: ``min_c mean((c p - t)^2)``.

    Example:
        >>> x = torch.rand(2, 3, 4, 4)
        >>> bool(si_mse(5 * x, x).max() < 1e-10)
        True
    """
    p, t = predicted.flatten(1).double(), target.flatten(1).double()
    scale = (p * t).sum(1, keepdim=True) / p.square().sum(1, keepdim=True).clamp_min(EPS)
    return (scale * p - t).square().mean(1).float()
