"""Throughput of the procedural room renderer (scenes per second), batched on the CPU.

One "scene" is the whole recipe a dataset item costs: sample the room from its seed, sample a
lighting, trace primary rays, evaluate the textures, trace shadow rays (or not) and shade with
:mod:`physlit_aug.physics.shading`. Timed with and without shadows, with 1 and 2 torch threads;
each figure is the best of ``--repeats`` timed batches after a warm-up (the best is the least
disturbed by other processes on a shared machine; the median and the rate per CPU second of
this process are reported too). A breakdown of one batch (layout and lighting sampling, primary
rays and textures, shadow rays, shading with :mod:`physlit_aug.physics.shading`) is printed
and stored.

On a machine shared with other jobs, OpenMP worker threads that spin while waiting steal the
cores from each other (2 threads were 10x slower than 1 under a load of 6); run with
``OMP_WAIT_POLICY=PASSIVE`` there. The policy and the load average are stored with the results.

Usage:
    OMP_WAIT_POLICY=PASSIVE python benchmarks/bench_scenes.py [--batch 32] [--size 128]
        [--repeats 5] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from physlit_aug.scenes import render_room, room_visibility, sample_room_lighting, sample_rooms
from physlit_aug.scenes.render import shade, trace_rooms

TARGETS = {"no_shadows": 50.0, "shadows": 20.0}
"""Scenes per second wanted at 128x128 on a 2-core CPU (issue 3)."""


def one_batch(seeds: list[int], size: int, shadows: bool) -> None:
    rooms = sample_rooms(seeds, size=size)
    lighting = sample_room_lighting(rooms, torch.Generator().manual_seed(seeds[0]))
    render_room(rooms, lighting, shadows=shadows)


def scenes_per_second(batch: int, size: int, repeats: int) -> dict[bool, dict[str, float]]:
    """Best and median rates, without and with shadows, timed in alternation.

    Alternating the two settings (after a warm-up of each) keeps a slow spell of a shared machine
    from landing on one of them only. ``cpu`` is the rate from this process's CPU time, less
    sensitive to other processes (meaningful with one thread).
    """
    for shadows in (False, True):
        one_batch(list(range(batch)), size, shadows)  # warm-up
    wall: dict[bool, list[float]] = {False: [], True: []}
    cpu: dict[bool, list[float]] = {False: [], True: []}
    for r in range(repeats):
        seeds = list(range((r + 1) * batch, (r + 2) * batch))
        for shadows in (False, True):
            start, start_cpu = time.perf_counter(), time.process_time()
            one_batch(seeds, size, shadows)
            wall[shadows].append(time.perf_counter() - start)
            cpu[shadows].append(time.process_time() - start_cpu)
    return {shadows: {"best": batch / min(wall[shadows]),
                      "median": batch / statistics.median(wall[shadows]),
                      "cpu": batch / min(cpu[shadows])} for shadows in (False, True)}


def breakdown(batch: int, size: int) -> dict[str, float]:
    """Seconds per stage for one batch (best of 3)."""
    stages: dict[str, list[float]] = {"layout": [], "primary_and_textures": [], "shadow_rays": [],
                                      "shading": []}
    for r in range(3):
        seeds = list(range(r * batch, (r + 1) * batch))
        t0 = time.perf_counter()
        rooms = sample_rooms(seeds, size=size)
        lighting = sample_room_lighting(rooms, torch.Generator().manual_seed(r))
        t1 = time.perf_counter()
        geometry = trace_rooms(rooms)
        t2 = time.perf_counter()
        visibility = room_visibility(rooms, geometry, lighting)
        t3 = time.perf_counter()
        shade(geometry, lighting, visibility)  # physics.shading, grouped by lit lights
        t4 = time.perf_counter()
        for name, seconds in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            stages[name].append(seconds)
    return {name: min(values) for name, values in stages.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).parent / "results" / "bench_scenes.json")
    args = parser.parse_args()

    results = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        rates = scenes_per_second(args.batch, args.size, args.repeats)
        for shadows, rate in rates.items():
            key = "shadows" if shadows else "no_shadows"
            row = {"threads": threads, "shadows": shadows, "scenes_per_s": rate["best"],
                   "scenes_per_s_median": rate["median"], "scenes_per_cpu_s": rate["cpu"],
                   "target": TARGETS[key], "meets_target": rate["best"] >= TARGETS[key]}
            results.append(row)
            print(f"threads={threads} shadows={shadows!s:5}  {rate['best']:7.1f} scenes/s "
                  f"(median {rate['median']:.1f}, per CPU second {rate['cpu']:.1f}; "
                  f"target {TARGETS[key]:.0f})")
        stages = breakdown(args.batch, args.size)
        results.append({"threads": threads, "breakdown_s_per_batch": stages})
        print("  breakdown per batch: " + ", ".join(f"{k} {v:.3f}s" for k, v in stages.items()))

    payload = {
        "benchmark": "procedural rooms, render_room with all buffers",
        "batch": args.batch, "size": args.size, "repeats": args.repeats,
        "torch": torch.__version__, "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
