"""Export procedural rooms to disk: float16 ``.npz`` shards, PNG previews and a JSON manifest.

Layout of ``out``::

    manifest.json              version, n, size, seed, shadows, shard list, field shapes/dtypes
    shards/shard_00000.npz     scenes [0, shard_size): every field of SyntheticRooms, batched
    previews/000000.png        the sRGB image of each scene (8-bit)

Scene ``i`` is ``SyntheticRooms(n, size, seed_offset=seed)[i]`` (room seed ``seed + i``, its
lighting from :func:`~physlit_aug.scenes.dataset.lighting_seed`). Every file is written to a
temporary name in the same folder and moved into place with ``os.replace`` (atomic on POSIX;
:func:`physlit_aug.io.atomic_write`, with the mode the umask gives), so a file that exists is
complete: an interrupted export resumes by skipping the shards already there (their previews are
written before them); a shard that cannot be read is reported and rendered again. The manifest
is rewritten after every shard with ``"complete": false`` until the last one.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from physlit_aug.io import atomic_write, describe_error
from physlit_aug.scenes.dataset import SyntheticRooms

MANIFEST_VERSION = 1
MANIFEST_NAME = "manifest.json"
SHARD_DIR = "shards"
PREVIEW_DIR = "previews"
RAYS_PER_RENDER = 2**19
"""Scenes are rendered in chunks of about this many pixels (bounds the memory of a render)."""

FLOAT16_FIELDS = ("image", "radiance", "depth", "normals", "albedo", "shading", "specular",
                  "roughness", "f0", "visibility")
"""Stored as float16 (maps)."""
FLOAT32_FIELDS = ("K", "exposure", "lighting_sh", "point_position", "point_intensity",
                  "directional_direction", "directional_irradiance")
"""Stored as float32 (small, precision matters)."""
OTHER_FIELDS = {"mask": np.bool_, "object_id": np.uint8, "seed": np.int64}


def _shard_fields(path: Path) -> dict[str, dict[str, Any]] | None:
    """Field shapes and dtypes of a written shard; None (with a warning naming the file and why)
    when it cannot be read, so it is rendered again."""
    try:
        with np.load(path) as stored:
            return {k: {"shape": list(stored[k].shape[1:]), "dtype": str(stored[k].dtype)}
                    for k in stored.files}
    except Exception as error:  # a damaged shard is rendered again, not trusted
        warnings.warn(f"{path} cannot be read ({describe_error(error)}); rendering it again",
                      stacklevel=3)
        return None


def _to_numpy(batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    for key, value in batch.items():
        array = value.detach().cpu().numpy()
        if key in FLOAT16_FIELDS:
            arrays[key] = array.astype(np.float16)
        elif key in FLOAT32_FIELDS:
            arrays[key] = array.astype(np.float32)
        else:
            arrays[key] = array.astype(OTHER_FIELDS[key])
    return arrays


def _png_bytes(image: np.ndarray) -> Callable[[Any], None]:
    pixels = (np.clip(image.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    picture = Image.fromarray(np.ascontiguousarray(pixels.transpose(1, 2, 0)))
    return lambda handle: picture.save(handle, format="PNG")


def _settings(n: int, size: int, seed: int, shard_size: int, shadows: bool) -> dict[str, Any]:
    return {"n": n, "size": size, "seed": seed, "shard_size": shard_size, "shadows": shadows}


def export_scenes(n: int, size: int, out: Path, seed: int = 0, shard_size: int = 64,
                  shadows: bool = True, progress: bool = True) -> Path:
    """Render ``n`` rooms of ``size x size`` pixels to ``out``; resumable.

    Args:
        n: number of scenes.
        size: image side in pixels.
        out: output folder (created).
        seed: room seed of scene 0 (scene ``i`` has seed ``seed + i``).
        shard_size: scenes per ``.npz`` shard.
        shadows: trace shadow rays.
        progress: show a tqdm progress bar.

    Returns:
        The path of ``manifest.json``.

    Raises:
        ValueError: on bad arguments, or when ``out`` holds an export with other settings.
    """
    if n < 1 or size < 1 or shard_size < 1:
        raise ValueError(f"n, size and shard_size must be >= 1, got {n}, {size}, {shard_size}")
    out = Path(out)
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    (out / PREVIEW_DIR).mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST_NAME
    settings = _settings(n, size, seed, shard_size, shadows)
    if manifest_path.exists():
        previous = json.loads(manifest_path.read_text())
        old = {key: previous.get(key) for key in settings}
        if old != settings:
            raise ValueError(f"{out} holds an export with settings {old}, not {settings}; "
                             "use another folder")

    dataset = SyntheticRooms(n, size=size, seed_offset=seed, shadows=shadows)
    chunk = max(1, min(shard_size, RAYS_PER_RENDER // (size * size)))
    shards: list[dict[str, Any]] = []
    fields: dict[str, dict[str, Any]] = {}
    starts = list(range(0, n, shard_size))
    done = sum(min(shard_size, n - s) for i, s in enumerate(starts)
               if (out / SHARD_DIR / f"shard_{i:05d}.npz").exists())
    bar = tqdm(total=n, initial=done, disable=not progress, unit="scene", desc="scenes")
    for index, start in enumerate(starts):
        count = min(shard_size, n - start)
        name = f"shard_{index:05d}.npz"
        shard_path = out / SHARD_DIR / name
        entry = {"file": f"{SHARD_DIR}/{name}", "start": start, "count": count,
                 "seeds": [seed + start, seed + start + count - 1]}
        stored_fields = _shard_fields(shard_path) if shard_path.exists() else None
        if stored_fields is not None:
            shards.append(entry)
            fields = fields or stored_fields
            continue
        parts: list[dict[str, np.ndarray]] = []
        for first in range(start, start + count, chunk):
            indices = list(range(first, min(first + chunk, start + count)))
            arrays = _to_numpy(dataset.render_batch(indices))
            for offset, i in enumerate(indices):
                atomic_write(out / PREVIEW_DIR / f"{i:06d}.png",
                              _png_bytes(arrays["image"][offset]))
            parts.append(arrays)
            bar.update(len(indices))
        shard = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

        def write_shard(handle: Any, shard: dict[str, np.ndarray] = shard) -> None:
            np.savez_compressed(handle, **shard)  # type: ignore[arg-type]

        atomic_write(shard_path, write_shard)
        fields = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in shard.items()}
        shards.append(entry)
        _write_manifest(manifest_path, settings, shards, fields, complete=False)
    bar.close()
    _write_manifest(manifest_path, settings, shards, fields, complete=True)
    return manifest_path


def _write_manifest(path: Path, settings: dict[str, Any], shards: list[dict[str, Any]],
                    fields: dict[str, dict[str, Any]], complete: bool) -> None:
    manifest = {
        "version": MANIFEST_VERSION,
        "format": "physlit-aug procedural rooms",
        **settings,
        "complete": complete,
        "lighting": "physlit_aug.scenes.lighting.sample_room_lighting, generator seeded with "
                    "physlit_aug.scenes.dataset.lighting_seed(room seed)",
        "exposure": "image = linear_to_srgb(clip(exposure * radiance, 0, 1)); exposure from "
                    "physlit_aug.scenes.render.auto_exposure",
        "frames": "camera frame OpenCV (x right, y down, z forward); normals face the camera; "
                  "depth is z-depth in metres",
        "previews": f"{PREVIEW_DIR}/{{index:06d}}.png",
        "shards": sorted(shards, key=lambda s: s["start"]),
        "fields": fields,
    }
    text = json.dumps(manifest, indent=2) + "\n"
    atomic_write(path, lambda handle: handle.write(text.encode()))
