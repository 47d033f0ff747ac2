"""Relighting image files on disk (what ``physlit-aug relight`` runs), and the file helpers every
path that writes shares: sharding, finding images (the atomic writes live in
:mod:`physlit_aug.io` and are importable from here too).

Outputs are PNG files ``<out>/<relative path>_v<k>.png``, where the relative path is the
input's path relative to its folder (inputs given as folders keep their tree; with several
inputs, each folder's files sit under the folder's name) and a non-PNG source keeps its suffix
(``img.png -> img_v0.png``, ``img.jpg -> img.jpg_v0.png``), so two inputs never share an output;
names that would still collide are refused, all listed, before any work starts. ``--out`` must
not lie inside an input folder, nor an input inside ``--out`` (a rerun would read its own
outputs). A 16-bit source gives 16-bit PNGs, any other 8-bit ones; grey stays grey and an alpha
channel is kept.

Each output is written to a temporary file in its folder and renamed into place
(:func:`physlit_aug.io.atomic_write`), so an interrupted run leaves only complete files (and, if
killed, a hidden temporary file that the next run removes once it is 10 minutes old), and a
rerun skips every output that already exists. A file that cannot be read or relit is reported
with the reason and the run goes on (``strict=True`` stops at it). Variant ``k`` of an image is
drawn from a generator seeded with ``(seed, relative path, k)``, so the result does not depend on
the order, on sharding, on which files were already done, or on other inputs.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from physlit_aug.image_types import IMAGE_SUFFIXES, keep_grayscale, read_image
from physlit_aug.io import atomic_write as atomic_write
from physlit_aug.io import atomic_write_bytes as atomic_write_bytes
from physlit_aug.io import current_umask as current_umask
from physlit_aug.io import describe_error as describe_error
from physlit_aug.io import save_png_atomic as save_png_atomic

if TYPE_CHECKING:
    from physlit_aug.transforms import PhysicsRelight


# --- sharding -------------------------------------------------------------------------------------

def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``.

    Example:
        >>> parse_shard("1/4")
        (1, 4)
    """
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"shard must look like 'i/n' (e.g. 0/4), got {text!r}") from None
    return check_shard((index, count))


def check_shard(shard: Sequence[int]) -> tuple[int, int]:
    """Validate ``(index, count)`` with ``count >= 1`` and ``0 <= index < count``."""
    if len(shard) != 2:
        raise ValueError(f"shard must be (index, count), got {shard!r}")
    index, count = int(shard[0]), int(shard[1])
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"shard must satisfy 0 <= index < count, got {index}/{count}")
    return index, count


def shard_from_env(environ: Mapping[str, str] | None = None) -> tuple[int, int]:
    """``(RANK, WORLD_SIZE)`` as set by ``torchrun``, or ``(0, 1)`` when they are not set.

    Example:
        >>> shard_from_env({"RANK": "2", "WORLD_SIZE": "3"}), shard_from_env({})
        ((2, 3), (0, 1))
    """
    environ = os.environ if environ is None else environ
    if "WORLD_SIZE" not in environ:
        return 0, 1
    try:
        return check_shard((int(environ.get("RANK", "0")), int(environ["WORLD_SIZE"])))
    except ValueError as error:
        raise ValueError(f"RANK/WORLD_SIZE from the environment: {error}") from None


def shard_of(relative: Path, count: int) -> int:
    """The shard (of ``count``) that owns a source file, from the hash of its relative path (an
    assignment that does not change when files are added).

    Example:
        >>> shard_of(Path("cat/1.png"), 1)
        0
    """
    digest = hashlib.sha256(_path_bytes(relative)).digest()
    return int.from_bytes(digest[:8], "little") % count


def _path_bytes(relative: Path) -> bytes:
    """The bytes of a path as the file system holds them (a name that is not UTF-8 comes back
    with its own bytes through ``surrogateescape`` instead of failing to encode)."""
    return relative.as_posix().encode("utf-8", "surrogateescape")


# --- finding inputs -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    """One input image and where its variants go."""

    source: Path
    relative: Path


def find_images(inputs: Sequence[str | Path], prefix_folders: bool = False) -> list[Job]:
    """Image files named directly or found (recursively, sorted) under folders.

    Every entry with an image suffix that is not a folder is listed, readable or not (a broken
    link or an empty file is reported when it is read, not dropped here).

    Args:
        inputs: files and folders.
        prefix_folders: the relative path of a file found under a folder starts with the
            folder's name (what :func:`relight_files` does with several inputs).
    """
    jobs: list[Job] = []
    for entry in map(Path, inputs):
        if entry.is_dir():
            prefix = Path(entry.resolve().name) if prefix_folders else Path()
            jobs += [Job(p, prefix / p.relative_to(entry)) for p in sorted(entry.rglob("*"))
                     if p.suffix.lower() in IMAGE_SUFFIXES and not p.is_dir()]
        elif entry.is_file() or entry.is_symlink():
            jobs.append(Job(entry, Path(entry.name)))
        else:
            raise FileNotFoundError(f"input {entry} does not exist")
    jobs = list(dict.fromkeys(jobs))  # a file named twice is one job
    if not jobs:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in "
                                f"{', '.join(map(str, inputs))}")
    return jobs


def check_output_folder(out: Path, inputs: Sequence[str | Path]) -> None:
    """Refuse an output folder inside (or equal to) an input folder, and an input (file or
    folder) inside the output folder: either way a rerun would read its own outputs. Paths are
    compared resolved (symbolic links followed)."""
    if Path(out).exists() and not Path(out).is_dir():
        raise NotADirectoryError(f"output folder {out} exists and is not a folder")
    target = Path(out).resolve()
    for entry in map(Path, inputs):
        source = entry.resolve()
        if entry.is_dir() and (target == source or source in target.parents):
            raise ValueError(f"output folder {out} must not be inside the input folder "
                             f"{entry} (its outputs would become inputs); choose another")
        if target in source.parents:
            raise ValueError(f"input {entry} is inside the output folder {out} (outputs would "
                             "be read as inputs); choose another output folder")


def check_collisions(jobs: Sequence[Job], name: Callable[[Job], Path]) -> None:
    """Refuse, before any work, inputs whose outputs ``name(job)`` would be the same file; the
    message lists every collision."""
    seen: dict[Path, list[Path]] = {}
    for job in jobs:
        seen.setdefault(name(job), []).append(job.source)
    clashes = {target: sources for target, sources in seen.items() if len(sources) > 1}
    if clashes:
        lines = [f"  {target}: {', '.join(map(str, sources))}"
                 for target, sources in sorted(clashes.items())]
        raise ValueError(f"{len(clashes)} output name(s) would be shared by several inputs "
                         "(rename them or relight them separately):\n" + "\n".join(lines))


def output_stem(relative: Path) -> Path:
    """The relative output name without its variant: a PNG source loses its suffix, any other
    keeps it, so ``img.png`` and ``img.jpg`` stay apart.

    Example:
        >>> output_stem(Path("a/img.png")).as_posix(), output_stem(Path("a/img.jpg")).as_posix()
        ('a/img', 'a/img.jpg')
    """
    return relative.with_suffix("") if relative.suffix == ".png" else relative


def output_path(out: Path, job: Job, variant: int) -> Path:
    """``<out>/<output_stem>_v<variant>.png``."""
    stem = output_stem(job.relative)
    return out / stem.parent / f"{stem.name}_v{variant}.png"


def variant_seed(seed: int, relative: Path, variant: int) -> int:
    """A 63-bit seed for the draw of ``(seed, relative path, variant)``."""
    digest = hashlib.sha256(f"{seed}:".encode() + _path_bytes(relative)
                            + f":{variant}".encode()).digest()
    return int.from_bytes(digest[:8], "little") % (1 << 63)


def to_pixels(image: Tensor, bit_depth: int = 8) -> np.ndarray:
    """A float ``(1,C,H,W)`` batch in [0, 1] as an ``(H,W,C)`` uint8 array (``bit_depth`` 8) or
    uint16 array (16), rounded."""
    pixels = image[0].permute(1, 2, 0).clamp(0, 1).float()
    if bit_depth == 16:
        return (pixels * 65535.0).round().cpu().numpy().astype(np.uint16)
    return (pixels * 255.0).round().byte().cpu().numpy()


# --- relighting files -----------------------------------------------------------------------------

@dataclass(frozen=True)
class RelightStep:
    """What :func:`iter_relight` did with one input.

    Attributes:
        source: the input file.
        written: outputs written by this call.
        error: why the input failed (None when it did not).
    """

    source: Path
    written: tuple[Path, ...] = ()
    error: str | None = None

    @property
    def skipped(self) -> bool:
        """Every output already existed."""
        return not self.written and self.error is None


@dataclass
class RunSummary:
    """Counts of a file job: ``done`` inputs handled by this call, ``skipped`` inputs that were
    already complete, ``failed`` ``(file, reason)`` pairs, ``written`` output files."""

    done: int = 0
    skipped: int = 0
    written: int = 0
    failed: list[tuple[Path, str]] = field(default_factory=list)

    def line(self, what: str) -> str:
        """``"<what>: 3 done, 1 skipped as already done, 2 failed (12 files written)"``."""
        return (f"{what}: {self.done} done, {self.skipped} skipped as already done, "
                f"{len(self.failed)} failed ({self.written} files written)")

    def failures(self, what: str, limit: int = 50) -> str:
        """The failed files, for the end of a run: a heading, then ``  <file>: <reason>`` per
        file (the first ``limit``, then how many more)."""
        lines = [f"{what}: {len(self.failed)} file(s) failed:"]
        lines += [f"  {source}: {reason}" for source, reason in self.failed[:limit]]
        if len(self.failed) > limit:
            lines.append(f"  ... and {len(self.failed) - limit} more")
        return "\n".join(lines)


class FileFailedError(RuntimeError):
    """A file failed with ``strict=True``."""


class ImageTooLargeError(MemoryError):
    """An image needs more memory to relight than the device has available."""


RELIGHT_BYTES_PER_PIXEL = 200
"""Peak memory of relighting one image, per pixel, beyond the fixed part (measured on the CPU:
185 bytes per pixel at 2048 x 2048 with the bundled estimators; the estimators work at a bounded
resolution, the scene and the relight at the image's own)."""


def available_memory(device: torch.device) -> int | None:
    """Bytes that can be allocated on ``device`` now: ``MemAvailable`` of ``/proc/meminfo`` on
    the CPU, ``torch.cuda.mem_get_info`` on CUDA; None where that is unknown."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


MEMORY_SHARE = 0.8
"""Share of the available memory one image may take (the rest: the process, other jobs)."""


def check_memory(source: Path, height: int, width: int, device: torch.device) -> None:
    """Refuse an image that would not fit (:data:`RELIGHT_BYTES_PER_PIXEL`, within
    :data:`MEMORY_SHARE` of what is available): the file fails with a message instead of the
    process being killed for memory (which a rerun would repeat)."""
    need = height * width * RELIGHT_BYTES_PER_PIXEL
    available = available_memory(device)
    if available is not None and need > MEMORY_SHARE * available:
        raise ImageTooLargeError(
            f"{height}x{width} pixels ({height * width / 1e6:.0f} MP) need about "
            f"{need / 2**30:.1f} GiB to relight on {device}, more than "
            f"{MEMORY_SHARE:.0%} of the {available / 2**30:.1f} GiB available; downscale the "
            "image (it is relit at its own resolution) or free memory")


STALE_TEMPORARY_S = 600.0
"""Age (seconds) past which a temporary file of :func:`~physlit_aug.io.atomic_write` can only
have been left by a writer that was killed: writing one image takes a fraction of a second."""


def remove_stale_temporaries(out: Path, age_s: float = STALE_TEMPORARY_S) -> int:
    """Delete the temporary files (``.<name>.<random>.tmp``) that killed runs left under
    ``out``, older than ``age_s`` (younger ones may belong to a process writing now); returns
    how many. They are never read, only clutter."""
    import time

    removed, now = 0, time.time()
    for temporary in out.rglob(".*.tmp") if out.is_dir() else ():
        try:
            if temporary.is_file() and now - temporary.stat().st_mtime > age_s:
                temporary.unlink()
                removed += 1
        except OSError:  # gone already (another shard), or not ours to remove
            pass
    return removed


SETTINGS_FILE = ".physlit-aug-relight.json"
"""The settings an output folder of :func:`iter_relight` was made with (hidden, in ``out``)."""


def relight_settings(transform: PhysicsRelight, seed: int) -> dict[str, object]:
    """What decides the outputs of :func:`iter_relight` besides the inputs: the seed of the
    draws, the severity, the estimators and the transform's shading options."""
    return {"seed": seed, "severity": transform.severity,
            "severity_scale": transform.severity_scale,
            "estimator": transform.estimator_identity(), "shadows": transform.shadows,
            "auto_exposure": transform.auto_exposure,
            "fit_smoothness": transform.fit_smoothness}


def check_settings(out: Path, settings: Mapping[str, object]) -> None:
    """Record ``settings`` in ``out`` (:data:`SETTINGS_FILE`), or refuse them when the folder
    holds outputs made with others: a rerun skips existing outputs, so it would mix them."""
    import json

    path = out / SETTINGS_FILE
    if path.exists():
        try:
            found = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            found = None  # unreadable (e.g. cut by a full disk): written again below
        if isinstance(found, dict) and found != dict(settings):
            changed = ", ".join(f"{key}={found.get(key)!r} (now {value!r})"
                                for key, value in settings.items() if found.get(key) != value)
            raise ValueError(f"{out} holds outputs made with other settings: {changed}; use a "
                             "new output folder (or the same settings)")
        if found == dict(settings):
            return
    text = json.dumps(dict(settings), indent=1, sort_keys=True) + "\n"
    atomic_write_bytes(path, text.encode("utf-8"))


def relight_jobs(inputs: Sequence[str | Path], out: str | Path,
                 shard: Sequence[int] = (0, 1)) -> list[Job]:
    """The inputs of :func:`iter_relight`, checked (``out`` outside the inputs, no shared output
    names), of shard ``shard``."""
    index, count = check_shard(shard)
    check_output_folder(Path(out), inputs)
    jobs = find_images(inputs, prefix_folders=len(inputs) > 1)
    check_collisions(jobs, lambda job: output_path(Path(), job, 0))
    return [job for job in jobs if shard_of(job.relative, count) == index]


def _relight_one(job: Job, out: Path, todo: Sequence[int], seed: int,
                 transform: PhysicsRelight, device: torch.device) -> Iterator[Path]:
    from physlit_aug.lighting import sample_relight_params
    from physlit_aug.relighting import fit_lighting

    image, alpha, fmt = read_image(job.source)
    check_memory(job.source, int(image.shape[-2]), int(image.shape[-1]), device)
    image = image.to(device)
    with torch.no_grad():
        scene = transform.estimate_scene(image)
        context = transform.prepare(image, scene, fit_lighting(image, scene))
        for k in todo:
            generator = torch.Generator().manual_seed(variant_seed(seed, job.relative, k))
            params = sample_relight_params(scene, transform.severity, generator, p=1.0,
                                           scale=transform.severity_scale)
            relit = keep_grayscale(transform.transform(image, scene, params, context=context),
                                   fmt.grayscale).cpu()
            if fmt.channels in (1, 2):
                relit = relit[:, :1]
            if alpha is not None:
                relit = torch.cat([relit, alpha], dim=1)
            yield save_png_atomic(to_pixels(relit, fmt.bit_depth), output_path(out, job, k))


def iter_relight(inputs: Sequence[str | Path], out: str | Path, variants: int = 4,
                 severity: int = 3, seed: int = 0, transform: PhysicsRelight | None = None,
                 shard: Sequence[int] = (0, 1), strict: bool = False,
                 progress: bool = True,
                 device: torch.device | str = "cpu") -> Iterator[RelightStep]:
    """The work of :func:`relight_files`, one :class:`RelightStep` per input of this shard,
    computed on ``device`` (files are read and written on the host).

    A file that cannot be read or relit gives a step with its ``error`` and the work goes on;
    with ``strict`` it raises :class:`FileFailedError` instead. Problems of the whole job (a
    missing input, ``out`` inside an input folder, shared output names, an estimator that is not
    available) raise before any file is touched.
    """
    from tqdm import tqdm

    from physlit_aug.transforms import PhysicsRelight

    out = Path(out)
    device = torch.device(device)
    transform = transform or PhysicsRelight(severity=severity, seed=seed)
    jobs = relight_jobs(inputs, out, shard)
    check_settings(out, relight_settings(transform, seed))  # resolves the estimators too
    remove_stale_temporaries(out)
    for job in tqdm(jobs, desc="relight", unit="image", disable=not progress):
        todo = [k for k in range(variants) if not output_path(out, job, k).exists()]
        if not todo:
            yield RelightStep(job.source)
            continue
        written: list[Path] = []
        try:
            for path in _relight_one(job, out, todo, seed, transform, device):
                written.append(path)
        except Exception as error:  # one bad file never stops the batch
            if strict:
                raise FileFailedError(f"{job.source}: {describe_error(error)}") from error
            yield RelightStep(job.source, tuple(written), describe_error(error))
            continue
        yield RelightStep(job.source, tuple(written))


def relight_files(inputs: Sequence[str | Path], out: str | Path, variants: int = 4,
                  severity: int = 3, seed: int = 0, transform: PhysicsRelight | None = None,
                  progress: bool = True, shard: Sequence[int] = (0, 1),
                  strict: bool = False, device: torch.device | str = "cpu") -> Iterator[Path]:
    """Relight every input image ``variants`` times; yields each output path as it is written.

    A file that fails is reported with a ``UserWarning`` naming it and why, and the others go
    on (``strict=True``: :class:`FileFailedError` at the first one). :func:`iter_relight` gives
    the failures as values.

    Args:
        inputs: image files and/or folders.
        out: output folder (not inside an input folder).
        variants: relit copies per image.
        severity: 1..5 (ignored when ``transform`` is given).
        seed: base seed of the draws.
        transform: a configured :class:`PhysicsRelight` (estimators, fov, shadows, max_side).
        progress: show a tqdm progress bar.
        shard: ``(index, count)``: handle the inputs with :func:`shard_of` ``== index``.
        strict: stop at the first file that fails.
        device: where to estimate and relight (``"cuda"``...); files stay on the host.
    """
    for step in iter_relight(inputs, out, variants, severity, seed, transform, shard, strict,
                             progress, device):
        if step.error is not None:
            warnings.warn(f"{step.source}: {step.error}", stacklevel=2)
        yield from step.written
