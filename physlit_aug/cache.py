"""On-disk cache of scene estimates, so that epochs after the first only re-shade.

An entry stores only what cannot be recomputed cheaply from the image: the estimators' depth,
normals and shading on a coarse grid (:class:`CompactScene`, float16, short side
:data:`CACHE_SHORT_SIDE`: the resolution the bundled networks predict at for images of 128
pixels and more, so little is lost), the camera, the surface mask where it is not all surface
(8 cells to a byte), the estimate's confidence and the image's fitted SH lighting. The
full-resolution scene is rebuilt from the image by :func:`expand_scene`, the same way
:func:`~physlit_aug.estimators.api.estimate` brings working-resolution estimates to full
resolution: depth, normals and shading upsampled, the albedo ``I / S`` from the image (paint
edges stay sharp), then the least-squares shading and the residual. A 256 x 256 image costs
61 KB (15 bytes per grid cell on a 64 x 64 grid: the maps in float16, the confidence in one
byte; a mask adds an eighth of a byte), against 1.7 MB for the full float16 maps.

One safetensors file per image, with JSON metadata: the format version
(:data:`CACHE_FORMAT`) and the SHA-256 of the stored tensors' bytes. An entry of another format
(format 1: full-resolution maps) or whose bytes do not match their checksum is recomputed
with a warning naming it. The key is the SHA-256 of the image content (bytes, shape, dtype)
together with the estimator identity, the library version and the format, so a new estimator,
new weights or a new release never reads stale entries. Writes are atomic (a temporary file in
the same folder, then ``os.replace``: :func:`physlit_aug.io.atomic_write_bytes`, with the mode
the umask gives). Loading never executes code (safetensors holds only
tensors and strings).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from torch import Tensor

from physlit_aug.estimators.retinex import least_squares_shading
from physlit_aug.io import atomic_write_bytes
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.geometry import resize_intrinsics
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.vectors import unit_or_facing

CACHE_FORMAT = 3
"""Version of the entry layout: :class:`CompactScene` with the mask packed 8 pixels to a byte
(2 stored it one byte per cell, 1 held the full-resolution maps)."""

CACHE_SHORT_SIDE = 64
"""Short side of the grid an entry's maps are stored on (never above the image's own)."""

CONFIDENCE_LEVELS = 255
"""The stored confidence is ``round(c * 255)`` in one byte."""

SHADING_RIDGE = 1e-4
"""Weight of the stored shading in the rebuilt least-squares shading (as in ``estimate``)."""


def content_hash(image: Tensor) -> str:
    """SHA-256 of an image tensor's values, shape and dtype."""
    data = image.detach().contiguous().cpu()
    digest = hashlib.sha256()
    digest.update(f"{tuple(data.shape)}|{data.dtype}".encode())
    digest.update(data.view(torch.uint8).numpy().tobytes() if data.dtype != torch.bool
                  else data.numpy().tobytes())
    return digest.hexdigest()


def cache_key(image: Tensor, estimator_identity: str, version: str) -> str:
    """The file stem for ``image`` under a given estimator and library version."""
    digest = hashlib.sha256(
        f"{content_hash(image)}|{estimator_identity}|{version}|{CACHE_FORMAT}".encode())
    return digest.hexdigest()[:40]


def grid_size(height: int, width: int, short_side: int = CACHE_SHORT_SIDE) -> tuple[int, int]:
    """The grid an ``(H, W)`` image's maps are stored on: short side ``short_side``, aspect
    kept, never larger than the image.

    Example:
        >>> grid_size(256, 256), grid_size(480, 640), grid_size(32, 48)
        ((64, 64), (64, 85), (32, 48))
    """
    scale = min(1.0, short_side / min(height, width))
    return max(1, round(height * scale)), max(1, round(width * scale))


def _resample(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Area average when shrinking, bilinear when growing (as the estimators resample)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if size[0] <= x.shape[-2] and size[1] <= x.shape[-1]:
        return F.interpolate(x, size=size, mode="area")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)



@dataclass(frozen=True)
class CompactScene:
    """The part of a :class:`SceneEstimate` that the image cannot give back, on a coarse grid.

    ``depth`` ``(B,1,h,w)``, ``normals`` ``(B,3,h,w)``, ``shading`` ``(B,1|3,h,w)`` (the
    estimators' shading, ``E / pi``), ``K`` ``(B,3,3)`` for the grid, ``mask`` ``(B,1,h,w)`` bool
    or None (all valid), ``confidence`` ``(B,1,h,w)`` in ``[0, 1]`` or None (the scene's
    :attr:`~physlit_aug.physics.scene.SceneEstimate.confidence`). Float maps are float16 when
    stored (the confidence in 256 levels, one byte), any float dtype in memory.
    """

    depth: Tensor
    normals: Tensor
    shading: Tensor
    K: Tensor
    mask: Tensor | None = None
    confidence: Tensor | None = None

    @property
    def grid(self) -> tuple[int, int]:
        return int(self.depth.shape[-2]), int(self.depth.shape[-1])

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> CompactScene:
        """Move every tensor; ``dtype`` applies to float maps (``K`` stays float32 or above)."""
        moved: dict[str, Tensor | None] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None or not value.is_floating_point():
                moved[f.name] = None if value is None else value.to(device=device)
            elif f.name == "K":
                moved[f.name] = value.to(device=device)
            else:
                moved[f.name] = value.to(device=device, dtype=dtype)
        return CompactScene(**moved)  # type: ignore[arg-type]

    def nbytes(self) -> int:
        """Bytes of the tensors (what an entry stores, less its few hundred bytes of header)."""
        return sum(getattr(self, f.name).nbytes for f in fields(self)
                   if getattr(self, f.name) is not None)


def compact_scene(scene: SceneEstimate, short_side: int = CACHE_SHORT_SIDE,
                  dtype: torch.dtype = torch.float16) -> CompactScene:
    """The :class:`CompactScene` of ``scene``: its depth, normals and shading resampled onto
    :func:`grid_size` (area average), the camera moved with them, in ``dtype``.

    Example:
        >>> from physlit_aug.estimators.api import estimate
        >>> scene = estimate(torch.rand(3, 128, 128), depth=torch.full((1, 128, 128), 2.0),
        ...                  intrinsics="retinex")
        >>> compact = compact_scene(scene)
        >>> compact.grid, compact.nbytes()
        ((64, 64), 40996)
    """
    height, width = scene.size
    grid = grid_size(height, width, short_side)
    mask = None
    if scene.mask is not None and not bool(scene.mask.all()):
        mask = F.interpolate(scene.mask.float(), size=grid, mode="area") > 0.5  # the majority
    return CompactScene(
        depth=_resample(scene.depth.float(), grid).to(dtype),
        normals=unit_or_facing(_resample(scene.normals.float(), grid)).to(dtype),
        shading=_resample(scene.shading.float(), grid).to(dtype),
        K=resize_intrinsics(scene.K.float(), (height, width), grid), mask=mask,
        confidence=None if scene.confidence is None
        else _resample(scene.confidence.float(), grid).clamp(0.0, 1.0).to(dtype))


def expand_scene(image: Tensor, compact: CompactScene,
                 ridge: float = SHADING_RIDGE) -> SceneEstimate:
    """The full-resolution :class:`SceneEstimate` of ``image`` from its :class:`CompactScene`.

    Depth and shading are upsampled bilinearly, normals upsampled and renormalised, the mask
    upsampled bilinearly and thresholded at 1/2 (a smooth boundary); the albedo is the linear
    image over the shading, clamped to ``[0, 1]``; the shading is then the least-squares shading
    given that albedo (:func:`~physlit_aug.estimators.retinex.least_squares_shading`, ``ridge``
    toward the stored one) and the residual ``I - A S``: the full-resolution stage of ``estimate``.

    Args:
        image: the image the compact scene was made from, or a crop, flip or resize of it with
            the maps moved alike: float sRGB ``(B,3,H,W)`` in ``[0, 1]``.
        compact: its compact scene (any grid; ``K`` refers to the grid).
        ridge: weight of the stored shading in the least-squares shading.

    Returns:
        A validated :class:`SceneEstimate` at ``(H, W)`` in the image's dtype and device.
    """
    batch, _, height, width = image.shape
    full = (height, width)
    maps = compact.to(device=image.device, dtype=image.dtype)
    if maps.depth.shape[0] != batch:
        raise ValueError(f"compact scene has batch size {maps.depth.shape[0]}, image has {batch}")
    linear = srgb_to_linear(image)
    prior = _resample(maps.shading, full).clamp_min(0.0)
    albedo = (linear / prior.clamp_min(ridge)).clamp(0.0, 1.0)
    shading = least_squares_shading(linear, albedo, prior, ridge=ridge)
    mask = None
    if maps.mask is not None:
        mask = _resample(maps.mask.to(image.dtype), full) > 0.5
    K = resize_intrinsics(maps.K.to(image.dtype), maps.grid, full)
    confidence = (None if maps.confidence is None
                  else _resample(maps.confidence, full).clamp(0.0, 1.0))
    return SceneEstimate(depth=_resample(maps.depth, full).clamp_min(1e-6),
                         normals=unit_or_facing(_resample(maps.normals, full)), albedo=albedo,
                         shading=shading, K=K, residual=linear - albedo * shading, mask=mask,
                         confidence=confidence)


def pack_mask(mask: Tensor) -> Tensor:
    """A bool ``(..., w)`` CPU mask as uint8 ``(..., ceil(w / 8))``, 8 pixels to a byte
    (:func:`numpy.packbits`, first pixel in the lowest bit).

    Example:
        >>> mask = torch.tensor([[True, False, True, True, False, False, False, False, True]])
        >>> packed = pack_mask(mask)
        >>> packed.tolist(), torch.equal(unpack_mask(packed, 9), mask)
        ([[13, 1]], True)
    """
    return torch.from_numpy(np.packbits(mask.numpy(), axis=-1, bitorder="little"))


def unpack_mask(packed: Tensor, width: int) -> Tensor:
    """The bool mask of :func:`pack_mask` (``width``: its last dimension)."""
    bits = np.unpackbits(packed.numpy(), axis=-1, count=width, bitorder="little")
    return torch.from_numpy(bits.astype(bool))


def tensors_checksum(tensors: dict[str, Tensor]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of ``tensors`` (in name order)."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        value = tensors[name].detach().contiguous().cpu()
        digest.update(f"{name}|{value.dtype}|{tuple(value.shape)}|".encode())
        digest.update(value.view(torch.uint8).numpy().tobytes() if value.dtype != torch.bool
                      else value.numpy().tobytes())
    return digest.hexdigest()


class SceneCache:
    """A folder of cached scene estimates (:class:`CompactScene` + fitted lighting per image).

    Args:
        folder: where entries live (created if missing).
        storage_dtype: dtype of the stored float maps.
        short_side: short side of the storage grid (:func:`grid_size`).
    """

    def __init__(self, folder: str | Path, storage_dtype: torch.dtype = torch.float16,
                 short_side: int = CACHE_SHORT_SIDE) -> None:
        if isinstance(short_side, bool) or not isinstance(short_side, int) or short_side < 2:
            raise ValueError(f"short_side must be an int >= 2, got {short_side!r}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.storage_dtype = storage_dtype
        self.short_side = short_side

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.safetensors"

    def _recompute(self, path: Path, why: str) -> None:
        warnings.warn(f"scene cache entry {path} {why}; recomputing it", RuntimeWarning,
                      stacklevel=3)

    def load_compact(self, key: str) -> tuple[CompactScene, Lighting] | None:
        """The stored entry for ``key``, or None (missing; unreadable, of another format or
        failing its checksum: warned, so that the caller recomputes and saves it again)."""
        path = self.path(key)
        if not path.exists():
            return None
        try:
            with safe_open(str(path), framework="pt") as handle:
                metadata = handle.metadata() or {}
                tensors = {name: handle.get_tensor(name) for name in handle.keys()}
        except (SafetensorError, OSError, ValueError) as error:
            self._recompute(path, f"is unreadable ({error})")
            return None
        found = metadata.get("format", "1")
        if found != str(CACHE_FORMAT):
            self._recompute(path, f"has format {found}, this library reads format "
                                  f"{CACHE_FORMAT} (depth, normals and shading on a coarse grid)")
            return None
        if metadata.get("sha256") != tensors_checksum(tensors):
            self._recompute(path, "does not match its checksum (corrupted)")
            return None
        try:
            lighting = Lighting(sh=tensors.pop("lighting_sh").float())
            if "confidence" in tensors:
                tensors["confidence"] = tensors["confidence"].float() / CONFIDENCE_LEVELS
            if "mask" in tensors:
                tensors["mask"] = unpack_mask(tensors["mask"], int(tensors["depth"].shape[-1]))
            compact = CompactScene(**tensors)
            if compact.depth.ndim != 4 or compact.normals.shape[1] != 3:
                raise ValueError(f"unexpected map shapes {compact.depth.shape}")
        except (KeyError, TypeError, ValueError) as error:
            self._recompute(path, f"is malformed ({error})")
            return None
        return compact, lighting

    def load(self, key: str, image: Tensor) -> tuple[SceneEstimate, Lighting] | None:
        """The entry for ``key`` expanded for ``image`` (float sRGB ``(B,3,H,W)``, the image it
        was saved for) as float32 tensors, or None (see :meth:`load_compact`)."""
        entry = self.load_compact(key)
        if entry is None:
            return None
        compact, lighting = entry
        try:
            scene = expand_scene(image.float(), compact)
        except (ValueError, TypeError) as error:  # e.g. NaN maps that passed the checksum
            self._recompute(self.path(key), f"does not give a valid scene ({error})")
            return None
        return scene, lighting

    def save(self, key: str, scene: SceneEstimate | CompactScene, lighting: Lighting,
             metadata: dict[str, str] | None = None) -> Path:
        """Write an entry atomically (single image: batch size 1); a full scene is compacted
        first (:func:`compact_scene`)."""
        compact = (scene if isinstance(scene, CompactScene)
                   else compact_scene(scene, self.short_side, self.storage_dtype))
        compact = compact.to(device="cpu", dtype=self.storage_dtype)
        tensors = {f.name: getattr(compact, f.name).contiguous() for f in fields(compact)
                   if getattr(compact, f.name) is not None}
        tensors["K"] = tensors["K"].float()
        if "confidence" in tensors:
            tensors["confidence"] = (tensors["confidence"].float().clamp(0.0, 1.0)
                                     * CONFIDENCE_LEVELS).round().to(torch.uint8)
        if "mask" in tensors:
            tensors["mask"] = pack_mask(tensors["mask"])
        tensors["lighting_sh"] = lighting.sh.detach().float().cpu().contiguous()
        info = {**(metadata or {}), "format": str(CACHE_FORMAT),
                "sha256": tensors_checksum(tensors)}
        path = self.path(key)
        data = save(tensors, metadata={k: json.dumps(v) if not isinstance(v, str) else v
                                       for k, v in info.items()})
        return atomic_write_bytes(path, data)  # the umask's mode (mkstemp's 0600 is not)
