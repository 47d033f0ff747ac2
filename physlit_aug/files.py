"""Relighting image files on disk: what ``physlit-aug relight`` runs.

Outputs are PNG files ``<out>/<relative path>/<stem>_v<k>.png`` (inputs given as folders keep their
tree). Each output is written to a temporary file and renamed into place, so an interrupted run
leaves only complete files, and a rerun skips every output that already exists. Variant ``k`` of
an image is drawn from a generator seeded with ``(seed, path relative to its input, k)``, so the
result does not depend on the order, on which files were already done, or on other inputs.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from physlit_aug.datasets import IMAGE_SUFFIXES
from physlit_aug.lighting import sample_relight_params
from physlit_aug.relighting import fit_lighting
from physlit_aug.transforms import PhysicsRelight


@dataclass(frozen=True)
class Job:
    """One input image and where its variants go."""

    source: Path
    relative: Path


def find_images(inputs: Sequence[str | Path]) -> list[Job]:
    """Image files named directly or found (recursively, sorted) under folders."""
    jobs: list[Job] = []
    for entry in map(Path, inputs):
        if entry.is_dir():
            jobs += [Job(p, p.relative_to(entry)) for p in sorted(entry.rglob("*"))
                     if p.suffix.lower() in IMAGE_SUFFIXES]
        elif entry.is_file():
            jobs.append(Job(entry, Path(entry.name)))
        else:
            raise FileNotFoundError(f"input {entry} does not exist")
    if not jobs:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {list(inputs)}")
    return jobs


def output_path(out: Path, job: Job, variant: int) -> Path:
    return out / job.relative.parent / f"{job.relative.stem}_v{variant}.png"


def variant_seed(seed: int, relative: Path, variant: int) -> int:
    digest = hashlib.sha256(f"{seed}:{relative.as_posix()}:{variant}".encode()).digest()
    return int.from_bytes(digest[:8], "little") % (1 << 63)


def save_png_atomic(image: np.ndarray, path: Path) -> None:
    """Write an ``(H,W,3)`` uint8 array as PNG via a temporary file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".tmp.png")
    os.close(handle)
    try:
        Image.fromarray(image).save(temporary, format="PNG")
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def relight_files(inputs: Sequence[str | Path], out: str | Path, variants: int = 4,
                  severity: int = 3, seed: int = 0, transform: PhysicsRelight | None = None,
                  progress: bool = True) -> Iterator[Path]:
    """Relight every input image ``variants`` times; yields each output path as it is written.

    Args:
        inputs: image files and/or folders.
        out: output folder.
        variants: relit copies per image.
        severity: 1..5 (ignored when ``transform`` is given).
        seed: base seed of the draws.
        transform: a configured :class:`PhysicsRelight` (estimators, fov, shadows).
        progress: show a tqdm progress bar.
    """
    from tqdm import tqdm

    out = Path(out)
    transform = transform or PhysicsRelight(severity=severity, seed=seed)
    jobs = find_images(inputs)
    for job in tqdm(jobs, desc="relight", unit="image", disable=not progress):
        todo = [k for k in range(variants) if not output_path(out, job, k).exists()]
        if not todo:
            continue
        with Image.open(job.source) as handle:
            array = np.array(handle.convert("RGB"))
        image = torch.from_numpy(array).permute(2, 0, 1)[None].float() / 255.0
        scene = transform.estimate_scene(image)
        context = transform.prepare(image, scene, fit_lighting(image, scene))
        for k in todo:
            generator = torch.Generator().manual_seed(variant_seed(seed, job.relative, k))
            params = sample_relight_params(scene, transform.severity, generator, p=1.0)
            relit = transform.transform(image, scene, params, context=context)
            pixels = (relit[0].permute(1, 2, 0).clamp(0, 1) * 255).round().byte().numpy()
            path = output_path(out, job, k)
            save_png_atomic(pixels, path)
            yield path
