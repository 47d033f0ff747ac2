"""PhysicsRelight at training scale: images/s for batches on a device, a different image every
call, side by side with kornia's and albumentations' lighting transforms in the same run.

Usage:
    python benchmarks/bench_relight.py [--device cpu|cuda] [--batch 1 16] [--size 224 256]
        [--threads 1] [--rounds 3] [--pool 8] [--compile-calls 1000] [--no-compiled]
        [--dataloader] [--out benchmarks/results/bench_relight_<device>.json]

Per (size, batch) it times, taking turns over ``--rounds`` rounds (medians reported):

* ``PhysicsRelight(batch, scene=scene)`` with cached scenes, eager and ``compiled=True``: each
  call gets another batch of photos and their scenes (``--pool`` photos cycled through
  ``CALL_BATCHES`` prebuilt batches), so nothing prepared for one call serves the next, as in a
  real DataLoader (the "call users make");
* ``PhysicsRelight(batch)`` with estimation on the fly (the default estimators, batched);
* kornia's ColorJiggle, RandomLinearIllumination and RandomPlanckianJitter on the same device
  and batch, albumentations' Illumination / RandomShadow / PlanckianJitter per image (CPU);
* the device's memory-bandwidth floor: reading and writing the float32 batch once.

``--compile-calls N`` adds a run of N compiled calls on random crops (sizes 64..256 a side,
batch sizes from ``--compile-batches``, every draw) and reports how many graphs torch compiled
(``torch._dynamo``'s counters); with ``--compile-only`` nothing else runs, so the count is the
whole process's. ``--dataloader`` adds DataLoader throughput with ``--workers`` workers against an
albumentations pipeline. Images are crops of the scikit-image photos.
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import statistics
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import albumentations as A
import kornia
import kornia.augmentation as KA
import numpy as np
import torch
from skimage import data

import physlit_aug as pa
from physlit_aug.physics.scene import SceneEstimate

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
          "retina", "colorwheel")
CALL_BATCHES = 4
"""Distinct prebuilt batches each contender cycles through (consecutive calls always differ)."""


def photo_crops(count: int, size: int, seed: int = 0) -> torch.Tensor:
    """``count`` square uint8 crops ``(count,3,size,size)`` of the scikit-image photos."""
    rng = np.random.default_rng(seed)
    crops = []
    for index in range(count):
        photo = getattr(data, PHOTOS[index % len(PHOTOS)])()
        if photo.ndim == 2:
            photo = np.stack([photo] * 3, axis=-1)
        photo = photo[..., :3]
        side = min(photo.shape[:2])
        top = int(rng.integers(0, photo.shape[0] - side + 1))
        left = int(rng.integers(0, photo.shape[1] - side + 1))
        crop = torch.from_numpy(np.ascontiguousarray(photo[top:top + side, left:left + side]))
        image = torch.nn.functional.interpolate(crop.permute(2, 0, 1)[None].float(),
                                                size=(size, size), mode="area")[0]
        crops.append(image.round().clamp(0, 255).to(torch.uint8))
    return torch.stack(crops)


def crop_scene(scene: SceneEstimate, top: int, left: int, height: int, width: int
               ) -> SceneEstimate:
    """The scene of a crop: every map cropped, the principal point moved."""
    maps = {name: value[..., top:top + height, left:left + width].contiguous()
            for name, value in scene.tensors().items() if name != "K"}
    K = scene.K.clone()
    K[:, 0, 2] -= left
    K[:, 1, 2] -= top
    return SceneEstimate(**maps, K=K)


def rate(fn: Callable[[], object], images: int, sync: Callable[[], None],
         min_seconds: float) -> float:
    """Images per second of ``fn`` (handling ``images`` images), over >= ``min_seconds`` and
    >= 3 calls after one warm-up call."""
    fn()
    sync()
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        sync()
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds and calls >= 3:
            return images * calls / elapsed


def per_image(transform: Callable[..., object], arrays: list[np.ndarray]) -> list[object]:
    """An albumentations transform over a batch, one image at a time (as it works)."""
    return [transform(image=array) for array in arrays]


def cycling(calls: list[Callable[[], object]]) -> Callable[[], object]:
    """One callable that runs the next of ``calls`` each time (a different batch each call)."""
    state = {"next": 0}

    def run() -> object:
        index = state["next"]
        state["next"] = (index + 1) % len(calls)
        return calls[index]()

    return run


def compile_run(calls: int, photos: torch.Tensor, scenes: SceneEstimate, device: torch.device,
                batches: list[int], seed: int = 0) -> dict[str, object]:
    """``calls`` compiled calls on random crops (sizes 64..full, batch sizes drawn from
    ``batches``); graphs compiled."""
    from torch._dynamo.utils import counters

    rng = random.Random(seed)
    transform = pa.PhysicsRelight(severity=3, seed=seed, compiled=True)
    graphs_before = counters["stats"]["unique_graphs"]
    full = photos.shape[-1]
    shapes = set()
    start = time.perf_counter()
    first_call = None
    for index in range(calls):
        batch = rng.choice(batches)
        height, width = rng.randint(64, full), rng.randint(64, full)
        top, left = rng.randint(0, full - height), rng.randint(0, full - width)
        chosen = torch.tensor([rng.randrange(photos.shape[0]) for _ in range(batch)])
        image = photos[chosen, :, top:top + height, left:left + width].to(device)
        scene = crop_scene(scenes.select(chosen.to(scenes.device)), top, left, height, width)
        transform(image, scene=scene)
        shapes.add((batch, height, width))
        if index == 0:
            first_call = time.perf_counter() - start
    return {"calls": calls, "batch sizes": batches,
            "distinct (batch, height, width)": len(shapes),
            "graphs compiled during these calls": counters["stats"]["unique_graphs"]
            - graphs_before,
            "graphs compiled in the process (whole benchmark)": counters["stats"][
                "unique_graphs"],
            "first call seconds (compiling)": first_call,
            "total seconds": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--batch", type=int, nargs="+", default=None,
                        help="batch sizes (default: 1 16 on cpu, 1 16 64 256 on cuda)")
    parser.add_argument("--size", type=int, nargs="+", default=[224, 256])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--pool", type=int, default=8, help="distinct photos per size")
    parser.add_argument("--min-seconds", type=float, default=0.5)
    parser.add_argument("--no-compiled", action="store_true")
    parser.add_argument("--no-estimation", action="store_true")
    parser.add_argument("--compile-calls", type=int, default=0)
    parser.add_argument("--compile-batches", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--compile-only", action="store_true",
                        help="only the compile-count run (in a fresh process: every compile "
                             "it needs is counted)")
    parser.add_argument("--dataloader", action="store_true")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device here")
    batches = args.batch or ([1, 16] if device.type == "cpu" else [1, 16, 64, 256])

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    eager = pa.PhysicsRelight(severity=3, seed=0)
    compiled = None if args.no_compiled else pa.PhysicsRelight(severity=3, seed=0, compiled=True)
    on_the_fly = pa.PhysicsRelight(severity=3, seed=0)
    report: dict[str, object] = {
        "what": f"images/s, {args.device}, {args.threads} torch threads, a different batch of "
                f"photos every call ({args.pool} photos, {CALL_BATCHES} batches cycled), medians "
                f"of {args.rounds} interleaved rounds",
        "estimators": eager.estimator_identity(),
        "machine": {"platform": platform.platform(), "torch": torch.__version__,
                    "device": torch.cuda.get_device_name(device) if device.type == "cuda"
                    else platform.processor() or "cpu",
                    "albumentations": A.__version__, "kornia": kornia.__version__,
                    "physlit_aug": pa.__version__},
        "rows": [],
    }
    rows: list[dict[str, object]] = []
    for size in [] if args.compile_only else args.size:
        photos = photo_crops(args.pool, size)
        start = time.perf_counter()
        with torch.no_grad():
            scenes = eager.estimate_scene(photos.float().div(255.0).to(device))
        estimate_seconds = time.perf_counter() - start
        floats = photos.float().div(255.0)
        for batch in batches:
            picks = [torch.arange(call * batch, (call + 1) * batch) % args.pool
                     for call in range(CALL_BATCHES)]
            images = [photos[index].to(device) for index in picks]
            float_images = [floats[index].to(device) for index in picks]
            batch_scenes = [scenes.select(index.to(device)) for index in picks]
            contenders: dict[str, Callable[[], object]] = {
                "PhysicsRelight, cached scene": cycling([
                    partial(eager, x, scene=s) for x, s in zip(images, batch_scenes,
                                                               strict=True)]),
            }
            if compiled is not None:
                contenders["PhysicsRelight, cached scene, compiled=True"] = cycling([
                    partial(compiled, x, scene=s) for x, s in zip(images, batch_scenes,
                                                                  strict=True)])
            if not args.no_estimation:
                contenders["PhysicsRelight, estimation on the fly"] = cycling([
                    partial(on_the_fly, x) for x in images])
            for name, aug in (("kornia ColorJiggle", KA.ColorJiggle(0.2, 0.2, 0.2, 0.05, p=1.0)),
                              ("kornia RandomLinearIllumination",
                               KA.RandomLinearIllumination(p=1.0)),
                              ("kornia RandomPlanckianJitter", KA.RandomPlanckianJitter(p=1.0))):
                contenders[name] = cycling([partial(aug, x) for x in float_images])
            if device.type == "cpu":
                arrays = [[image.permute(1, 2, 0).numpy() for image in x] for x in images]
                for name, album in (("A.Illumination", A.Illumination(p=1.0)),
                                    ("A.RandomShadow", A.RandomShadow(p=1.0)),
                                    ("A.PlanckianJitter", A.PlanckianJitter(p=1.0))):
                    contenders[f"{name} (per image)"] = cycling([
                        partial(per_image, album, a) for a in arrays])
            out = torch.empty_like(float_images[0])
            contenders["floor: read + write the float32 batch once"] = cycling([
                partial(torch.mul, x, 1.0, out=out) for x in float_images])
            with torch.no_grad():
                for fn in contenders.values():  # warm-up (the compiled one compiles here)
                    fn()
                sync()
                if device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(device)
                measured: dict[str, list[float]] = {name: [] for name in contenders}
                for _ in range(args.rounds):
                    for name, fn in contenders.items():
                        measured[name].append(rate(fn, batch, sync, args.min_seconds))
            row: dict[str, object] = {
                "size": size, "batch": batch,
                "images/s": {name: statistics.median(v) for name, v in measured.items()},
                "estimate seconds per image (pool, batched)": estimate_seconds / args.pool,
            }
            if device.type == "cuda":
                row["peak GPU memory GB"] = torch.cuda.max_memory_allocated(device) / 1e9
            print(json.dumps(row, indent=2), flush=True)
            rows.append(row)
    report["rows"] = rows
    if args.compile_calls:
        photos = photo_crops(args.pool, max(args.size))
        with torch.no_grad():
            scenes = eager.estimate_scene(photos.float().div(255.0).to(device))
            report["compile run"] = compile_run(args.compile_calls, photos, scenes, device,
                                                args.compile_batches)
        print(json.dumps(report["compile run"], indent=2), flush=True)
    if args.dataloader:
        report["dataloader"] = dataloader_throughput(args.workers, max(args.size), args.pool)
    out_path = Path(args.out or Path(__file__).parent / "results"
                    / f"bench_relight_{device.type}.json")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out_path}")


class _Photos(torch.utils.data.Dataset):
    """uint8 ``(3,S,S)`` photo crops, as a folder of JPEGs would give them."""

    def __init__(self, photos: torch.Tensor, transform: Callable[[torch.Tensor], object]) -> None:
        self.photos, self.transform = photos, transform

    def __len__(self) -> int:
        return len(self.photos)

    def __getitem__(self, index: int) -> object:
        return self.transform(self.photos[index])


def dataloader_throughput(workers: int, size: int, count: int) -> dict[str, float]:
    """Images/s of a DataLoader whose workers relight (scenes estimated in the workers, every
    epoch) against one whose workers run an albumentations lighting pipeline."""
    photos = photo_crops(max(count, 16), size)
    relight = pa.PhysicsRelight(severity=3, seed=0)
    album = A.Compose([A.Illumination(p=1.0), A.RandomShadow(p=1.0)], seed=0)
    pipelines: dict[str, Callable[[torch.Tensor], object]] = {
        "PhysicsRelight in the workers (estimation + relight)": lambda x: relight(x),
        "albumentations Illumination + RandomShadow in the workers": lambda x: album(
            image=x.permute(1, 2, 0).numpy())["image"],
    }
    result = {}
    for name, pipeline in pipelines.items():
        loader = torch.utils.data.DataLoader(_Photos(photos, pipeline), batch_size=4,
                                             num_workers=workers, persistent_workers=workers > 0,
                                             collate_fn=lambda items: items)
        next(iter(loader))  # start the workers
        start = time.perf_counter()
        count_seen = sum(len(items) for items in loader)
        result[name] = count_seen / (time.perf_counter() - start)
    return result


if __name__ == "__main__":
    main()
