"""Per-image time of cached physical relighting vs albumentations / kornia lighting transforms.

All contenders run in one process, on the same 256x256 images, with 1 and 2 threads:

* ``physlit reference``: :func:`physlit_aug.physics.shading.relight` (no caching);
* ``physlit cached``: :func:`physlit_aug.physics.cached.relight_prepared` + sRGB encoding, the
  scene's lighting-independent buffers prepared once (what every epoch after the first costs),
  on the whole batch at once and one image at a time;
* ``physlit cached compiled``: :func:`~physlit_aug.physics.cached.relight_prepared_pixelwise` (the
  same value, arranged as one loop over pixels) + sRGB encoding under ``torch.compile``, with
  float output and with 8-bit output (like the albumentations contenders); checked against
  eager here and in tests/physics/test_cached.py; compile time reported apart, it is paid once
  per process;
* ``A.Illumination``, ``A.RandomShadow``, ``A.PlanckianJitter`` on HWC uint8 arrays, one at a time;
* ``kornia RandomLinearIllumination`` on the float batch.

Our lighting is an SH environment + 2 point lights with Cook-Torrance specular (glossy scene).

Usage:
    python benchmarks/bench_shading.py [--batch 16] [--size 256] [--compile] [--rounds 5]
        [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import albumentations as A
import cv2
import kornia
import kornia.augmentation as KA
import numpy as np
import torch
from timing import interleaved_ms

import physlit_aug as pa
from physlit_aug.physics import shading
from physlit_aug.physics.cached import (
    PreparedRelight,
    prepare_relight,
    relight_prepared,
    relight_prepared_pixelwise,
)
from physlit_aug.physics.color import linear_to_srgb, linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.geometry import depth_to_normals, depth_to_points, intrinsics_from_fov

Y00 = 0.282095


def make_scene(batch: int, size: int, seed: int = 0) -> tuple[pa.SceneEstimate, torch.Tensor]:
    """A glossy, smoothly curved surface (random low-frequency depth) and its sRGB image."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch, 1, 6, 6, generator=gen)
    depth = 3.0 + torch.nn.functional.interpolate(coarse, size=(size, size), mode="bicubic",
                                                  align_corners=False)
    K = intrinsics_from_fov(60.0, size, size, batch_size=batch)
    normals = depth_to_normals(depth, K)
    albedo = 0.15 + 0.7 * torch.rand(batch, 3, size, size, generator=gen)
    scene = pa.SceneEstimate(depth=depth, normals=normals, albedo=albedo,
                             shading=torch.ones(batch, 1, size, size), K=K,
                             roughness=torch.full((batch, 1, size, size), 0.35),
                             f0=torch.full((batch, 3, size, size), 0.04))
    lighting = make_lighting(batch, seed + 1)
    image_linear = pa.render(scene, lighting)
    scale = 0.8 / float(image_linear.quantile(0.99))
    image_linear = (image_linear * scale).clamp(0, 1)
    observed = pa.SceneEstimate(depth=depth, normals=normals, albedo=albedo,
                                shading=shading.diffuse_shading(
                                    normals, lighting,
                                    depth_to_points(depth, K)) * scale,
                                K=K, roughness=scene.roughness, f0=scene.f0)
    return observed, linear_to_srgb(image_linear)


def make_lighting(batch: int, seed: int) -> pa.Lighting:
    gen = torch.Generator().manual_seed(seed)
    sh = 0.1 * torch.randn(batch, 9, 3, generator=gen)
    sh[:, 0] = 0.4 / Y00
    position = torch.stack([torch.tensor([1.5, -1.5, 1.0]), torch.tensor([-1.0, -0.5, 2.0])])
    return pa.Lighting(sh=sh, point_lights=pa.PointLights(
        position=position.expand(batch, 2, 3).contiguous(),
        intensity=torch.tensor([[4.0, 3.5, 3.0], [2.0, 2.0, 2.5]]).expand(batch, 2, 3).contiguous(),
    ))


def run(batch: int, size: int, use_compile: bool, threads: int, rounds: int = 5
        ) -> dict[str, float]:
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    scene, image = make_scene(batch, size)
    lighting = make_lighting(batch, seed=7)
    linear = srgb_to_linear(image)
    prepared = prepare_relight(linear, scene)
    # One prepared entry per image: what a dataloader cache holds, and cache-friendly (the
    # working set of one 256x256 image stays in L2; a batch of 16 does not).
    singles = [(prepare_relight(linear[i : i + 1], scene.select(i)), _one(lighting, i))
               for i in range(batch)]
    arrays = [(img.permute(1, 2, 0).numpy() * 255).astype(np.uint8) for img in image]
    results: dict[str, float] = {}

    def encode(prep: PreparedRelight, light: pa.Lighting) -> torch.Tensor:
        return linear_to_srgb_clipped(relight_prepared(prep, light))

    def encode_pixelwise(prep: PreparedRelight, light: pa.Lighting) -> torch.Tensor:
        return linear_to_srgb_clipped(relight_prepared_pixelwise(prep, light))

    def encode_uint8(prep: PreparedRelight, light: pa.Lighting) -> torch.Tensor:
        return (encode_pixelwise(prep, light) * 255.0 + 0.5).to(torch.uint8)

    with torch.inference_mode():
        contenders: dict[str, tuple[Callable[[], object], int]] = {
            "physlit reference (batch)": (lambda: shading.relight(image, lighting, scene), batch),
            "physlit cached (batch)": (lambda: encode(prepared, lighting), batch),
            "physlit cached (per image)": (
                lambda: [encode(p, light) for p, light in singles], batch),
        }
        if use_compile:
            compiled = torch.compile(encode_pixelwise)
            start = time.perf_counter()
            compiled(*singles[0])
            results["torch.compile seconds (once)"] = time.perf_counter() - start
            torch.testing.assert_close(compiled(*singles[1]), encode(*singles[1]), atol=1e-5,
                                       rtol=1e-5)
            compiled8 = torch.compile(encode_uint8)
            compiled8(*singles[0])
            assert (compiled8(*singles[1]).int() - encode_uint8(*singles[1]).int()).abs().max() <= 1
            contenders["physlit cached compiled (per image)"] = (
                lambda: [compiled(p, light) for p, light in singles], batch)
            contenders["physlit cached compiled uint8 (per image)"] = (
                lambda: [compiled8(p, light) for p, light in singles], batch)
        for name, transform in (("A.Illumination", A.Illumination(p=1.0)),
                                ("A.RandomShadow", A.RandomShadow(p=1.0)),
                                ("A.PlanckianJitter", A.PlanckianJitter(p=1.0))):
            contenders[name] = (lambda t=transform: [t(image=a)["image"] for a in arrays], batch)
        linear_illumination = KA.RandomLinearIllumination(p=1.0)
        contenders["kornia RandomLinearIllumination (batch)"] = (
            lambda: linear_illumination(image), batch)
        results.update(interleaved_ms(contenders, rounds))
    # Like for like: 8-bit images out, as A.Illumination returns them.
    best = ("physlit cached compiled uint8 (per image)" if use_compile
            else "physlit cached (per image)")
    results["best physlit / A.Illumination"] = results[best] / results["A.Illumination"]
    return results


def _one(lighting: pa.Lighting, i: int) -> pa.Lighting:
    assert lighting.point_lights is not None
    return pa.Lighting(sh=lighting.sh[i : i + 1], point_lights=pa.PointLights(
        position=lighting.point_lights.position[i : i + 1],
        intensity=lighting.point_lights.intensity[i : i + 1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--rounds", type=int, default=5,
                        help="the contenders take turns this many times; medians reported")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"
                                             / "bench_shading.json"))
    args = parser.parse_args()
    report = {
        "what": f"per-image milliseconds at {args.size}x{args.size}, batch {args.batch}, median "
            f"of {args.rounds} interleaved rounds",
        "lighting": "SH order 2 + 2 point lights, Cook-Torrance specular (roughness 0.35)",
        "machine": {"cpu_count": torch.get_num_threads(), "platform": platform.platform(),
                    "torch": torch.__version__, "albumentations": A.__version__,
                    "kornia": kornia.__version__, "physlit_aug": pa.__version__},
        "threads": {},
    }
    for threads in (1, 2):
        report["threads"][str(threads)] = run(args.batch, args.size, args.compile, threads,
                                                  args.rounds)
        print(f"threads={threads}")
        for name, value in report["threads"][str(threads)].items():
            print(f"  {name:36s} {value:9.3f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
