"""Relit copies of an image folder at severities 1..5: what ``physlit-aug bench build`` runs.

Layout of ``OUT`` (each severity folder is an ``ImageFolder`` tree, the same as ``SRC``)::

    OUT/severity_<s>/<relative path of the source, suffix .png>
    OUT/manifest.jsonl                  one JSON line per output (single process)
    OUT/manifest-<i>-of-<n>.jsonl       the same, per shard, when the work is sharded

A manifest line holds the source path (relative to ``SRC``) and its SHA-256, the severity, the
seed of the draw and the full lighting parameters of that draw (:meth:`RelightParams.as_dict`,
which :meth:`RelightParams.from_dict` turns back into parameters that replay the output), the
estimator identity, the shadows switch, the severity scale's version
(:data:`~physlit_aug.lighting.severity.SEVERITY_SCALE_VERSION`), the library version and the
output path (relative to ``OUT``).

Guarantees:

* Determinism: the draw of ``(file, severity)`` comes from a generator seeded with ``(seed,
  relative path, severity)`` only, so outputs do not depend on the order of work, on sharding, on
  which outputs already exist, or on the other files.
* Resumability: an output is done when its file exists and the manifests record it. A rerun skips
  done outputs, regenerates missing files (the same bytes) without adding a second line, and adds
  the missing line of a file whose line an interrupt cut off.
* Atomicity: images are written to a temporary file and renamed into place; each manifest line is
  one ``write`` then ``fsync``; a torn last line (a killed process) is dropped on the next run.
* Sharding: source files go to shard ``hash(relative path) mod n``, an assignment that does not
  change when files are added. Shard ``i`` appends only to its own manifest, so processes never
  write the same file.

The scene of each source image is estimated once and shared by all its severities.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from torch import Tensor

from physlit_aug._version import __version__
from physlit_aug.estimators.base import sha256_file
from physlit_aug.files import (
    FileFailedError,
    Job,
    check_collisions,
    check_output_folder,
    check_shard,
    describe_error,
    find_images,
    parse_shard,
    remove_stale_temporaries,
    save_png_atomic,
    shard_from_env,
    shard_of,
    to_pixels,
    variant_seed,
)
from physlit_aug.image_types import ImageFormat, from_batch, keep_grayscale, read_image, to_batch
from physlit_aug.lighting import RelightParams, sample_relight_params, severity_level
from physlit_aug.relighting import fit_lighting
from physlit_aug.transforms import PhysicsRelight

SEVERITIES = (1, 2, 3, 4, 5)
"""All severity levels (:mod:`physlit_aug.lighting.severity`)."""

MANIFEST_FORMAT = 1
"""Version of the manifest line layout (``format`` field)."""

SEVERITY_FOLDER = "severity_{}"
"""Name of the folder holding one severity's tree."""

MANIFEST_GLOB = "manifest*.jsonl"
"""Pattern matching every manifest of a build (single-process and per-shard)."""

_TRANSFORM_CACHE_SIZE = 8

__all__ = ["SEVERITIES", "BuildStep", "BuildSummary", "build_relit_set", "check_severities",
           "check_shard", "iter_relit_set", "parse_severities", "parse_shard", "read_manifests",
           "relight_corrupt", "replay_record", "shard_from_env", "shard_of"]


@dataclass(frozen=True)
class BuildSummary:
    """What one :func:`build_relit_set` call did.

    Attributes:
        written: images written by this call.
        recorded: manifest lines added by this call.
        skipped: outputs of this shard that were already complete.
        manifest: the manifest this shard appends to.
        failed: ``(source, reason)`` of each source file that could not be read or relit.
    """

    written: int
    recorded: int
    skipped: int
    manifest: Path
    failed: tuple[tuple[Path, str], ...] = ()


def parse_severities(text: str) -> tuple[int, ...]:
    """Severities from ``"1-5"``, ``"1,3,5"``, ``"2"`` or mixes (``"1-2,5"``), sorted, unique.

    Example:
        >>> parse_severities("1-3,5"), parse_severities("4")
        ((1, 2, 3, 5), (4,))
    """
    values: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                low, high = (int(x) for x in part.split("-", 1))
                if low > high:
                    raise ValueError
                values.update(range(low, high + 1))
            else:
                values.add(int(part))
        except ValueError:
            raise ValueError(f"severities must look like '1-5' or '1,3,5', got {text!r}") from None
    return check_severities(sorted(values))


def check_severities(severities: Sequence[int]) -> tuple[int, ...]:
    """Validate a non-empty collection of severities in 1..5; returns them sorted, unique."""
    if isinstance(severities, (int, str)) or not len(severities):
        raise ValueError(f"severities must be a non-empty sequence of ints in 1..5, got "
                         f"{severities!r}")
    for severity in severities:
        severity_level(severity)
    return tuple(sorted(set(severities)))


def manifest_name(shard: tuple[int, int]) -> str:
    """``manifest.jsonl`` for one process, ``manifest-<i>-of-<n>.jsonl`` for a shard.

    Example:
        >>> manifest_name((0, 1)), manifest_name((1, 4))
        ('manifest.jsonl', 'manifest-1-of-4.jsonl')
    """
    index, count = shard
    return "manifest.jsonl" if count == 1 else f"manifest-{index}-of-{count}.jsonl"


def bench_output_path(out: Path, relative: Path, severity: int) -> Path:
    """Where the relit copy of ``relative`` at ``severity`` goes (always PNG, lossless).

    Example:
        >>> bench_output_path(Path("out"), Path("cat/1.jpg"), 3).as_posix()
        'out/severity_3/cat/1.png'
    """
    return out / SEVERITY_FOLDER.format(severity) / relative.with_suffix(".png")


def read_manifest(path: Path, repair: bool = False) -> list[dict[str, Any]]:
    """The records of one manifest file.

    A last line without its newline is what a killed writer leaves: it is ignored, and with
    ``repair`` (only for the manifest this process owns) cut off the file. Any other line that
    is not JSON is an error naming the file and line.
    """
    data = path.read_bytes()
    complete, newline, torn = data.rpartition(b"\n")
    if torn and repair:
        with open(path, "r+b") as handle:
            handle.truncate(len(complete) + len(newline))
    records = []
    for number, line in enumerate(complete.split(b"\n"), start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: line {number} is not JSON ({error}); the manifest is "
                             "damaged") from None
    return records


def read_manifests(out: str | Path) -> list[dict[str, Any]]:
    """All records of all manifests (every shard) under ``out``, in file-name order."""
    records: list[dict[str, Any]] = []
    for path in sorted(Path(out).glob(MANIFEST_GLOB)):
        records += read_manifest(path)
    return records


def load_rgb(path: Path) -> Tensor:
    """An image file as a float sRGB ``(1,3,H,W)`` batch in [0, 1]
    (:func:`~physlit_aug.image_types.read_image`: EXIF orientation applied, 16-bit scaled, alpha
    dropped)."""
    return read_image(path)[0]


def _relit_pixels(transform: PhysicsRelight, image: Tensor, fmt: ImageFormat,
                  scene: Any, params: RelightParams, context: Any = None) -> np.ndarray:
    """The ``(H,W,3)`` uint8 output of one draw (a grey source stays grey)."""
    with torch.no_grad():
        relit = transform.transform(image, scene, params, context=context)
    return to_pixels(keep_grayscale(relit, fmt.grayscale))


def _check_records(records: Sequence[dict[str, Any]], seed: int, identity: str,
                   shadows: bool, scale: int, out: Path) -> None:
    """Refuse to extend a build made with other settings (its outputs would be mixed); a record
    without ``severity_scale`` was made at version 1 of the severity table."""
    for record in records:
        found = (record.get("seed"), record.get("estimator"), record.get("shadows"),
                 record.get("severity_scale", 1))
        if found != (seed, identity, shadows, scale):
            raise ValueError(
                f"{out} holds a build with seed={found[0]}, estimator={found[1]!r}, "
                f"shadows={found[2]}, severity scale {found[3]} but this run has seed={seed}, "
                f"estimator={identity!r}, shadows={shadows}, severity scale {scale}; use a new "
                f"output folder (or the same settings: PhysicsRelight(severity_scale=...))")


def _check_layout(source: Path, out: Path, jobs: Sequence[Job]) -> None:
    """``out`` outside ``source``; no two sources written as one output (all listed)."""
    check_output_folder(out, [source])
    check_collisions(jobs, lambda job: job.relative.with_suffix(".png"))


def _append(handle: IO[str], record: Mapping[str, Any]) -> None:
    handle.write(json.dumps(record, sort_keys=True) + "\n")
    handle.flush()
    os.fsync(handle.fileno())


@dataclass(frozen=True)
class BuildStep:
    """One output of this shard, as :func:`iter_relit_set` handled it.

    Attributes:
        output: the image path.
        written: whether the image was written by this call.
        record: the manifest record added by this call (None when it was already recorded).
        source: the source file.
        error: why the source failed (its remaining outputs were not written; None when it
            did not fail).
    """

    output: Path
    written: bool
    record: dict[str, Any] | None
    source: Path | None = None
    error: str | None = None

    @property
    def skipped(self) -> bool:
        """Whether the output was already complete (file and manifest line)."""
        return not self.written and self.record is None and self.error is None


def iter_relit_set(src: str | Path, out: str | Path, severities: Sequence[int] = SEVERITIES,
                   seed: int = 0, transform: PhysicsRelight | None = None,
                   shard: Sequence[int] = (0, 1), progress: bool = True,
                   strict: bool = False) -> Iterator[BuildStep]:
    """The work of :func:`build_relit_set`, one :class:`BuildStep` per output of this shard.

    A source that cannot be read or relit gives one step with its ``error`` (and no manifest
    line) and the build goes on; with ``strict`` it raises :class:`~physlit_aug.files.
    FileFailedError`. Stopping the iteration (or an interrupt) at any point leaves a consistent,
    resumable build.
    """
    from tqdm import tqdm

    source, out = Path(src), Path(out)
    if not source.is_dir():
        raise FileNotFoundError(f"source folder {source} does not exist")
    severities = check_severities(severities)
    shard = check_shard(shard)
    transform = transform if transform is not None else PhysicsRelight(seed=seed)
    if not isinstance(transform, PhysicsRelight):
        raise TypeError(f"transform must be a PhysicsRelight, got {type(transform).__name__}")
    all_jobs = find_images([source])
    _check_layout(source, out, all_jobs)
    jobs = [job for job in all_jobs if shard_of(job.relative, shard[1]) == shard[0]]

    identity = transform.estimator_identity()  # resolves the estimators: fails early
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    manifest = out / manifest_name(shard)
    if manifest.exists():
        read_manifest(manifest, repair=True)
    previous = read_manifests(out)
    _check_records(previous, seed, identity, transform.shadows, transform.severity_scale, out)
    recorded = {record["output"] for record in previous}

    with open(manifest, "a", encoding="utf-8") as handle:
        bar = tqdm(jobs, desc=f"bench build {shard[0]}/{shard[1]}", unit="image",
                   disable=not progress)
        for job in bar:
            paths = {s: bench_output_path(out, job.relative, s) for s in severities}
            todo = [s for s in severities if not paths[s].exists()
                    or paths[s].relative_to(out).as_posix() not in recorded]
            for severity in severities:
                if severity not in todo:
                    yield BuildStep(paths[severity], written=False, record=None,
                                    source=job.source)
            if not todo:
                continue
            try:
                yield from _build_source(job, out, paths, todo, seed, transform, identity,
                                         recorded, handle)
            except Exception as error:  # one bad file never stops the build
                if strict:
                    raise FileFailedError(f"{job.source}: {describe_error(error)}") from error
                yield BuildStep(paths[todo[0]], written=False, record=None, source=job.source,
                                error=describe_error(error))


def _build_source(job: Job, out: Path, paths: Mapping[int, Path], todo: Sequence[int], seed: int,
                  transform: PhysicsRelight, identity: str, recorded: set[str],
                  handle: IO[str]) -> Iterator[BuildStep]:
    """The missing outputs (and manifest lines) of one source file."""
    image, _, fmt = read_image(job.source)
    source_hash = sha256_file(job.source)
    with torch.no_grad():
        scene = transform.estimate_scene(image)
        context = transform.prepare(image, scene, fit_lighting(image, scene))
    for severity in todo:
        path = paths[severity]
        draw_seed = variant_seed(seed, job.relative, severity)
        generator = torch.Generator().manual_seed(draw_seed)
        params = sample_relight_params(scene, severity, generator, p=1.0,
                                       scale=transform.severity_scale)
        written = not path.exists()
        if written:
            save_png_atomic(_relit_pixels(transform, image, fmt, scene, params, context), path)
        relative_out = path.relative_to(out).as_posix()
        record: dict[str, Any] | None = None
        if relative_out not in recorded:
            record = {
                "format": MANIFEST_FORMAT,
                "source": job.relative.as_posix(),
                "source_sha256": source_hash,
                "severity": severity,
                "seed": seed,
                "draw_seed": draw_seed,
                "params": params.as_dict(),
                "estimator": identity,
                "shadows": transform.shadows,
                "severity_scale": transform.severity_scale,
                "version": __version__,
                "output": relative_out,
            }
            _append(handle, record)
            recorded.add(relative_out)
        yield BuildStep(path, written=written, record=record, source=job.source)


def build_relit_set(src: str | Path, out: str | Path, severities: Sequence[int] = SEVERITIES,
                    seed: int = 0, transform: PhysicsRelight | None = None,
                    shard: Sequence[int] = (0, 1), progress: bool = True,
                    strict: bool = False) -> BuildSummary:
    """Write relit copies of the images under ``src`` at each severity, with a manifest.

    See the module docstring for the layout and the guarantees (deterministic, resumable, atomic,
    shardable). Every output is relit (the transform's ``p`` and ``severity`` are not used; its
    estimators, field of view, working size and shadows are).

    Args:
        src: folder of images (any tree; an ``ImageFolder`` tree stays one).
        out: output folder (created; must not be inside ``src``).
        severities: levels in 1..5.
        seed: base seed of the draws.
        transform: a configured :class:`PhysicsRelight` (default: ``PhysicsRelight()`` with the
            default estimators).
        shard: ``(index, count)``: this process handles the sources with
            :func:`shard_of` ``== index`` (``torchrun``: :func:`shard_from_env`).
        progress: show a tqdm progress bar.
        strict: stop at the first source file that fails (default: list it in ``failed`` and
            go on).

    Returns:
        A :class:`BuildSummary` of what this call did.
    """
    shard = check_shard(shard)
    written = recorded = skipped = 0
    failed: list[tuple[Path, str]] = []
    for step in iter_relit_set(src, out, severities, seed, transform, shard, progress, strict):
        written += step.written
        recorded += step.record is not None
        skipped += step.skipped
        if step.error is not None and step.source is not None:
            failed.append((step.source, step.error))
    return BuildSummary(written=written, recorded=recorded, skipped=skipped,
                        manifest=Path(out) / manifest_name(shard), failed=tuple(failed))


@functools.lru_cache(maxsize=_TRANSFORM_CACHE_SIZE)
def _cached_transform(items: tuple[tuple[str, Any], ...]) -> PhysicsRelight:
    return PhysicsRelight(seed=0, **dict(items))


def _transform_for(transform_kwargs: dict[str, Any]) -> PhysicsRelight:
    """A :class:`PhysicsRelight` for these settings, reused across calls (estimators load once)
    when the settings are hashable."""
    items = tuple(sorted(transform_kwargs.items()))
    try:
        hash(items)
    except TypeError:
        return PhysicsRelight(seed=0, **transform_kwargs)
    return _cached_transform(items)


@torch.no_grad()
def relight_corrupt(image: Any, severity: int, seed: int = 0,
                    transform: PhysicsRelight | None = None, **transform_kwargs: Any) -> Any:
    """Relight one image at ``severity``, like ``imagecorruptions.corrupt``; same type out as in.

    The draw depends only on ``(seed, severity)`` (not on earlier calls, workers or global RNG
    state), so a call repeats exactly. For a batch tensor the images get distinct draws from the
    one generator.

    Args:
        image: ``(H,W,3)`` uint8 numpy array (as ``imagecorruptions``), or any image
            :class:`PhysicsRelight` accepts (tensor ``(3,H,W)``/``(B,3,H,W)`` float or uint8,
            PIL image, float array).
        severity: 1..5.
        seed: seed of the draw.
        transform: a configured :class:`PhysicsRelight` to use for its estimators and shadows
            (its own seed, ``p`` and severity are not used).
        **transform_kwargs: otherwise, :class:`PhysicsRelight` arguments (``depth=``,
            ``intrinsics=``, ``fov_deg=``, ``shadows=``, ``max_side=``).

    Returns:
        The relit image, of the input's type, dtype, layout and device.

    Example:
        >>> from physlit_aug.estimators.depth import GivenDepth
        >>> img = np.full((16, 20, 3), 128, dtype=np.uint8)
        >>> out = relight_corrupt(img, 2, depth=GivenDepth(torch.full((1, 16, 20), 3.0)))
        >>> out.shape, out.dtype
        ((16, 20, 3), dtype('uint8'))
    """
    severity_level(severity)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if transform is not None and transform_kwargs:
        raise ValueError(f"give either transform or PhysicsRelight arguments, not both "
                         f"(got {sorted(transform_kwargs)})")
    if transform is None:
        transform = _transform_for(transform_kwargs)
    rgb, alpha, fmt = to_batch("image", image)
    scene = transform.estimate_scene(rgb)
    generator = torch.Generator().manual_seed(variant_seed(seed, Path(), severity))
    params = sample_relight_params(scene, severity, generator, p=1.0,
                                   scale=transform.severity_scale)
    out = transform.transform(rgb, scene, params)
    return from_batch(out, alpha, fmt)


def replay_record(record: Mapping[str, Any], src: str | Path,
                  transform: PhysicsRelight) -> np.ndarray:
    """Re-render one manifest record from its source and stored parameters: ``(H,W,3)`` uint8.

    ``transform`` must have the estimators the record names (``record["estimator"]``).
    """
    image, _, fmt = read_image(Path(src) / record["source"])
    with torch.no_grad():
        scene = transform.estimate_scene(image)
        context = transform.prepare(image, scene, fit_lighting(image, scene))
    params = RelightParams.from_dict(record["params"])
    return _relit_pixels(transform, image, fmt, scene, params, context)
