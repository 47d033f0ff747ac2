"""PhysicsRelight in a data pipeline: per-image cost with a cached scene, DataLoader throughput
with the scene cache cold and warm, and peak memory; the albumentations / kornia lighting
transforms timed in the same run on the same images.

Usage:
    python benchmarks/bench_relight.py [--n 32] [--size 256] [--variants 2] [--workers 2]
                                       [--rounds 5] [--out benchmarks/results/bench_relight.json]

Images are crops of the scikit-image photos (real photographs). Depth comes from the default
estimator when it is available, otherwise from a synthetic floor plane (reported in the JSON).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import albumentations as A
import kornia
import kornia.augmentation as KA
import numpy as np
import torch
from skimage import data
from timing import interleaved_ms

import physlit_aug as pa
from physlit_aug.estimators.api import DEFAULT_DEPTH_ESTIMATOR
from physlit_aug.estimators.base import EstimatorNotAvailableError, get_depth_estimator
from physlit_aug.lighting import sample_relight_params, shadow_geometry
from physlit_aug.lighting.priors import SHADOW_STEPS
from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.shadows import screen_space_visibility
from physlit_aug.relighting import fit_lighting
from physlit_aug.transforms import _compiled_trace

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry")


class Photos(torch.utils.data.Dataset):
    """``n`` square crops of the scikit-image photos as uint8 ``(3,S,S)`` tensors (+ depth)."""

    def __init__(self, n: int, size: int, plane_depth: bool) -> None:
        rng = np.random.default_rng(0)
        photos = [getattr(data, name)() for name in PHOTOS]
        self.items = []
        for i in range(n):
            photo = photos[i % len(photos)]
            if photo.ndim == 2:
                photo = np.stack([photo] * 3, axis=-1)
            side = min(photo.shape[:2])
            top = int(rng.integers(0, photo.shape[0] - side + 1))
            left = int(rng.integers(0, photo.shape[1] - side + 1))
            crop = torch.from_numpy(np.ascontiguousarray(photo[top:top + side, left:left + side]))
            image = torch.nn.functional.interpolate(crop.permute(2, 0, 1)[None].float(),
                                                    size=(size, size), mode="area")[0]
            self.items.append(image.round().clamp(0, 255).to(torch.uint8))
        rows = 1.0 / torch.linspace(1.0 / 6.0, 1.0 / 1.5, size)[:, None]
        self.depth = rows.expand(1, size, size).clone() if plane_depth else None

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = {"image": self.items[index]}
        if self.depth is not None:
            item["depth"] = self.depth
        return item


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=32)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--variants", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5,
                        help="per-image timings: the contenders take turns this many times "
                             "(medians reported)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"
                                             / "bench_relight.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    try:
        get_depth_estimator(DEFAULT_DEPTH_ESTIMATOR)
        plane = False
    except EstimatorNotAvailableError:
        plane = True
    photos = Photos(args.n, args.size, plane)
    transform = pa.PhysicsRelight(severity=3, seed=0)
    report: dict[str, object] = {
        "what": f"{args.n} photo crops at {args.size}x{args.size}, {args.variants} variants, "
                f"{args.workers} DataLoader workers, {args.threads} torch threads; per-image "
                f"times: medians of {args.rounds} interleaved rounds, each drawing contender's "
                f"turn starting from seed 0",
        "depth": "synthetic plane (default estimator unavailable)" if plane
                 else transform.estimator_identity(),
        "machine": {"platform": platform.platform(), "torch": torch.__version__,
                    "albumentations": A.__version__, "kornia": kornia.__version__,
                    "physlit_aug": pa.__version__},
    }

    # 1. Per image, scene already estimated (what every epoch after the first costs).
    image = photos[0]["image"][None].float() / 255.0
    depth = photos.depth[None] if photos.depth is not None else None
    start = time.perf_counter()
    scene = transform.estimate_scene(image, depth)
    report["estimate seconds per image"] = time.perf_counter() - start
    base = fit_lighting(image, scene)
    generator = torch.Generator().manual_seed(0)

    def relight_cached() -> torch.Tensor:
        params = sample_relight_params(scene, 3, generator)
        return transform.transform(image, scene, params, base=base)

    # The screen-space shadow trace alone (part of the calls above when a lamp or sun is on).
    geometry = shadow_geometry(scene)
    sun = torch.tensor([0.3, -0.8, -0.52]).view(1, 3, 1, 1)
    sun = sun / sun.norm(dim=1, keepdim=True)

    def trace_sun(trace: Callable[..., torch.Tensor] = screen_space_visibility) -> torch.Tensor:
        return trace(geometry.points, geometry.depth, geometry.K, sun, geometry.extent,
                     steps=SHADOW_STEPS)

    compiled_trace = _compiled_trace()  # the function compiled=True traces with, shared

    array = (image[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    pixels = photos[0]["image"]
    # The least a relight with a cached scene does per call, with this library's own encoding:
    # the cached linear image times one gain per pixel, encoded, to uint8 (no geometry, no draw,
    # no input conversion).
    gain = 0.5 + torch.rand(1, args.size, args.size, generator=torch.Generator().manual_seed(0))
    cached_linear = srgb_to_linear(pixels.float() / 255.0)

    def cached_floor() -> torch.Tensor:
        encoded = linear_to_srgb_clipped(cached_linear * gain)
        return encoded.mul_(255.0).round_().to(torch.uint8)
    # compiled=True: the first calls compile (each light combination they meet, once).
    compiled = pa.PhysicsRelight(severity=3, seed=0, compiled=True)
    start = time.perf_counter()
    for _ in range(12):
        compiled(pixels, scene=scene)
    report["compiled=True: first 12 calls, seconds (compiling)"] = time.perf_counter() - start
    # A batch of 16 per call (a GPU-style batch; one photo, so every sample shades the same):
    # what the per-image cost is once the per-call work is shared.
    batch16 = pixels[None].expand(16, -1, -1, -1).contiguous()
    scene16 = scene.select(torch.zeros(16, dtype=torch.long))
    user_call = "PhysicsRelight(uint8 image, scene=scene) (the call users make)"
    compiled_call = "PhysicsRelight(uint8 image, scene=scene), compiled=True"
    batch_call = "PhysicsRelight(uint8 batch of 16, scene=scene), per image"
    cached_call = "PhysicsRelight, cached scene (draw + fit-free relight + shadows)"
    # Each turn of a drawing contender starts from seed 0: the same draws (which lights are on
    # decides most of a call's cost) in every turn and for every contender.
    resets = {cached_call: lambda: generator.manual_seed(0),
              user_call: lambda: transform.generator.manual_seed(0),
              compiled_call: lambda: compiled.generator.manual_seed(0),
              batch_call: lambda: transform.generator.manual_seed(0)}
    timings = interleaved_ms({
        cached_call: (relight_cached, 1),
        user_call: (lambda: transform(pixels, scene=scene), 1),
        compiled_call: (lambda: compiled(pixels, scene=scene), 1),
        batch_call: (lambda: transform(batch16, scene=scene16), 16),
        f"shadow trace, one sun, {SHADOW_STEPS} steps at the shadow resolution "
        f"({geometry.depth.shape[-1]}x{geometry.depth.shape[-2]})": (trace_sun, 1),
        "the same trace, compiled (what compiled=True runs)": (
            lambda: trace_sun(compiled_trace), 1),
        "floor: cached linear image x one gain per pixel, encoded to uint8": (cached_floor, 1),
        "A.Illumination": (lambda: A.Illumination(p=1.0)(image=array), 1),
        "A.RandomShadow": (lambda: A.RandomShadow(p=1.0)(image=array), 1),
        "A.PlanckianJitter": (lambda: A.PlanckianJitter(p=1.0)(image=array), 1),
        "kornia RandomLinearIllumination": (
            lambda: KA.RandomLinearIllumination(p=1.0)(image), 1),
    }, args.rounds, resets)
    report["per image ms"] = timings

    # 2. DataLoader throughput, cache cold (estimation) then warm (shading only).
    with tempfile.TemporaryDirectory() as cache_dir:
        dataset = pa.RelitDataset(photos, transform=transform, num_variants=args.variants,
                                  cache_dir=cache_dir, depth_key="depth" if plane else None)
        loader = torch.utils.data.DataLoader(dataset, batch_size=4, num_workers=args.workers,
                                             collate_fn=pa.RelitDataset.collate)
        throughput = {}
        for name in ("cold cache", "warm cache"):
            start = time.perf_counter()
            count = sum(batch["image"].shape[0] for batch in loader)
            elapsed = time.perf_counter() - start
            throughput[name] = {"images per second": count / elapsed,
                                "relit variants per second": count * args.variants / elapsed}
        report["dataloader"] = throughput
        # 3. One warm RelitDataset item in this process (the workers filled the cache): cache
        # read, context, variants.
        start = time.perf_counter()
        for index in range(len(dataset)):
            dataset[index]
        report["RelitDataset item ms, warm cache, one process"] = (
            (time.perf_counter() - start) / len(dataset) * 1e3)
    report["peak rss MB"] = {
        "main process": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "largest worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }
    print(json.dumps(report, indent=2))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
