"""Path-traced training scenes (``training/render_mitsuba.py`` shards) as a :class:`Pool`.

A shard is ``shard_XXXXX.safetensors`` with ``image`` ``(N,3,H,W)`` linear RGB, ``albedo``
``(N,3,H,W)`` linear, ``normals`` ``(N,3,H,W)`` unit camera-frame, ``depth`` ``(N,1,H,W)``
z-depth in metres, ``mask`` ``(N,1,H,W)`` the pixels with a surface, ``fov_deg`` ``(N,)``
horizontal field of view (and ``seed``). The renderer's image is not split into diffuse and
specular parts, so the pool's shading is ``image / albedo`` (the specular part rides along; the
pool is not recolourable) and each image is auto-exposed over its valid pixels.

:class:`MitsubaSource` reads the shards a folder holds now and, on :meth:`~MitsubaSource.refresh`,
the ones the (still running) renderer has added since; a shard that cannot be read or lacks a key
is skipped with a log line (and retried at the next refresh: it may be half-written).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.scenes import auto_exposure
from training.estimators_data import Pool

KEYS = ("image", "albedo", "normals", "depth", "mask", "fov_deg")
MIN_ALBEDO = 0.05
"""Albedo floor of the ``image / albedo`` shading (dark albedo makes that ratio noise)."""
MIN_DEPTH = 1e-2


def read_shard(path: Path) -> dict[str, Tensor]:
    """One shard's tensors, checked: the keys of :data:`KEYS`, matching shapes, finite values.

    Raises:
        ValueError: a key is missing or a shape does not fit (the message names the shard).
    """
    from safetensors.torch import load_file

    tensors = load_file(str(path))
    missing = [key for key in KEYS if key not in tensors]
    if missing:
        raise ValueError(f"{path}: missing {missing}")
    image = tensors["image"]
    if image.ndim != 4 or image.shape[1] != 3:
        raise ValueError(f"{path}: image has shape {tuple(image.shape)}, expected (N,3,H,W)")
    n, _, height, width = image.shape
    for key, channels in (("albedo", 3), ("normals", 3), ("depth", 1), ("mask", 1)):
        if tuple(tensors[key].shape) != (n, channels, height, width):
            raise ValueError(f"{path}: {key} has shape {tuple(tensors[key].shape)}, expected "
                             f"{(n, channels, height, width)}")
    if tuple(tensors["fov_deg"].shape) != (n,):
        raise ValueError(f"{path}: fov_deg has shape {tuple(tensors['fov_deg'].shape)}")
    return {key: tensors[key] for key in KEYS}


def shards_to_pool(parts: list[dict[str, Tensor]]) -> Pool:
    """Concatenated shards -> a one-lighting, non-recolourable :class:`Pool` (float16 maps)."""
    data = {key: torch.cat([p[key] for p in parts]) for key in KEYS}
    image = torch.nan_to_num(data["image"].float(), nan=0.0, posinf=0.0).clamp_min(0.0)
    albedo = torch.nan_to_num(data["albedo"].float(), nan=0.0).clamp(0.0, 1.0)
    depth = torch.nan_to_num(data["depth"].float(), nan=0.0, posinf=0.0)
    normals = torch.nan_to_num(data["normals"].float(), nan=0.0)
    length = normals.norm(dim=1, keepdim=True)
    surface = data["mask"].float() > 0.5
    mask = surface & (depth > MIN_DEPTH) & (length > 0.5)
    normals = torch.where(mask, normals / length.clamp_min(1e-6),
                          torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1))
    depth = torch.where(mask, depth, torch.ones_like(depth))
    shading = image / albedo.clamp_min(MIN_ALBEDO)
    count, _, height, width = image.shape
    return Pool(depth=depth.half(), normals=normals.half(), albedo=albedo.half(),
                object_id=torch.zeros(count, 1, height, width, dtype=torch.uint8),
                radiance=image.half()[:, None], shading=shading.half()[:, None],
                exposure=auto_exposure(image, mask).float()[:, None],
                K=intrinsics_from_fov(data["fov_deg"].float(), height, width,
                                      batch_size=count).float(),
                mask=mask, recolorable=False, sky=~surface)


class MitsubaSource:
    """The shards of ``folder`` as a pool that grows while the renderer writes.

    Args:
        folder: the shard folder (``runs/mitsuba/train``); it need not exist yet.
        log: where skipped shards and new counts are reported.
        size: ``(H, W)`` every shard must have (others are skipped).
    """

    def __init__(self, folder: str | Path, log: Callable[[str], None],
                 size: tuple[int, int] | None = None) -> None:
        self.folder = Path(folder)
        self.log = log
        self.size = size
        self._parts: dict[str, dict[str, Tensor]] = {}
        self.pool: Pool | None = None
        self.refresh()

    @property
    def scenes(self) -> int:
        return 0 if self.pool is None else self.pool.rooms

    def refresh(self) -> bool:
        """Read shards not read yet; ``True`` when the pool changed."""
        added = 0
        for path in sorted(self.folder.glob("shard_*.safetensors")):
            if path.name in self._parts:
                continue
            try:
                part = read_shard(path)
            except Exception as error:  # a damaged or half-written file: skip, retry later
                self.log(f"mitsuba: skipped {path.name} ({error})")
                continue
            if self.size is not None and tuple(part["image"].shape[-2:]) != tuple(self.size):
                self.log(f"mitsuba: skipped {path.name} (size {tuple(part['image'].shape[-2:])}"
                         f", the pool's is {tuple(self.size)})")
                continue
            self._parts[path.name] = part
            added += 1
        if added:
            self.pool = shards_to_pool([self._parts[name] for name in sorted(self._parts)])
            self.log(f"mitsuba: {self.pool.rooms} path-traced scenes from {len(self._parts)} "
                     f"shards in {self.folder} (+{added})")
        return added > 0


__all__ = ["KEYS", "MitsubaSource", "read_shard", "shards_to_pool"]
