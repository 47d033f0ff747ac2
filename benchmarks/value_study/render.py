"""Render the value study's images with Mitsuba 3 (resumable; cached outside git).

    python -m benchmarks.value_study.render --out runs/value_study            # the study's set
    python -m benchmarks.value_study.render --out runs/value_study --second 60  # confirmation

Every scene is rendered under the training family and under every test family (the training
scenes under the test families feed the upper-bound arm). One ``.npz`` per (split, scene,
family) under ``--out/renders``, written atomically; a file that exists is skipped, so an
interrupted run continues where it stopped, and one failing render is logged and skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks.value_study import scenes

SIZE = 64
SPP = 32
NIGHT_SPP = 16
"""Fewer samples at night: the low-light images are noisier, as a camera's are."""
TRAIN_SEED_BASE = 0
TEST_SEED_BASE = 100_000
SECOND_SEED_BASE = 200_000
"""Scenes of the confirmation set (``--split second``): chosen settings are checked here."""


def split_seeds(split: str, count: int) -> list[int]:
    base = {"train": TRAIN_SEED_BASE, "test": TEST_SEED_BASE, "second": SECOND_SEED_BASE}[split]
    return list(range(base, base + count))


def render_path(out: Path, split: str, seed: int, family: str) -> Path:
    return out / "renders" / split / f"{seed:06d}_{family}.npz"


def render_one(out: Path, split: str, seed: int, family: str, size: int, spp: int) -> bool:
    """Render and write one file unless it exists; True when written."""
    path = render_path(out, split, seed, family)
    if path.exists():
        return False
    scene = scenes.sample_scene(seed, "train" if split == "train" else "eval")
    result = scenes.render(scene, scenes.sample_lighting(scene, family), size,
                           NIGHT_SPP if family == "night" else spp, seed=seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(
        temporary, image=result.image, linear=result.linear.astype(np.float16),
        depth=result.depth, normals=result.normals.astype(np.float16),
        albedo=result.albedo.astype(np.float16), segmentation=result.segmentation,
        K=scenes.intrinsics(scene, size), exposure=result.exposure,
        albedo_class=scene["albedo_class"], shape_class=scene["shape_class"])
    os.replace(temporary, path)
    return True


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/value_study"))
    parser.add_argument("--train", type=int, default=180, help="training scenes")
    parser.add_argument("--test", type=int, default=120, help="test scenes")
    parser.add_argument("--second", type=int, default=0,
                        help="scenes of the confirmation set (test families only)")
    parser.add_argument("--size", type=int, default=SIZE)
    parser.add_argument("--spp", type=int, default=SPP)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    variant = scenes.set_variant(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "render_settings.json").write_text(json.dumps(
        {"size": args.size, "spp": args.spp, "night_spp": NIGHT_SPP, "variant": variant,
         "families": scenes.FAMILIES}, indent=2))
    # Interleave splits so that a partial render already holds train and test scenes.
    jobs: list[tuple[str, int]] = []
    train, test = split_seeds("train", args.train), split_seeds("test", args.test)
    for k in range(max(len(train), len(test))):
        jobs += [("train", s) for s in train[k:k + 1]] + [("test", s) for s in test[k:k + 1]]
    jobs += [("second", s) for s in split_seeds("second", args.second)]
    start, written, failed = time.perf_counter(), 0, 0
    for number, (split, seed) in enumerate(jobs):
        for family in scenes.FAMILIES:
            try:
                written += render_one(args.out, split, seed, family, args.size, args.spp)
            except Exception:  # one bad scene never stops the batch
                failed += 1
                print(f"FAILED {split} {seed} {family}:\n{traceback.format_exc()}", flush=True)
        if number % 20 == 0:
            print(f"{number + 1}/{len(jobs)} scenes, {written} written, {failed} failed, "
                  f"{time.perf_counter() - start:.0f} s ({variant})", flush=True)
    print(f"done: {written} written, {failed} failed, {time.perf_counter() - start:.0f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
