"""Argument checks used where data enters the library.

Every public entry point validates its tensors once, here, with messages that name the argument,
the value seen and what was expected (in the spirit of kornia's ``KORNIA_CHECK_SHAPE``). Inside the
library the data is trusted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

UNIT_TOLERANCE = 1e-2


def check_tensor(name: str, value: object) -> Tensor:
    """Raise ``TypeError`` unless ``value`` is a ``torch.Tensor``; return it."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    return value


def check_floating(name: str, value: Tensor) -> None:
    """Raise ``TypeError`` unless ``value`` has a floating-point dtype."""
    if not value.is_floating_point():
        raise TypeError(f"{name} must have a floating-point dtype, got {value.dtype}")


def check_shape(name: str, value: Tensor, pattern: Sequence[int | str | None]) -> None:
    """Check ``value.shape`` against a pattern.

    Args:
        name: argument name used in the message.
        value: tensor to check.
        pattern: one entry per dimension: an ``int`` requires that size, a ``str`` names a size
            (it may be given as ``"C in (1, 3)"``-style text for the message only) and ``None``
            accepts any size. A tuple of ints inside the pattern is not supported; use
            :func:`check_channels` for alternatives.

    Raises:
        ValueError: when the number of dimensions or a fixed size differs.
    """
    expected = "(" + ", ".join("*" if p is None else str(p) for p in pattern) + ")"
    if value.ndim != len(pattern):
        raise ValueError(
            f"{name} must have shape {expected} ({len(pattern)} dims), got {tuple(value.shape)}"
        )
    for size, want in zip(value.shape, pattern, strict=True):
        if isinstance(want, int) and size != want:
            raise ValueError(f"{name} must have shape {expected}, got {tuple(value.shape)}")


def check_channels(name: str, value: Tensor, allowed: Sequence[int], dim: int = 1) -> None:
    """Raise ``ValueError`` unless ``value.shape[dim]`` is one of ``allowed``."""
    if value.shape[dim] not in allowed:
        raise ValueError(
            f"{name} must have {' or '.join(map(str, allowed))} channels in dim {dim}, "
            f"got shape {tuple(value.shape)}"
        )


def check_finite(name: str, value: Tensor) -> None:
    """Raise ``ValueError`` if ``value`` holds NaN or Inf."""
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        n_bad = int((~torch.isfinite(value)).sum())
        raise ValueError(f"{name} contains {n_bad} NaN/Inf values")


def check_range(name: str, value: Tensor, low: float | None, high: float | None) -> None:
    """Raise ``ValueError`` unless every element lies in ``[low, high]``."""
    if value.numel() == 0:
        return
    if low is not None and float(value.min()) < low:
        raise ValueError(f"{name} must be >= {low}, got min {float(value.min()):.6g}")
    if high is not None and float(value.max()) > high:
        raise ValueError(f"{name} must be <= {high}, got max {float(value.max()):.6g}")


def check_finite_in_range(name: str, value: Tensor, low: float = -math.inf,
                          high: float = math.inf) -> None:
    """:func:`check_finite` then :func:`check_range`, in one reduction when all is well: a NaN
    propagates through the minimum and maximum, and an Inf is the minimum or the maximum."""
    if value.numel() == 0:
        return
    smallest, largest = torch.stack(torch.aminmax(value)).tolist()
    if math.isfinite(smallest) and math.isfinite(largest) and low <= smallest and largest <= high:
        return
    check_finite(name, value)
    check_range(name, value, low, high)


def check_unit_vectors(name: str, value: Tensor, dim: int, mask: Tensor | None = None) -> None:
    """Raise ``ValueError`` unless vectors along ``dim`` have unit length (within 1e-2).

    Args:
        name: argument name used in the message.
        value: tensor of vectors.
        dim: the dimension holding the 3 components.
        mask: optional boolean tensor broadcastable to the norm; only masked entries are checked.
    """
    norm = (value * value).sum(dim=dim).sqrt()  # vector_norm is ~20x slower on CPU here
    bad = (norm - 1.0).abs() > UNIT_TOLERANCE
    if mask is not None:
        bad = bad & mask
    if bool(bad.any()):
        worst = float((norm - 1.0).abs().max())
        raise ValueError(
            f"{name} must be unit vectors along dim {dim}; {int(bad.sum())} entries deviate "
            f"(max | |v| - 1 | = {worst:.3g})"
        )


def check_batch(name: str, value: Tensor, batch: int) -> None:
    """Raise ``ValueError`` unless ``value.shape[0]`` equals ``batch``."""
    if value.shape[0] != batch:
        raise ValueError(f"{name} has batch size {value.shape[0]}, expected {batch}")


def check_spatial(name: str, value: Tensor, height: int, width: int) -> None:
    """Raise ``ValueError`` unless the last two dims are ``(height, width)``."""
    if tuple(value.shape[-2:]) != (height, width):
        raise ValueError(
            f"{name} has spatial size {tuple(value.shape[-2:])}, expected {(height, width)}"
        )


IMAGE_RANGE_TOLERANCE = 1e-2
"""How far outside [0, 1] a float image may stray and still be accepted (clipped to [0, 1]):
what a bicubic or Lanczos resize, a JPEG round trip or float16 rounding leave behind."""


def _items(mask: Tensor) -> list[int]:
    """Indices along dim 0 of a batch where ``mask`` (same shape) holds anywhere."""
    return [int(i) for i in mask.flatten(1).any(dim=1).nonzero().flatten()]


def _item_label(name: str, items: Sequence[int], batched: bool) -> str:
    if not batched:
        return name
    shown = ", ".join(map(str, items[:8])) + (", ..." if len(items) > 8 else "")
    return f"{name} item{'s' if len(items) > 1 else ''} {shown}"


def check_unit_image(name: str, batch: Tensor, batched: bool = True,
                     tolerance: float = IMAGE_RANGE_TOLERANCE) -> Tensor:
    """A float image batch ``(B,...)`` checked to be finite and in ``[0, 1]`` up to
    ``tolerance``; values inside the tolerance band are clipped (a copy only when needed).

    Errors name the bad items of the batch (``batched``) and print the real extremes with nine
    significant digits.

    Example:
        >>> check_unit_image("image", torch.tensor([[-0.004, 0.5, 1.003]])).tolist()
        [[0.0, 0.5, 1.0]]
    """
    if batch.numel() == 0:
        return batch
    smallest, largest = torch.stack(torch.aminmax(batch)).tolist()
    if 0.0 <= smallest and largest <= 1.0:
        return batch
    low, high = -tolerance, 1.0 + tolerance
    if math.isfinite(smallest) and math.isfinite(largest) and low <= smallest and largest <= high:
        return batch.clamp(0.0, 1.0)
    finite = torch.isfinite(batch)
    if not bool(finite.all()):
        items = _items(~finite)
        raise ValueError(f"{_item_label(name, items, batched)} contain"
                         f"{'s' if not batched or len(items) == 1 else ''} "
                         f"{int((~finite).sum())} NaN/Inf values")
    items = _items((batch < low) | (batch > high))
    raise ValueError(
        f"{_item_label(name, items, batched)}: values must lie in [0, 1] (within "
        f"{tolerance:g}, which is clipped), got min {smallest:.9g}, max {largest:.9g}; "
        "scale the image to [0, 1] (a uint8 image may be given as it is)")
