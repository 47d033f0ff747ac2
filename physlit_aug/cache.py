"""On-disk cache of scene estimates, so that epochs after the first only re-shade.

One safetensors file per image: the :class:`SceneEstimate` tensors (float16 by default) and the
image's fitted SH lighting, with JSON metadata. The key is the SHA-256 of the image content (its
bytes, shape and dtype) together with the estimator identity and the library version, so a new
estimator, new weights or a new release never reads stale entries. Writes are atomic (a temporary
file in the same folder, then ``os.replace``); an entry that cannot be read is recomputed with a
warning. Loading never executes code (safetensors holds only tensors and strings).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.vectors import normalize

CACHE_FORMAT = 1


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


class SceneCache:
    """A folder of cached scene estimates.

    Args:
        folder: where entries live (created if missing).
        storage_dtype: dtype of cached float maps (float16 halves the size; normals are
            re-normalised on load).
    """

    def __init__(self, folder: str | Path, storage_dtype: torch.dtype = torch.float16) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.storage_dtype = storage_dtype

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.safetensors"

    def load(self, key: str) -> tuple[SceneEstimate, Lighting] | None:
        """The entry for ``key`` as float32 tensors, or None (missing or unreadable: warned)."""
        path = self.path(key)
        if not path.exists():
            return None
        try:
            tensors = load_file(str(path))
            sh = tensors.pop("lighting_sh").float()
            values = {name: (value if value.dtype == torch.bool else value.float())
                      for name, value in tensors.items()}
            if "normals" in values:  # re-normalised after the storage precision (as .to does)
                values["normals"] = normalize(values["normals"])
            # One construction, one validation (NaN, shapes, ranges, unit normals).
            return SceneEstimate(**values), Lighting(sh=sh)
        except (SafetensorError, OSError, ValueError, TypeError, KeyError) as error:
            warnings.warn(f"scene cache entry {path} is unreadable ({error}); recomputing it",
                          RuntimeWarning, stacklevel=2)
            return None

    def save(self, key: str, scene: SceneEstimate, lighting: Lighting,
             metadata: dict[str, str] | None = None) -> Path:
        """Write an entry atomically (single image: batch size 1)."""
        stored = scene.to(device="cpu", dtype=self.storage_dtype)
        tensors = {name: value.contiguous() for name, value in stored.tensors().items()}
        tensors["lighting_sh"] = lighting.sh.detach().float().cpu().contiguous()
        info = {"format": str(CACHE_FORMAT), **(metadata or {})}
        path = self.path(key)
        handle, temporary = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
        os.close(handle)
        try:
            save_file(tensors, temporary, metadata={k: json.dumps(v) if not isinstance(v, str)
                                                     else v for k, v in info.items()})
            os.replace(temporary, path)
        finally:
            if os.path.exists(temporary):
                os.unlink(temporary)
        return path
