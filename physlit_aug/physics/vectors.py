"""Vector length and normalisation along a dimension.

``(x * x).sum(dim).sqrt()`` rather than ``torch.linalg.vector_norm``: on CPU the latter is
about 20x slower for the channel dimension of ``(B,3,H,W)`` tensors (a strided reduction), and the
two agree to rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor

EPS = 1e-12


def length(x: Tensor, dim: int = 1, keepdim: bool = True) -> Tensor:
    """Euclidean length of the vectors along ``dim``.

    Example:
        >>> import torch
        >>> length(torch.tensor([[3.0, 4.0]]), dim=1).item()
        5.0
    """
    return (x * x).sum(dim=dim, keepdim=keepdim).sqrt()


def normalize(x: Tensor, dim: int = 1, eps: float = EPS) -> Tensor:
    """Unit vectors along ``dim`` (zero vectors stay zero).

    Example:
        >>> import torch
        >>> normalize(torch.tensor([[0.0, 2.0]]), dim=1).tolist()
        [[0.0, 1.0]]
    """
    return x / length(x, dim=dim).clamp_min(eps)


def unit_or_facing(vectors: Tensor, eps: float = 1e-6) -> Tensor:
    """Unit normals ``(B,3,H,W)`` along dim 1; vectors shorter than ``eps`` (cancelled in
    resampling or averaging) face the camera, ``(0, 0, -1)``.

    Example:
        >>> import torch
        >>> unit_or_facing(torch.tensor([[0.0, 0.0, 0.0], [0.0, 3.0, 0.0]]).view(2, 3, 1, 1)
        ...                ).flatten(1).tolist()
        [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    """
    norm = length(vectors)
    facing = torch.zeros_like(vectors)
    facing[:, 2] = -1.0
    return torch.where(norm > eps, vectors / norm.clamp_min(eps), facing)
