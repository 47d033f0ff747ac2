"""``SceneMaps``: an image's estimated scene as a tv_tensor that follows crops, flips and resizes.

A scene is estimated once per source image (or read from the :class:`~physlit_aug.cache.
SceneCache`) and travels with the sample as per-pixel maps, channel-first::

    channel 0      depth (> 0; 0 marks a hole, e.g. uncovered by padding)
    channels 1-3   unit normals, OpenCV camera frame (x right, y down, toward the camera)
    channels 4..   the estimators' shading E / pi (1 or 3 channels)
    last           the estimate's confidence in [0, 1], when the scene has one (6 or 8 channels)

It is a subclass of ``tv_tensors.Mask``, so torchvision v2 transforms move it with the image:
crops and padding cut or extend it (padding makes holes whatever the ``fill``), resizes and
resized crops resample depth hole-aware like a :class:`~physlit_aug.adapters.torchvision.Depth`
and normals and shading bilinearly (antialiased when shrinking), and flips mirror it, with the
normals' x (horizontal flip) or y (vertical flip) negated, since a mirrored image shows the
mirrored surface. Rotations, affine, perspective and elastic warps would have to turn the
normals with the pixels; they are refused with a message (put them after ``PhysicsRelight``).

When a sample holds ``SceneMaps``, :class:`~physlit_aug.adapters.torchvision.PhysicsRelight`
builds the scene of the image as it is at that point from them (:func:`maps_to_scene`: the
albedo from the image, as :func:`~physlit_aug.cache.expand_scene` does) instead of estimating
it, so a random crop of a cached image costs no estimation. The camera follows the transform's
field of view at the current size, as for ``Depth``.

Example:
    >>> import torch
    >>> from torchvision.transforms import v2
    >>> n = torch.zeros(3, 8, 8); n[0] = 0.6; n[2] = -0.8
    >>> maps = SceneMaps(torch.cat([torch.full((1, 8, 8), 2.0), n, torch.ones(1, 8, 8)]))
    >>> flipped = v2.RandomHorizontalFlip(p=1.0)(maps)
    >>> type(flipped).__name__, flipped[1, 0, 0].item()  # the normal's x is mirrored
    ('SceneMaps', -0.6000000238418579)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchvision import tv_tensors
from torchvision.transforms import InterpolationMode
from torchvision.transforms.v2 import functional as F

from physlit_aug.adapters.depth_resampling import resample_depth
from physlit_aug.cache import CompactScene, expand_scene
from physlit_aug.estimators.depth import fill_depth_holes
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov
from physlit_aug.physics.scene import SceneEstimate

__all__ = ["SceneMaps", "maps_to_scene", "scene_maps"]

NORMAL_CHANNELS = slice(1, 4)
SHADING_START = 4


CHANNELS = {5: (1, False), 6: (1, True), 7: (3, False), 8: (3, True)}
"""Channel count -> (shading channels, whether the last channel is the confidence)."""


class SceneMaps(tv_tensors.Mask):
    """Depth, normals, shading and confidence of an image, ``(C,H,W)`` or ``(B,C,H,W)`` float
    with ``C`` in 5..8 (see the module docstring for the channels)."""


def scene_maps(scene: SceneEstimate | CompactScene, size: tuple[int, int] | None = None
               ) -> SceneMaps:
    """The :class:`SceneMaps` ``(B,C,H,W)`` of a scene (a :class:`SceneEstimate`, or a
    :class:`~physlit_aug.cache.CompactScene` upsampled to ``size``, the image's ``(H, W)``).

    Example:
        >>> import torch
        >>> from physlit_aug.estimators.api import estimate
        >>> scene = estimate(torch.rand(3, 32, 32), depth=torch.full((1, 32, 32), 2.0),
        ...                  intrinsics="retinex")
        >>> scene_maps(scene).shape
        torch.Size([1, 5, 32, 32])
    """
    maps = [scene.depth.float(), scene.normals.float(), scene.shading.float()]
    if scene.confidence is not None:
        maps.append(scene.confidence.float())
    target = size if size is not None else (int(maps[0].shape[-2]), int(maps[0].shape[-1]))
    if tuple(maps[0].shape[-2:]) != tuple(target):
        maps = [torch.nn.functional.interpolate(x, size=target, mode="bilinear",
                                                align_corners=False) for x in maps]
    depth = maps[0]
    if scene.mask is not None:
        mask = scene.mask
        if tuple(mask.shape[-2:]) != tuple(target):
            mask = torch.nn.functional.interpolate(mask.float(), size=target) > 0.5
        depth = torch.where(mask, depth, torch.zeros_like(depth))
    return SceneMaps(torch.cat([depth, *maps[1:]], dim=1))


def maps_to_scene(image: Tensor, maps: Tensor, fov_deg: float | None = None) -> SceneEstimate:
    """The :class:`SceneEstimate` of ``image`` (float sRGB ``(B,3,H,W)``) from its maps
    ``(B,C,H,W)`` (or ``(C,H,W)``, shared by the batch) at the same size: holes (depth ``<= 0``)
    filled from their neighbours and masked out, the camera from ``fov_deg`` (None:
    :data:`~physlit_aug.physics.geometry.DEFAULT_FOV_DEG`), the albedo from the image
    (:func:`~physlit_aug.cache.expand_scene`)."""
    plain = maps.as_subclass(Tensor).to(device=image.device, dtype=image.dtype)
    if plain.ndim == 3:
        plain = plain[None]
    batch, _, height, width = image.shape
    if plain.ndim != 4 or plain.shape[1] not in CHANNELS:
        raise ValueError(f"SceneMaps must have shape (C,H,W) or (B,C,H,W) with C in 5..8 "
                         f"(depth, normals, 1 or 3 shading channels, optionally the confidence), "
                         f"got {tuple(maps.shape)}")
    shading_channels, has_confidence = CHANNELS[int(plain.shape[1])]
    if tuple(plain.shape[-2:]) != (height, width):
        raise ValueError(f"SceneMaps are {tuple(plain.shape[-2:])}, the image is "
                         f"{(height, width)}: move them with the same transforms")
    if plain.shape[0] not in (1, batch):
        raise ValueError(f"SceneMaps have batch size {plain.shape[0]}, the image has {batch}")
    plain = plain.expand(batch, -1, -1, -1)
    depth = plain[:, :1]
    valid = torch.isfinite(depth) & (depth > 0)
    if not bool(valid.flatten(1).any(dim=1).all()):
        raise ValueError("SceneMaps hold an image without any valid depth pixel")
    mask = None
    if not bool(valid.all()):
        depth = fill_depth_holes(torch.where(valid, depth, torch.zeros_like(depth)), valid)
        mask = valid
    K = intrinsics_from_fov(DEFAULT_FOV_DEG if fov_deg is None else float(fov_deg), height,
                            width, batch_size=batch, device=image.device, dtype=image.dtype)
    shading_end = SHADING_START + shading_channels
    confidence = plain[:, shading_end:].clamp(0.0, 1.0) if has_confidence else None
    compact = CompactScene(depth=depth, normals=plain[:, NORMAL_CHANNELS],
                           shading=plain[:, SHADING_START:shading_end].clamp_min(0.0), K=K,
                           mask=mask, confidence=confidence)
    return expand_scene(image, compact)


def _wrap(out: Tensor, like: SceneMaps) -> SceneMaps:
    return tv_tensors.wrap(out, like=like)


def _resample(inpt: SceneMaps, warp: Any) -> SceneMaps:
    """Depth hole-aware (normalised convolution), the other channels plainly, by ``warp``."""
    plain = inpt.as_subclass(Tensor)
    depth = resample_depth(plain[..., :1, :, :], warp)
    rest = warp(plain[..., 1:, :, :].reshape(-1, plain.shape[-3] - 1, *plain.shape[-2:]))
    rest = rest.reshape(*plain.shape[:-3], plain.shape[-3] - 1, *rest.shape[-2:])
    return _wrap(torch.cat([depth, rest], dim=-3), inpt)


def _smooth(interpolation: Any) -> InterpolationMode:
    mode = InterpolationMode(interpolation) if isinstance(interpolation, str) else interpolation
    if mode in (InterpolationMode.NEAREST, InterpolationMode.NEAREST_EXACT):
        return mode
    return InterpolationMode.BILINEAR


@F.register_kernel(F.resize, SceneMaps)
def resize_scene_maps(inpt: SceneMaps, size: list[int] | None, interpolation: Any = "bilinear",
                      max_size: int | None = None, antialias: bool | None = True,
                      **kwargs: Any) -> SceneMaps:
    mode = _smooth(interpolation)
    return _resample(inpt, lambda x: F.resize_image(x, size, interpolation=mode,
                                                    max_size=max_size, antialias=antialias))


@F.register_kernel(F.resized_crop, SceneMaps)
def resized_crop_scene_maps(inpt: SceneMaps, top: int, left: int, height: int, width: int,
                            size: list[int], interpolation: Any = "bilinear",
                            antialias: bool | None = True, **kwargs: Any) -> SceneMaps:
    mode = _smooth(interpolation)
    return _resample(inpt, lambda x: F.resized_crop_image(
        x, top, left, height, width, size, interpolation=mode, antialias=antialias))


def _flipped(inpt: SceneMaps, flip: Any, channel: int) -> SceneMaps:
    out = flip(inpt.as_subclass(Tensor)).clone()
    out[..., channel, :, :] = -out[..., channel, :, :]
    return _wrap(out, inpt)


@F.register_kernel(F.horizontal_flip, SceneMaps)
def horizontal_flip_scene_maps(inpt: SceneMaps, **kwargs: Any) -> SceneMaps:
    """Mirrored left-right: the normals' x component changes sign."""
    return _flipped(inpt, F.horizontal_flip_image, NORMAL_CHANNELS.start)


@F.register_kernel(F.vertical_flip, SceneMaps)
def vertical_flip_scene_maps(inpt: SceneMaps, **kwargs: Any) -> SceneMaps:
    """Mirrored top-bottom: the normals' y component changes sign."""
    return _flipped(inpt, F.vertical_flip_image, NORMAL_CHANNELS.start + 1)


@F.register_kernel(F.pad, SceneMaps)
def pad_scene_maps(inpt: SceneMaps, padding: list[int], fill: Any = None,
                   padding_mode: str = "constant", **kwargs: Any) -> SceneMaps:
    """Constant padding makes holes (all channels ``0``) whatever the transform's ``fill``."""
    return _wrap(F.pad_image(inpt.as_subclass(Tensor), padding, fill=0,
                             padding_mode=padding_mode), inpt)


def _refuse(name: str) -> Any:
    def kernel(inpt: SceneMaps, *args: Any, **kwargs: Any) -> SceneMaps:
        raise TypeError(f"SceneMaps cannot go through {name}: it would have to rotate the "
                        "normals with the pixels; put PhysicsRelight before it (crops, flips, "
                        "resizes and padding are supported)")
    return kernel


for _functional in (F.rotate, F.affine, F.perspective, F.elastic):
    F.register_kernel(_functional, SceneMaps)(_refuse(_functional.__name__))
