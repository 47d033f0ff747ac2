"""Path-traced training / evaluation data from Mitsuba 3: a resumable, sharded background job.

    python -m training.render_mitsuba --out runs/mitsuba/train --split train --count 1200 \\
        --size 128 160 --spp 32 [--shard i/n] [--relight]

Scenes come from :func:`physlit_aug.scenes.mitsuba.random_scene` (train seeds from 0, eval
seeds from :data:`~physlit_aug.scenes.mitsuba.EVAL_SEED_OFFSET`; each split uses its own photo
textures). Every 16 scenes make one ``shard_00000.safetensors`` (written to a temporary file and
renamed, with the umask's mode: a stopped job leaves no half shard; existing shards are skipped on
a rerun, so the same command continues it). ``--shard i/n`` renders only the shards ``j`` with
``j % n == i`` (several processes side by side). A scene that fails to render is logged and left
out of its shard (the ``seed`` tensor says which scenes a shard holds).

Tensors per shard (``N`` scenes): ``image`` (N,3,H,W) float16 linear RGB, auto-exposed to a mean
luminance of 0.18 (``exposure`` (N,) float32: the gain applied to the renderer's radiance);
``albedo`` (N,3,H,W) float16 linear; ``normals`` (N,3,H,W) float16 unit, camera frame (x right,
y down, z forward), toward the camera; ``depth`` (N,1,H,W) float16 z-depth in metres; ``mask``
(N,1,H,W) bool (valid pixels: geometry, no sky); ``fov_deg`` (N,) float32 horizontal field of
view; ``seed`` (N,) int64; ``kind`` (N,) int64 (index into ``KINDS``). With ``--relight``
(evaluation), also ``target_image`` (the exact render under the scene's lights plus a known lamp
or sun, same exposure) and the added light: ``target_lamp_on``/``target_sun_on`` (N,) bool,
``target_lamp_position`` (N,3) camera frame, ``target_lamp_intensity`` (N,3),
``target_sun_direction`` (N,3) camera frame, ``target_sun_irradiance`` (N,3), in the exposed
image's units. ``manifest.json`` records the split, seeds, samples, size, Mitsuba version and
variant, the maps' version (:data:`~physlit_aug.scenes.mitsuba.MAPS_VERSION`; a folder of another
version is not continued) and timings. Read them back with
:func:`physlit_aug.scenes.mitsuba.read_shards`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from physlit_aug.files import atomic_write_bytes
from physlit_aug.scenes import mitsuba as pt

SHARD_SIZE = 16
FLOAT16_MAX = 60000.0
HALF_KEYS = ("image", "albedo", "normals", "depth", "target_image")


def shard_path(out: Path, index: int) -> Path:
    return out / f"shard_{index:05d}.safetensors"


def stack_examples(examples: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """One shard's tensors from its examples (images float16, clamped to float16's range)."""
    stacked = {key: torch.stack([e[key] for e in examples]) for key in examples[0]}
    for key in HALF_KEYS:
        if key in stacked:
            stacked[key] = stacked[key].clamp(-FLOAT16_MAX, FLOAT16_MAX).to(torch.float16)
    for key in ("fov_deg", "exposure"):
        stacked[key] = stacked[key].float()
    return {key: value.contiguous() for key, value in stacked.items()}


def write_atomic(path: Path, tensors: dict[str, Tensor]) -> None:
    """Write a shard through :func:`physlit_aug.files.atomic_write_bytes` (a temporary file
    renamed into place, with the umask's mode: readable by the users a plain write would let)."""
    from safetensors.torch import save

    atomic_write_bytes(path, save(tensors))


def write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    atomic_write_bytes(out / "manifest.json", json.dumps(manifest, indent=1).encode())


def render_shard(index: int, args: argparse.Namespace, log: Any) -> tuple[dict[str, Tensor],
                                                                          list[float]]:
    examples, seconds = [], []
    first = args.seed_offset + index * SHARD_SIZE
    for seed in range(first, min(first + SHARD_SIZE, args.seed_offset + args.count)):
        start = time.perf_counter()
        try:
            scene = pt.random_scene(seed, args.split)
            examples.append(pt.render_example(scene, tuple(args.size), args.spp,
                                              args.max_depth, relight=args.relight))
        except Exception:  # one bad scene never stops the job
            log(f"scene {seed} failed:\n{traceback.format_exc()}")
            continue
        seconds.append(time.perf_counter() - start)
        log(f"scene {seed} ({scene.kind}) {seconds[-1]:.1f} s")
    if not examples:
        return {}, seconds
    return stack_examples(examples), seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--split", choices=("train", "eval"), default="train")
    parser.add_argument("--count", type=int, default=1200, help="number of scenes")
    parser.add_argument("--size", type=int, nargs=2, default=(128, 160), metavar=("H", "W"))
    parser.add_argument("--spp", type=int, default=32, help="samples per pixel")
    parser.add_argument("--max-depth", type=int, default=4,
                        help="path vertices (4: direct light and two bounces)")
    parser.add_argument("--shard", default="0/1", help="i/n: render shards j with j %% n == i")
    parser.add_argument("--seed-offset", type=int, default=None,
                        help=f"first scene seed (default: 0 for train, {pt.EVAL_SEED_OFFSET} "
                             "for eval)")
    parser.add_argument("--relight", action="store_true",
                        help="also render each scene under a known added lamp or sun")
    parser.add_argument("--threads", type=int, default=1, help="render threads")
    args = parser.parse_args(argv)
    if args.seed_offset is None:
        args.seed_offset = 0 if args.split == "train" else pt.EVAL_SEED_OFFSET
    try:
        part, parts = (int(x) for x in args.shard.split("/"))
        if not 0 <= part < parts:
            raise ValueError
    except ValueError:
        parser.error(f"--shard must be i/n with 0 <= i < n, got {args.shard!r}")
    if args.count < 1:
        parser.error(f"--count must be >= 1, got {args.count}")
    torch.set_num_threads(1)
    mi = pt.mitsuba_module(threads=args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    def log(message: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {message}", flush=True)

    manifest_path = args.out / "manifest.json"
    manifest: dict[str, Any] = (json.loads(manifest_path.read_text()) if manifest_path.exists()
                                else {})
    settings = {"split": args.split, "size": list(args.size), "spp": args.spp,
                "max_depth": args.max_depth, "seed_offset": args.seed_offset,
                "relight": args.relight}
    old = {key: manifest[key] for key in settings if key in manifest}
    if manifest:  # shards of an older render() (maps version 1: before MAPS_VERSION) differ
        old["maps_version"] = manifest.get("maps_version", 1)
    settings["maps_version"] = pt.MAPS_VERSION
    if old and old != {key: settings[key] for key in old}:
        log(f"error: {args.out} holds shards made with {old}, not {settings}")
        return 2
    manifest.update(settings, count=max(args.count, manifest.get("count", 0)),
                    mitsuba_version=mi.__version__, variant=mi.variant(),
                    shard_size=SHARD_SIZE, shards=manifest.get("shards", {}))
    shards = range(part, (args.count + SHARD_SIZE - 1) // SHARD_SIZE, parts)
    log(f"{args.split}: {args.count} scenes, shards {part}/{parts}, {args.size[0]}x{args.size[1]}"
        f" px, {args.spp} spp, variant {mi.variant()}")
    for index in shards:
        path = shard_path(args.out, index)
        if path.exists():
            continue
        start = time.perf_counter()
        tensors, seconds = render_shard(index, args, log)
        if not tensors:
            log(f"shard {index}: no scene rendered")
            continue
        write_atomic(path, tensors)
        # Re-read the manifest: shards of other processes (--shard) may have been recorded.
        if manifest_path.exists():
            manifest["shards"] = {**json.loads(manifest_path.read_text()).get("shards", {}),
                                  **manifest["shards"]}
        manifest["shards"][path.name] = {
            "seeds": tensors["seed"].tolist(), "seconds": round(time.perf_counter() - start, 1),
            "seconds_per_image": round(sum(seconds) / max(len(seconds), 1), 2),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        write_manifest(args.out, manifest)
        log(f"wrote {path.name}: {len(seconds)} scenes, "
            f"{sum(seconds) / max(len(seconds), 1):.1f} s/image")
    write_manifest(args.out, manifest)
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
