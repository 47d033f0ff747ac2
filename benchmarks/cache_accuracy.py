"""Relight accuracy through the scene cache: the compact entries against the full float16 maps.

    python benchmarks/cache_accuracy.py [--rooms 24] [--size 256] [--threads 1]

The measure of ``benchmarks/relight_accuracy.py`` (held-out procedural rooms under an overcast
sky, relit at every severity, one draw per room and severity, PSNR against the renderer's exact
image of the same change), run in one process on the same rooms and draws for the estimated
scene as it comes from the estimators and as it comes back from each cache format:

* **format 1**: the full-resolution maps stored as float16 (the cache of earlier releases);
* **format 2**: :class:`~physlit_aug.cache.CompactScene` through a real
  :class:`~physlit_aug.cache.SceneCache` (bytes on disk reported), with the stored fit of the
  image's own lighting, and with the lighting fitted again on the rebuilt scene (what a crop
  carrying the maps does).

Both formats relight from the lighting fitted on the full-precision scene, as a cache hit does.
Reported: mean PSNR per severity and over all draws, and the paired difference to format 1
(mean ± standard error over draws).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch
from torch import Tensor

from benchmarks.relight_accuracy import SEED_OFFSET, SEVERITIES, summarise
from physlit_aug.cache import SceneCache, cache_key
from physlit_aug.lighting import sample_relight_params
from physlit_aug.metrics import psnr
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import fit_lighting
from physlit_aug.scenes import lighting_preset, render_relit, render_room, sample_rooms
from physlit_aug.transforms import PhysicsRelight

METHODS = ("estimated scene, no cache", "cache format 1 (full maps, float16)",
           "cache format 2 (compact), stored fit", "cache format 2 (compact), fit again")


def _stack(scenes: list[SceneEstimate]) -> SceneEstimate:
    first = scenes[0]
    values: dict[str, Any] = {}
    for name, value in vars(first).items():
        values[name] = None if value is None else torch.cat([getattr(s, name) for s in scenes])
    return SceneEstimate(**values)


def through_cache(image: Tensor, scene: SceneEstimate, folder: Path
                  ) -> tuple[SceneEstimate, Lighting, list[int]]:
    """Each image's scene saved to and loaded from a real :class:`SceneCache`; the rebuilt
    scenes, their stored lighting and the entries' sizes in bytes."""
    cache = SceneCache(folder)
    scenes, shs, sizes = [], [], []
    for index in range(image.shape[0]):
        one = image[index:index + 1]
        part = scene.select(index)
        key = cache_key(one, "accuracy", "0")
        path = cache.save(key, part, fit_lighting(one, part))
        sizes.append(path.stat().st_size)
        hit = cache.load(key, one)
        assert hit is not None
        scenes.append(hit[0])
        shs.append(hit[1].sh)
    return _stack(scenes), Lighting(sh=torch.cat(shs)), sizes


def measure(n: int, size: int, seed_offset: int = SEED_OFFSET) -> dict[str, object]:
    rooms = sample_rooms(list(range(seed_offset, seed_offset + n)), size=size)
    lighting, _ = lighting_preset(rooms, "overcast", torch.Generator().manual_seed(0))
    original = render_room(rooms, lighting)
    image = original.image_srgb
    transform = PhysicsRelight()
    with torch.no_grad():
        estimated = transform.estimate_scene(image)
        base = fit_lighting(image, estimated)
        old = estimated.to(dtype=torch.float16).to(dtype=torch.float32)
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            compact, stored, sizes = through_cache(image, estimated, Path(folder))
            cache_seconds = time.perf_counter() - start
        contexts = {
            METHODS[0]: (estimated, transform.prepare(image, estimated, base=base)),
            METHODS[1]: (old, transform.prepare(image, old, base=base)),
            METHODS[2]: (compact, transform.prepare(image, compact, base=stored)),
            METHODS[3]: (compact, transform.prepare(image, compact)),
        }
    per_image: dict[str, list[float]] = {m: [] for m in METHODS}
    severity_of: list[int] = []
    for severity in SEVERITIES:
        with torch.no_grad():
            params = sample_relight_params(original.image_scene, severity,
                                           torch.Generator().manual_seed(severity))
            exact = render_relit(rooms, original, params).image_srgb
            for method, (scene, context) in contexts.items():
                draw = sample_relight_params(scene, severity,
                                             torch.Generator().manual_seed(severity))
                out = transform.transform(image, scene, draw, context=context)
                per_image[method] += psnr(out, exact).tolist()
        severity_of += [severity] * n
        print(f"severity {severity}: " + ", ".join(
            f"{m} {sum(per_image[m][-n:]) / n:.2f} dB" for m in METHODS), flush=True)
    return {"per_image": per_image, "severity": severity_of, "entry_bytes": sizes,
            "full_maps_bytes": sum(v.numel() * 2 for v in old.select(0).tensors().values()
                                   if v.is_floating_point()),
            "cache_seconds_per_image": cache_seconds / n}


def markdown(raw: dict[str, object], n: int, size: int) -> str:
    per_image: dict[str, list[float]] = raw["per_image"]  # type: ignore[assignment]
    severity_of: list[int] = raw["severity"]  # type: ignore[assignment]
    sizes: list[int] = raw["entry_bytes"]  # type: ignore[assignment]
    reference = per_image[METHODS[1]]
    lines = [f"Relight accuracy through the scene cache: {n} held-out rooms at {size}x{size}, "
             "one draw per room and severity (`python benchmarks/cache_accuracy.py "
             f"--rooms {n} --size {size}`). PSNR in dB against the exact render.", "",
             "| scene | " + " | ".join(f"s{s}" for s in SEVERITIES)
             + " | all | vs format 1 (paired) |", "|---|" + "---|" * (len(SEVERITIES) + 2)]
    for method in METHODS:
        values = per_image[method]
        cells = [f"{sum(v for v, s in zip(values, severity_of, strict=True) if s == sev) / n:.2f}"
                 for sev in SEVERITIES]
        diff = summarise([a - b for a, b in zip(values, reference, strict=True)])
        lines.append(f"| {method} | " + " | ".join(cells)
                     + f" | {sum(values) / len(values):.2f} | "
                     f"{diff['mean']:+.3f} ± {diff['se']:.3f} |")
    lines += ["", f"Entry size (format 2, on disk): {min(sizes)}-{max(sizes)} bytes per image; "
              f"the full float16 maps of format 1: {raw['full_maps_bytes']} bytes. Save + load + "
              f"rebuild: {1e3 * float(raw['cache_seconds_per_image']):.1f} ms per image."]  # type: ignore[arg-type]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rooms", type=int, default=24)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    if args.rooms < 2 or args.size < 32:
        parser.error("--rooms must be >= 2 and --size >= 32")
    torch.set_num_threads(args.threads)
    raw = measure(args.rooms, args.size)
    text = markdown(raw, args.rooms, args.size)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cache_accuracy.json").write_text(json.dumps(raw, indent=1) + "\n")
    (out / "cache_accuracy.md").write_text(text)
    print(text)
    return raw


if __name__ == "__main__":
    main()
