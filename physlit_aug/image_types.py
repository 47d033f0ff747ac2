"""Converting user images (tensors, PIL images, numpy arrays) to one batch layout and back.

Inside the library every image is a float ``(B,3,H,W)`` sRGB tensor in [0, 1]. What comes in is
recorded in an :class:`ImageFormat` so the result goes back out in the same type, dtype, layout
and device:

* tensors ``(3,H,W)``/``(B,3,H,W)`` (also 1 or 4 channels), float in [0, 1] or uint8;
* PIL images in mode ``RGB``, ``L`` or ``RGBA``;
* numpy arrays ``(H,W,3)``/``(H,W)``/``(H,W,4)``, uint8 or float in [0, 1].

Grayscale (1 channel) is relit as a grey RGB image and returned as its luminance; RGBA is relit
on RGB and the alpha channel passes through unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from physlit_aug import checks
from physlit_aug.physics.color import luminance

_CHANNELS = (1, 3, 4)


@dataclass(frozen=True)
class ImageFormat:
    """How an input image was given: enough to return the result in the same form."""

    kind: str  # "tensor", "pil" or "numpy"
    dtype: Any
    unbatched: bool
    channels: int
    channels_last: bool
    device: torch.device
    pil_mode: str | None = None


def to_float(name: str, batch: Tensor) -> Tensor:
    """A uint8 image as float in [0, 1]; a float image checked (finite, in [0, 1]) and kept."""
    if batch.dtype == torch.uint8:
        return batch.float() / 255.0
    if not batch.is_floating_point():
        raise TypeError(f"{name} must be uint8 or floating point, got {batch.dtype}")
    checks.check_finite_in_range(name, batch, 0.0, 1.0)
    return batch


def to_batch(name: str, image: object) -> tuple[Tensor, Tensor | None, ImageFormat]:
    """Return ``(rgb (B,3,H,W) float, alpha (B,1,H,W) or None, format)`` for any supported image."""
    if isinstance(image, Tensor):
        if image.ndim not in (3, 4):
            raise ValueError(f"{name} must have shape (C,H,W) or (B,C,H,W) with C in 1, 3, 4; "
                             f"got {tuple(image.shape)}")
        unbatched = image.ndim == 3
        batch = image[None] if unbatched else image
        fmt = ImageFormat("tensor", image.dtype, unbatched, int(batch.shape[1]), False,
                          image.device)
    elif isinstance(image, np.ndarray):
        if image.ndim == 2:
            array = image[:, :, None]
        elif image.ndim == 3:
            array = image
        else:
            raise ValueError(f"{name} must be an (H,W), (H,W,3) or (H,W,4) array, got "
                             f"shape {image.shape}")
        if array.dtype != np.uint8 and not np.issubdtype(array.dtype, np.floating):
            raise TypeError(f"{name} must be uint8 or floating point, got {array.dtype}")
        batch = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
        # channels_last records whether the array had a channel axis (an (H,W) array comes
        # back as (H,W)).
        fmt = ImageFormat("numpy", array.dtype, True, int(batch.shape[1]), image.ndim == 3,
                          torch.device("cpu"))
    elif _is_pil(image):
        mode = image.mode  # type: ignore[attr-defined]
        if mode not in ("RGB", "L", "RGBA"):
            raise ValueError(f"{name}: PIL mode {mode!r} is not supported; convert to RGB, L or "
                             "RGBA first")
        array = np.array(image)  # a writable copy (PIL buffers are read-only)
        if array.ndim == 2:
            array = array[:, :, None]
        batch = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
        fmt = ImageFormat("pil", np.uint8, True, int(batch.shape[1]), True, torch.device("cpu"),
                          mode)
    else:
        raise TypeError(f"{name} must be a torch.Tensor, PIL.Image or numpy.ndarray, got "
                        f"{type(image).__name__}")
    if fmt.channels not in _CHANNELS:
        raise ValueError(f"{name} must have 1, 3 or 4 channels, got {fmt.channels} "
                         f"(shape {tuple(batch.shape)})")
    if batch.shape[-1] == 0 or batch.shape[-2] == 0:
        raise ValueError(f"{name} is empty: shape {tuple(batch.shape)}")
    batch = to_float(name, batch)
    alpha = None
    if fmt.channels == 4:
        alpha = batch[:, 3:4]
        batch = batch[:, :3]
    elif fmt.channels == 1:
        batch = batch.expand(-1, 3, -1, -1)
    return batch, alpha, fmt


def from_batch(rgb: Tensor, alpha: Tensor | None, fmt: ImageFormat) -> Any:
    """Inverse of :func:`to_batch` (``rgb`` float sRGB in [0, 1])."""
    out = rgb
    if fmt.channels == 1:
        out = luminance(rgb, dim=1)
    elif fmt.channels == 4:
        assert alpha is not None
        out = torch.cat([rgb, alpha.to(rgb.dtype)], dim=1)
    out = out.clamp(0.0, 1.0)  # a new tensor: the in-place steps below touch only it
    if fmt.kind == "tensor":
        if fmt.dtype == torch.uint8:
            out = out.mul_(255.0).round_().to(torch.uint8)
        else:
            out = out.to(fmt.dtype)
        out = out.to(fmt.device)
        return out[0] if fmt.unbatched else out
    array = out[0].permute(1, 2, 0).detach().cpu().numpy()
    if fmt.kind == "pil":
        from PIL import Image

        array = (array * 255.0).round().astype(np.uint8)
        return Image.fromarray(array[:, :, 0] if fmt.channels == 1 else array, mode=fmt.pil_mode)
    if fmt.dtype == np.uint8:
        array = (array * 255.0).round().astype(np.uint8)
    else:
        array = array.astype(fmt.dtype)
    return array if fmt.channels_last else array[:, :, 0]


def _is_pil(image: object) -> bool:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a dependency of torchvision
        return False
    return isinstance(image, Image.Image)
