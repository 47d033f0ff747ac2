"""Exposure drift: does a relit image get brighter or darker than its draw's ``stops`` say?

    python benchmarks/exposure_drift.py [--rooms 24] [--size 96] [--out benchmarks/results]

Procedural rooms with their ground-truth scenes (``scene=``, so estimation plays no part) are
relit at every severity by ``PhysicsRelight(auto_exposure=True)`` and ``(auto_exposure=False)``
in the same run, once with the drawn parameters and once with the same draws at ``stops = 0``
(no clipping from the exposure change itself). The drift of one image is
``log2(mean lum(lin out) / mean lum(lin in)) - stops``: 0 when the image's brightness changes
exactly by its exposure change. Reported per severity: the mean drift (bias) and its mean
absolute value, for all images and for those that got a lamp or sun; and the clipped fraction.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch

from physlit_aug.physics.color import luminance, srgb_to_linear
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.scenes.dataset import SyntheticRooms
from physlit_aug.transforms import PhysicsRelight

SEED_OFFSET = 12345


def rooms(n: int, size: int) -> tuple[SceneEstimate, torch.Tensor]:
    items = [SyntheticRooms(n, size=size, seed_offset=SEED_OFFSET)[i] for i in range(n)]
    scene = SceneEstimate(**{k: torch.stack([it[k] for it in items])
                             for k in ("depth", "normals", "albedo", "shading", "K")})
    return scene, torch.stack([it["image"] for it in items])


def drift(image: torch.Tensor, out: torch.Tensor, stops: torch.Tensor) -> torch.Tensor:
    def mean(x: torch.Tensor) -> torch.Tensor:
        return luminance(srgb_to_linear(x), dim=1).mean(dim=(1, 2, 3))

    return torch.log2(mean(out) / mean(image)) - stops


def measure(n: int, size: int) -> dict[str, dict[str, dict[str, float]]]:
    scene, image = rooms(n, size)
    results: dict[str, dict[str, dict[str, float]]] = {}
    for auto in (True, False):
        rows: dict[str, dict[str, float]] = {}
        for severity in range(1, 6):
            t = PhysicsRelight(severity=severity, seed=1, auto_exposure=auto)
            drawn = t(image, scene=scene)
            params = t.last_params
            flat = t(image, scene=scene, params=replace(params, stops=torch.zeros(n)))
            lit = params.lamp_on | params.sun_on
            row: dict[str, float] = {}
            for label, out, stops in (("drawn", drawn, params.stops),
                                      ("stops0", flat, torch.zeros(n))):
                d = drift(image, out, stops)
                row[f"{label}_bias"] = float(d.mean())
                row[f"{label}_abs"] = float(d.abs().mean())
                row[f"{label}_lamp_or_sun_bias"] = float(d[lit].mean()) if lit.any() else 0.0
                row[f"{label}_clipped"] = float((out >= 0.999).float().mean())
            rows[str(severity)] = row
        results["auto_exposure" if auto else "no_auto_exposure"] = rows
    return results


def markdown(results: dict[str, dict[str, dict[str, float]]], n: int, size: int) -> str:
    lines = [f"Exposure drift (stops) on {n} ground-truth rooms at {size}x{size}, same draws "
             "(`python benchmarks/exposure_drift.py`):", "",
             "| severity | mode | bias | mean abs | bias, lamp/sun | bias at stops 0 | "
             "bias at stops 0, lamp/sun | clipped |", "|---|---|---|---|---|---|---|---|"]
    for severity in map(str, range(1, 6)):
        for mode, rows in results.items():
            r = rows[severity]
            lines.append(f"| {severity} | {mode} | {r['drawn_bias']:+.2f} | {r['drawn_abs']:.2f} "
                         f"| {r['drawn_lamp_or_sun_bias']:+.2f} | {r['stops0_bias']:+.2f} | "
                         f"{r['stops0_lamp_or_sun_bias']:+.2f} | {r['drawn_clipped']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rooms", type=int, default=24)
    parser.add_argument("--size", type=int, default=96)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = measure(args.rooms, args.size)
    report = {"setup": {"rooms": args.rooms, "size": args.size, "seed_offset": SEED_OFFSET},
              "results": results}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "exposure_drift.json").write_text(json.dumps(report, indent=2) + "\n")
    text = markdown(results, args.rooms, args.size)
    (out / "exposure_drift.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main()
