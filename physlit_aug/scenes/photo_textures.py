"""Albedo textures cut from natural photographs that ship with common Python packages.

The photos come from scikit-image (``skimage.data``), scikit-learn
(``sklearn.datasets.load_sample_images``, when installed) and matplotlib (its sample data). They
split by source photo, deterministically, into a ``"train"`` and an ``"eval"`` set, so that a
scene rendered for evaluation never shows a photo a model trained on. The photos in
:data:`RESERVED` (the ones the figures, benchmarks and examples show) are in neither split.

    bank = texture_bank("train", (64, 64), torch.Generator().manual_seed(0), count=32)
    bank.shape  # (32, 3, 64, 64), linear RGB in [0, 1]

Grey photos (bricks, grass, the moon, ...) are tinted with a random colour per crop; every crop is
remapped to a random albedo range, as walls, floors and objects of one material vary in
brightness but keep their texture.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.physics.color import srgb_to_linear

RESERVED = frozenset({
    "astronaut", "coffee", "chelsea", "cat", "rocket", "stereo_motorcycle", "camera",
    "hubble_deep_field", "immunohistochemistry",
})
"""Photos that figures, benchmarks and examples use (``cat`` is the same photo as ``chelsea``):
never in a texture split."""

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("skimage:brick", "skimage:grass", "skimage:coins", "skimage:moon",
              "skimage:clock", "skimage:retina", "sklearn:china", "matplotlib:grace_hopper"),
    "eval": ("skimage:gravel", "skimage:page", "skimage:text", "sklearn:flower",
             "matplotlib:minduka"),
}
"""Source photos of each split (``package:name``); a photo whose package is missing is skipped."""

MIN_PHOTO_SIDE = 96


def _skimage(name: str) -> np.ndarray:
    import skimage.data

    image = getattr(skimage.data, name)()
    return np.asarray(image)


def _sklearn(name: str) -> np.ndarray:
    from sklearn.datasets import load_sample_image

    return np.asarray(load_sample_image(f"{name}.jpg"))


def _matplotlib(name: str) -> np.ndarray:
    import matplotlib.cbook
    import matplotlib.image

    files = {"grace_hopper": "grace_hopper.jpg", "minduka": "Minduka_Present_Blue_Pack.png"}
    path = matplotlib.cbook.get_sample_data(files[name], asfileobj=False)
    return np.asarray(matplotlib.image.imread(str(path)))


_LOADERS: dict[str, Callable[[str], np.ndarray]] = {
    "skimage": _skimage, "sklearn": _sklearn, "matplotlib": _matplotlib,
}


def _as_rgb_float(image: np.ndarray) -> Tensor:
    """``(3,H,W)`` float in [0, 1] (sRGB) from a grey, RGB or RGBA array of any dtype."""
    array = np.asarray(image)
    if array.dtype == np.uint8:
        values = torch.from_numpy(array.astype(np.float32) / 255.0)
    else:
        values = torch.from_numpy(array.astype(np.float32))
        if values.max() > 1.0:
            values = values / 255.0
    if values.ndim == 2:
        values = values[..., None].expand(-1, -1, 3)
    return values[..., :3].permute(2, 0, 1).contiguous().clamp(0.0, 1.0)


@functools.cache
def load_photo(source: str) -> Tensor | None:
    """The photo ``package:name`` as ``(3,H,W)`` sRGB in [0, 1]; None when its package (or its
    data file) is not available offline.

    Raises:
        ValueError: ``source`` is reserved or names an unknown package.
    """
    package, _, name = source.partition(":")
    if name in RESERVED:
        raise ValueError(f"photo {source!r} is reserved for figures and evaluation")
    if package not in _LOADERS:
        raise ValueError(f"photo {source!r}: unknown package {package!r} "
                         f"(expected one of {sorted(_LOADERS)})")
    try:
        return _as_rgb_float(_LOADERS[package](name))
    except (ImportError, OSError, ValueError, KeyError, AttributeError):
        return None


def split_photos(split: str) -> list[tuple[str, Tensor]]:
    """The available photos of ``split`` (``"train"`` or ``"eval"``), each ``(source, image)``.

    Raises:
        ValueError: unknown split, or no photo of it is available.
    """
    if split not in SPLITS:
        raise ValueError(f"texture split must be one of {sorted(SPLITS)}, got {split!r}")
    photos = []
    for source in SPLITS[split]:
        image = load_photo(source)
        if image is not None and min(image.shape[-2:]) >= MIN_PHOTO_SIDE:
            photos.append((source, image))
    if not photos:
        raise ValueError(f"no photo of texture split {split!r} is available "
                         f"(sources: {SPLITS[split]}); install scikit-image")
    return photos


def _is_grey(image: Tensor) -> bool:
    return bool((image - image.mean(dim=0, keepdim=True)).abs().max() < 0.02)


def random_crop(photo: Tensor, size: tuple[int, int], generator: torch.Generator) -> Tensor:
    """A crop of ``photo`` ``(3,h,w)`` at a random position and scale (a quarter to all of the
    shorter side), randomly flipped, resized to ``size`` (bilinear, antialiased)."""
    _, height, width = photo.shape
    u = torch.rand(4, generator=generator).tolist()
    side = max(8, int(min(height, width) * (0.25 + 0.75 * u[0])))
    aspect = size[1] / size[0]
    crop_h, crop_w = side, min(width, max(8, int(side * aspect)))
    top = int(u[1] * (height - crop_h))
    left = int(u[2] * (width - crop_w))
    crop = photo[:, top:top + crop_h, left:left + crop_w]
    if u[3] < 0.5:
        crop = crop.flip(-1)
    return F.interpolate(crop[None], size=size, mode="bilinear", align_corners=False,
                         antialias=True)[0]


def texture_bank(split: str, size: tuple[int, int], generator: torch.Generator,
                 count: int = 64, albedo_range: tuple[float, float] = (0.05, 0.85)) -> Tensor:
    """``count`` albedo textures ``(count,3,h,w)`` in linear RGB, cropped from the photos of
    ``split``, each remapped to a random albedo interval inside ``albedo_range`` (mean and
    contrast vary; the photo's structure stays). Grey photos get a random tint.

    All randomness comes from ``generator``: the same generator state gives the same bank.
    """
    if count < 1:
        raise ValueError(f"texture_bank: count must be >= 1, got {count}")
    photos = split_photos(split)
    low, high = albedo_range
    textures = []
    for _ in range(count):
        index = int(torch.randint(len(photos), (1,), generator=generator))
        _source, photo = photos[index]
        crop = srgb_to_linear(random_crop(photo, size, generator))
        u = torch.rand(5, generator=generator)
        if _is_grey(photo):
            tint = 0.35 + 0.65 * torch.rand(3, generator=generator)
            crop = crop.mean(dim=0, keepdim=True) * (tint / tint.max())[:, None, None]
        # Remap so the crop's values span [lo, hi] inside albedo_range (per-crop contrast).
        mean = low + (high - low) * (0.15 + 0.7 * float(u[0]))
        spread = (0.2 + 0.8 * float(u[1])) * min(mean - low, high - mean)
        centred = crop - crop.mean()
        scale = spread / centred.abs().amax().clamp_min(1e-4)
        textures.append((mean + centred * scale).clamp(0.0, 1.0))
    return torch.stack(textures)
