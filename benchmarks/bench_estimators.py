"""Speed of scene estimation: the bundled nets against the Depth Anything V2-Small architecture.

All contenders run in one process on the same input, a batch of 256x256 sRGB images, with the
same thread count (default 2), interleaved repeat by repeat so that they share the machine's
load (the CPU is shared: the process CPU time per image is reported next to the wall time,
it is much less sensitive to other processes):

* ``bundled depth + normals``: :class:`physlit_aug.estimators.bundled.BundledDepth` (resize to
  the 128-px working resolution, net, upsampling, camera-facing normals);
* ``bundled intrinsics``: :class:`~physlit_aug.estimators.bundled.BundledIntrinsics` (net,
  refinement with albedo fixed, detail transfer to full resolution);
* ``bundled total``: both, what ``estimate(depth="bundled", intrinsics="bundled")`` runs;
* ``pa.estimate (bundled, bundled)``: the public entry point end to end (validation, working
  resolution, least-squares shading, residual);
* ``Depth Anything V2-Small (random weights)``: ``transformers.DepthAnythingForDepthEstimation``
  built from ``DepthAnythingConfig`` with a DINOv2-Small backbone (hidden 384, 12 layers, 6 heads,
  patch 14; neck 48/96/192/384, fusion 64: the published V2-Small sizes) and random weights (no
  download), on the same images normalised with ImageNet statistics; depth only. Its input side
  is cropped to a multiple of the patch size (252 for 256).

Targets (issue 4): bundled total >= 10 images/s at 256x256 with 2 threads and batch 16, and at
least 5x faster than Depth Anything V2-Small timed in the same run.

Usage:
    python benchmarks/bench_estimators.py [--batch 16] [--size 256] [--threads 2] [--repeats 5]
        [--out benchmarks/results/bench_estimators.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
TARGET_IMAGES_PER_S = 10.0
TARGET_SPEEDUP = 5.0


def depth_anything_v2_small() -> torch.nn.Module:
    """The Depth Anything V2-Small architecture with random weights (no download)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6,
                            mlp_ratio=4, patch_size=14, image_size=518,
                            out_indices=[3, 6, 9, 12], reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, patch_size=14,
                                 reassemble_hidden_size=384, reassemble_factors=[4, 2, 1, 0.5],
                                 neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
                                 head_hidden_size=32, depth_estimation_type="relative")
    torch.manual_seed(0)
    return DepthAnythingForDepthEstimation(config).eval()


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def run(batch: int = 16, size: int = 256, threads: int = 2, repeats: int = 5,
        with_depth_anything: bool = True, weights: str | None = None) -> dict[str, Any]:
    """Time every contender; returns per-image wall and CPU seconds (medians over repeats)."""
    import physlit_aug as pa  # noqa: F401  (the package import cost is not timed)
    from physlit_aug.estimators import estimate
    from physlit_aug.estimators.bundled import BundledDepth, BundledIntrinsics

    torch.set_num_threads(threads)
    image = torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(0))
    depth, decomposer = BundledDepth(weights), BundledIntrinsics(weights)
    state: dict[str, Any] = {}

    def bundled_depth() -> None:
        state["normals"] = depth(image).normals

    def bundled_intrinsics() -> None:
        decomposer(image, state["normals"])

    def public_estimate() -> None:
        estimate(image, depth=depth, intrinsics=decomposer)

    contenders: dict[str, Callable[[], None]] = {
        "bundled depth + normals": bundled_depth,
        "bundled intrinsics": bundled_intrinsics,
        "pa.estimate (bundled, bundled)": public_estimate,
    }
    if with_depth_anything:
        model = depth_anything_v2_small()
        side = size - size % 14
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        pixels = ((image - mean) / std)[..., :side, :side].contiguous()

        @torch.inference_mode()
        def depth_anything() -> None:
            model(pixel_values=pixels)

        contenders["Depth Anything V2-Small (random weights)"] = depth_anything
        state["depth_anything_input"] = side
    load_before = os.getloadavg()[0]
    with torch.inference_mode():
        for fn in contenders.values():  # warm-up (allocations, one-off kernels)
            fn()
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in contenders}
        for _ in range(repeats):
            for name, fn in contenders.items():
                times[name].append(_timed(fn))
    rows: dict[str, dict[str, float]] = {}
    for name, samples in times.items():
        rows[name] = {"wall_s_per_image": statistics.median(w for w, _ in samples) / batch,
                      "cpu_s_per_image": statistics.median(c for _, c in samples) / batch}
    total = {key: rows["bundled depth + normals"][key] + rows["bundled intrinsics"][key]
             for key in ("wall_s_per_image", "cpu_s_per_image")}
    rows["bundled total"] = total
    for row in rows.values():
        row["images_per_s"] = 1.0 / row["wall_s_per_image"]
    result: dict[str, Any] = {
        "batch": batch, "size": size, "threads": threads, "repeats": repeats,
        "weights": weights or "physlit_aug/assets",
        "contenders": rows,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "torch": torch.__version__,
                    "load_average_1min_before": load_before,
                    "load_average_1min_after": os.getloadavg()[0]},
        "targets": {"images_per_s": TARGET_IMAGES_PER_S, "speedup_vs_depth_anything":
                    TARGET_SPEEDUP},
    }
    result["bundled_images_per_s"] = total["images_per_s"]
    if with_depth_anything:
        da = rows["Depth Anything V2-Small (random weights)"]
        result["depth_anything_input_side"] = state["depth_anything_input"]
        result["speedup_vs_depth_anything_wall"] = da["wall_s_per_image"] / total[
            "wall_s_per_image"]
        result["speedup_vs_depth_anything_cpu"] = da["cpu_s_per_image"] / total["cpu_s_per_image"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-depth-anything", action="store_true")
    parser.add_argument("--weights", default=None,
                        help="folder with other bundled weights (default: the shipped ones)")
    parser.add_argument("--out", default="benchmarks/results/bench_estimators.json")
    args = parser.parse_args()
    result = run(args.batch, args.size, args.threads, args.repeats, not args.no_depth_anything,
                 args.weights)
    print(f"{'contender':45s} {'ms/image wall':>14s} {'ms/image CPU':>13s} {'images/s':>9s}")
    for name, row in result["contenders"].items():
        print(f"{name:45s} {1000 * row['wall_s_per_image']:14.1f} "
              f"{1000 * row['cpu_s_per_image']:13.1f} {row['images_per_s']:9.1f}")
    if "speedup_vs_depth_anything_wall" in result:
        print(f"bundled total vs Depth Anything V2-Small: "
              f"{result['speedup_vs_depth_anything_wall']:.1f}x faster (wall), "
              f"{result['speedup_vs_depth_anything_cpu']:.1f}x (CPU time)")
    print(f"load average {result['machine']['load_average_1min_before']:.1f} -> "
          f"{result['machine']['load_average_1min_after']:.1f} on {result['machine']['cpus']} "
          "CPUs")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
