"""Converting user images (tensors, PIL images, numpy arrays, files) to one batch layout and back.

Inside the library every image is a float ``(B,3,H,W)`` sRGB tensor in [0, 1]. What comes in is
recorded in an :class:`ImageFormat` so the result goes back out in the same type, dtype, layout
and device:

* tensors ``(3,H,W)``/``(B,3,H,W)`` (also 1 or 4 channels), float in [0, 1], uint8 or uint16;
  channels-first only: a channels-last tensor ``(H,W,C)``/``(B,H,W,C)`` is refused with a
  message that says so (a ``(3,H,W)`` and an ``(H,W,3)`` tensor cannot always be told apart);
* PIL images in mode ``RGB``, ``RGBA``, ``L``, ``LA``, ``I;16`` (16-bit), ``I`` (values in
  0..65535, read as 16-bit) or ``F`` (float in [0, 1]); other modes (``P``, ``CMYK``, ``1``, ...)
  are refused by name (:func:`read_image` converts them when reading a file);
* numpy arrays ``(H,W,3)``/``(H,W)``/``(H,W,4)``, uint8, uint16 or float in [0, 1].

Float input: float16 and bfloat16 are computed in float32 and returned in their own dtype.
Values up to :data:`~physlit_aug.checks.IMAGE_RANGE_TOLERANCE` (0.01) outside [0, 1] (the
overshoot of a bicubic resize, float rounding) are clipped; beyond that, or with NaN/Inf, the
error names the item of the batch and prints the real extremes.

Grayscale (1 channel, or 3 equal channels) is relit as a grey RGB image and returned grey: the
luminance of the result, in every channel (so a colour-temperature draw does not tint it); RGBA
is relit on RGB and the alpha channel passes through unchanged.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from physlit_aug import checks
from physlit_aug.physics.color import luminance

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
"""File suffixes (lower case) read as images by the file and folder paths."""

_CHANNELS = (1, 3, 4)
_LOW_PRECISION = (torch.float16, torch.bfloat16)
_UINT16_MAX = 65535.0
_PIL_MODES = ("RGB", "RGBA", "L", "LA", "I;16", "I;16L", "I;16B", "I;16N", "I", "F")
"""PIL modes :func:`to_batch` takes (and returns)."""
_PIL_CONVERSIONS = {"1": "L", "P": "RGB", "PA": "RGBA", "CMYK": "RGB", "YCbCr": "RGB",
                    "LAB": "RGB", "HSV": "RGB", "RGBX": "RGB", "RGBa": "RGBA", "La": "LA"}
"""Modes :func:`read_image` converts before reading (a palette with transparency to RGBA)."""


class UnreadableImageError(ValueError):
    """An image file that cannot be decoded (empty, truncated, not an image, unsupported mode);
    ``path`` and ``reason`` say which and why."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"cannot read image {path}: {reason}")
        self.path = path
        self.reason = reason


@dataclass(frozen=True)
class ImageFormat:
    """How an input image was given: enough to return the result in the same form.

    ``grayscale`` holds, per item of the batch, whether it was grey (1 channel or 3 equal ones).
    """

    kind: str  # "tensor", "pil" or "numpy"
    dtype: Any
    unbatched: bool
    channels: int
    channels_last: bool
    device: torch.device
    pil_mode: str | None = None
    grayscale: tuple[bool, ...] = ()

    @property
    def bit_depth(self) -> int:
        """16 for uint16 input (a 16-bit file, array or tensor), else 8 (floats included)."""
        return 16 if self.dtype in (torch.uint16, np.uint16) else 8


def to_float(name: str, batch: Tensor, batched: bool = True) -> Tensor:
    """An integer image (uint8, uint16) as float32 in [0, 1]; a float image checked (finite, in
    [0, 1] up to the tolerance, which is clipped), float16/bfloat16 as float32.

    ``batched``: dim 0 indexes items (errors name the bad item).
    """
    if batch.dtype == torch.uint8:
        return batch.float() / 255.0
    if batch.dtype == torch.uint16:
        return batch.float() / _UINT16_MAX
    if not batch.is_floating_point():
        raise TypeError(f"{name} must be uint8, uint16 or floating point, got {batch.dtype}")
    if batch.dtype in _LOW_PRECISION:
        batch = batch.float()
    return checks.check_unit_image(name, batch, batched)


def image_to_batch(name: str, image: object) -> tuple[Tensor, bool, torch.dtype]:
    """Validate an sRGB image tensor; return it as float ``(B,3,H,W)``, whether it was unbatched,
    and its original dtype.
    """
    image = checks.check_tensor(name, image)
    if image.ndim not in (3, 4):
        raise ValueError(f"{name} must have shape (3,H,W) or (B,3,H,W), got {tuple(image.shape)}")
    _channels_last_hint(name, image)
    unbatched = image.ndim == 3
    batch = image[None] if unbatched else image
    if batch.shape[1] != 3:
        raise ValueError(
            f"{name} must have 3 channels in dim {0 if unbatched else 1} (channel-first RGB), "
            f"got shape {tuple(image.shape)}"
        )
    return to_float(name, batch, batched=not unbatched), unbatched, image.dtype


def batch_to_image(batch: Tensor, unbatched: bool, dtype: torch.dtype) -> Tensor:
    """Inverse of :func:`image_to_batch`."""
    if dtype == torch.uint8:
        batch = (batch.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    elif dtype == torch.uint16:
        batch = (batch.clamp(0.0, 1.0) * _UINT16_MAX).round().to(torch.int32).to(torch.uint16)
    else:
        batch = batch.to(dtype)
    return batch[0] if unbatched else batch


def grayscale_items(batch: Tensor) -> tuple[bool, ...]:
    """Per item of a ``(B,C,H,W)`` batch: one channel, or the first three channels equal."""
    if batch.shape[1] < 3:
        return (True,) * batch.shape[0]
    equal = (batch[:, 0] == batch[:, 1]) & (batch[:, 1] == batch[:, 2])
    return tuple(bool(v) for v in equal.flatten(1).all(dim=1))


def keep_grayscale(rgb: Tensor, grayscale: tuple[bool, ...] | Tensor) -> Tensor:
    """``rgb`` ``(B,3,H,W)`` with the items flagged grey replaced by their luminance in every
    channel (a new tensor when any is flagged; ``rgb`` itself otherwise)."""
    flags = torch.as_tensor(grayscale, dtype=torch.bool, device=rgb.device)
    if not bool(flags.any()):
        return rgb
    grey = luminance(rgb, dim=1).expand_as(rgb)
    return torch.where(flags.view(-1, 1, 1, 1), grey, rgb)


def _channels_last_hint(name: str, image: Tensor) -> None:
    if image.shape[-3] not in _CHANNELS and image.shape[-1] in _CHANNELS:
        order = "2, 0, 1" if image.ndim == 3 else "0, 3, 1, 2"
        raise ValueError(
            f"{name} has shape {tuple(image.shape)}, which looks channels-last (..., H, W, C); "
            f"tensors must be channels-first (C,H,W) or (B,C,H,W): pass "
            f"{name}.permute({order})")


def _pil_array(name: str, image: Any) -> np.ndarray:
    """The pixels of a PIL image in one of :data:`_PIL_MODES` as an ``(H,W,C)`` array (uint8,
    uint16 or float32)."""
    mode = image.mode
    if mode not in _PIL_MODES:
        raise ValueError(f"{name}: PIL mode {mode!r} is not supported; convert it first (e.g. "
                         f"image.convert('RGB')); supported: {', '.join(_PIL_MODES)}")
    array = np.array(image)  # a writable copy (PIL buffers are read-only)
    if mode.startswith("I;16"):
        array = array.astype(np.uint16)  # native byte order
    elif mode == "I":
        if array.size and (int(array.min()) < 0 or int(array.max()) > _UINT16_MAX):
            raise ValueError(f"{name}: PIL mode 'I' with values in [{int(array.min())}, "
                             f"{int(array.max())}] is not supported (read as 16-bit: 0..65535)")
        array = array.astype(np.uint16)
    elif mode == "F":
        array = array.astype(np.float32)
    return array if array.ndim == 3 else array[:, :, None]


def to_batch(name: str, image: object) -> tuple[Tensor, Tensor | None, ImageFormat]:
    """Return ``(rgb (B,3,H,W) float, alpha (B,1,H,W) or None, format)`` for any supported image."""
    dtype: Any
    if isinstance(image, Tensor):
        if image.ndim not in (3, 4):
            raise ValueError(f"{name} must have shape (C,H,W) or (B,C,H,W) with C in 1, 3, 4; "
                             f"got {tuple(image.shape)}")
        _channels_last_hint(name, image)
        unbatched = image.ndim == 3
        batch = image[None] if unbatched else image
        kind, dtype, channels_last, device, mode = "tensor", image.dtype, False, image.device, None
    elif isinstance(image, np.ndarray):
        if image.ndim == 2:
            array = image[:, :, None]
        elif image.ndim == 3:
            array = image
        else:
            raise ValueError(f"{name} must be an (H,W), (H,W,3) or (H,W,4) array, got "
                             f"shape {image.shape}")
        if array.dtype not in (np.uint8, np.uint16) and not np.issubdtype(array.dtype,
                                                                           np.floating):
            raise TypeError(f"{name} must be uint8, uint16 or floating point, got {array.dtype}")
        batch = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
        # channels_last records whether the array had a channel axis (an (H,W) array comes
        # back as (H,W)).
        unbatched, kind, dtype, device, mode = True, "numpy", array.dtype, torch.device("cpu"), None
        channels_last = image.ndim == 3
    elif _is_pil(image):
        mode = image.mode  # type: ignore[attr-defined]
        array = _pil_array(name, image)
        batch = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)[None]
        unbatched, kind, dtype, channels_last, device = True, "pil", array.dtype, True, \
            torch.device("cpu")
    else:
        raise TypeError(f"{name} must be a torch.Tensor, PIL.Image or numpy.ndarray, got "
                        f"{type(image).__name__}")
    channels = int(batch.shape[1])
    if channels not in _CHANNELS and not (kind == "pil" and channels == 2):
        raise ValueError(f"{name} must have 1, 3 or 4 channels, got {channels} "
                         f"(shape {tuple(batch.shape)})")
    if batch.shape[-1] == 0 or batch.shape[-2] == 0:
        raise ValueError(f"{name} is empty: shape {tuple(batch.shape)}")
    batch = to_float(name, batch, batched=not unbatched)
    alpha = None
    if channels in (2, 4):
        alpha, batch = batch[:, channels - 1:], batch[:, :channels - 1]
    grayscale = grayscale_items(batch)
    if batch.shape[1] == 1:
        batch = batch.expand(-1, 3, -1, -1)
    fmt = ImageFormat(kind, dtype, unbatched, channels, channels_last, device, mode, grayscale)
    return batch, alpha, fmt


def from_batch(rgb: Tensor, alpha: Tensor | None, fmt: ImageFormat) -> Any:
    """Inverse of :func:`to_batch` (``rgb`` float sRGB in [0, 1])."""
    out = rgb
    if fmt.channels in (1, 2):
        out = luminance(rgb, dim=1)
    elif any(fmt.grayscale):
        out = keep_grayscale(rgb, fmt.grayscale)
    if fmt.channels in (2, 4):
        assert alpha is not None
        out = torch.cat([out, alpha.to(out.dtype)], dim=1)
    out = out.clamp(0.0, 1.0)  # a new tensor: the in-place steps below touch only it
    if fmt.kind == "tensor":
        if fmt.dtype == torch.uint8:
            out = out.mul_(255.0).round_().to(torch.uint8)
        elif fmt.dtype == torch.uint16:
            out = out.mul_(_UINT16_MAX).round_().to(torch.int32).to(torch.uint16)
        else:
            out = out.to(fmt.dtype)
        out = out.to(fmt.device)
        return out[0] if fmt.unbatched else out
    array = out[0].permute(1, 2, 0).detach().cpu().numpy()
    if fmt.dtype == np.uint8:
        array = (array * 255.0).round().astype(np.uint8)
    elif fmt.dtype == np.uint16:
        array = (array * _UINT16_MAX).round().astype(np.uint16)
    else:
        array = array.astype(fmt.dtype)
    if fmt.kind == "pil":
        from PIL import Image

        if fmt.pil_mode == "I":
            array = array.astype(np.int32)
        image = Image.fromarray(array[:, :, 0] if fmt.channels == 1 else array)
        return image if image.mode == fmt.pil_mode else image.convert(fmt.pil_mode)
    return array if fmt.channels_last else array[:, :, 0]


def read_image(path: str | Path) -> tuple[Tensor, Tensor | None, ImageFormat]:
    """Decode an image file as :func:`to_batch` does a PIL image: ``(rgb (1,3,H,W) float32,
    alpha or None, format)``.

    The EXIF orientation is applied (``PIL.ImageOps.exif_transpose``: phone photos come upright),
    16-bit images keep their 16 bits (scaled by 65535; ``format.bit_depth`` is 16): grey ones
    through PIL (mode ``I;16``), colour ones (RGB, RGBA, grey with alpha in PNG or TIFF, which
    PIL would cut to 8 bits) through OpenCV. Palette, CMYK and other modes are converted
    (:data:`_PIL_CONVERSIONS`).

    Raises:
        UnreadableImageError: naming the file and why (empty, truncated, not an image, mode).
    """
    from PIL import Image, ImageOps

    path = Path(path)
    try:
        with Image.open(path) as handle:
            if _is_16bit_colour(handle):
                array = _read_16bit_colour(path, handle)
                if array is not None:
                    return to_batch(str(path), array)
            image = ImageOps.exif_transpose(handle)
            image.load()
        mode = image.mode
        if mode in _PIL_CONVERSIONS:
            target = _PIL_CONVERSIONS[mode]
            if mode == "P" and "transparency" in image.info:
                target = "RGBA"
            image = image.convert(target)
        return to_batch(str(path), image)
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
        if isinstance(error, FileNotFoundError):
            raise
        reason = (str(error) or type(error).__name__).removeprefix(f"{path}: ")
        if path.is_file() and path.stat().st_size == 0:
            reason = "the file is empty (0 bytes)"
        raise UnreadableImageError(path, reason) from error


_EXIF_ORIENTATION = 0x0112


def _is_16bit_colour(handle: Any) -> bool:
    """Whether PIL would decode this file's 16-bit colour samples to 8 bits (its raw mode, e.g.
    ``RGB;16B``, says 16 bits while its mode is an 8-bit one)."""
    if handle.mode not in ("RGB", "RGBA", "LA") or not handle.tile:
        return False
    args = handle.tile[0].args
    rawmode = args[0] if isinstance(args, tuple) and args else args
    return isinstance(rawmode, str) and ";16" in rawmode


def _read_16bit_colour(path: Path, handle: Any) -> np.ndarray | None:
    """The ``(H,W,3)`` / ``(H,W,4)`` uint16 RGB(A) pixels of a 16-bit colour file, with its EXIF
    orientation applied; None (PIL's 8-bit decode is used, with a warning) without OpenCV."""
    try:
        import cv2
    except ImportError:  # pragma: no cover - opencv is a dependency of albumentations
        warnings.warn(f"{path}: 16-bit colour read with 8 bits (OpenCV is not installed)",
                      stacklevel=3)
        return None
    handle.load()  # PIL's decode first: a truncated or broken file fails here, by name
    array = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if array is None or array.dtype != np.uint16 or array.ndim != 3:
        return None
    if array.shape[2] == 2:  # grey + alpha
        array = array[:, :, [0, 0, 0, 1]]
    else:
        array = array[:, :, [2, 1, 0, 3][:array.shape[2]]]  # OpenCV's BGR(A) -> RGB(A)
    return np.ascontiguousarray(_orient(array, int(handle.getexif().get(_EXIF_ORIENTATION, 1))))


def _orient(array: np.ndarray, orientation: int) -> np.ndarray:
    """An ``(H,W,C)`` array turned upright from its EXIF orientation (1..8), as
    ``PIL.ImageOps.exif_transpose`` turns an image."""
    if orientation in (5, 6, 7, 8):
        array = array.transpose(1, 0, 2)  # 5: transpose
        array = {6: array[:, ::-1], 7: array[::-1, ::-1], 8: array[::-1]}.get(orientation, array)
    else:
        array = {2: array[:, ::-1], 3: array[::-1, ::-1], 4: array[::-1]}.get(orientation, array)
    return array


def _is_pil(image: object) -> bool:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a dependency of torchvision
        return False
    return isinstance(image, Image.Image)
