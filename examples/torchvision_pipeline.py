"""Physical relighting inside a torchvision v2 pipeline, with a mask, boxes and depth.

    python examples/torchvision_pipeline.py [--size 96] [--variants 3] [--out grid.png]

Each sample (a scikit-image photo, its foreground mask and a box) goes through random crops and
flips, then ``PhysicsRelight``: the image is relit, the mask and boxes are exactly what the same
pipeline without relighting gives, and a ``Depth`` tv_tensor (when one is used) is cropped and
flipped with the image so the relighting sees the geometry of the crop.
"""

from __future__ import annotations

import argparse

import torch
from skimage import data
from torchvision import tv_tensors
from torchvision.transforms import v2
from torchvision.utils import make_grid, save_image

from physlit_aug.adapters.torchvision import Depth, PhysicsRelight
from physlit_aug.estimators.api import DEFAULT_DEPTH_ESTIMATOR
from physlit_aug.estimators.base import EstimatorNotAvailableError, get_depth_estimator
from physlit_aug.estimators.retinex import RetinexDecomposer


def default_depth_available() -> bool:
    """Whether the default depth network can be used here; says why not when it cannot."""
    try:
        get_depth_estimator(DEFAULT_DEPTH_ESTIMATOR)
    except EstimatorNotAvailableError as error:
        print(f"The default depth estimator {DEFAULT_DEPTH_ESTIMATOR!r} is not available "
              f"({str(error).splitlines()[0][:120]}...).\nFalling back to a SYNTHETIC depth: a "
              "plane receding toward the top of the image. The pipeline mechanics are the same; "
              "the lighting follows that plane, not the photo's real geometry.\n")
        return False
    return True


def synthetic_depth(height: int, width: int) -> Depth:
    """A floor-like plane, 6 units away at the top row and 1.5 at the bottom (a plane's inverse
    depth is affine in the pixel coordinates)."""
    rows = 1.0 / torch.linspace(1.0 / 6.0, 1.0 / 1.5, height)[:, None]
    return Depth(rows.expand(height, width).clone())


def make_sample(image_hwc: object, size: int, with_depth: bool) -> dict[str, object]:
    image = tv_tensors.Image(torch.as_tensor(image_hwc).permute(2, 0, 1))
    image = v2.Resize((size, size), antialias=True)(image)
    foreground = image.float().mean(dim=0) > 100  # a stand-in segmentation
    sample: dict[str, object] = {
        "image": image,
        "mask": tv_tensors.Mask(foreground.to(torch.uint8)),
        "boxes": tv_tensors.BoundingBoxes([[size * 0.2, size * 0.1, size * 0.7, size * 0.9]],
                                          format="XYXY", canvas_size=(size, size)),
        "label": 1,
    }
    if with_depth:
        sample["depth"] = synthetic_depth(size, size)
    return sample


def build_pipeline(relight: PhysicsRelight | None, size: int) -> v2.Compose:
    steps: list[object] = [v2.RandomResizedCrop((size, size), scale=(0.6, 1.0), antialias=True),
                           v2.RandomHorizontalFlip()]
    if relight is not None:
        steps.append(relight)
    steps.append(v2.ToDtype(torch.float32, scale=True))
    return v2.Compose(steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=96, help="image side in pixels (>= 16)")
    parser.add_argument("--variants", type=int, default=3, help="relit variants per image")
    parser.add_argument("--severity", type=int, default=3, help="1..5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="save a grid (original | variants) here")
    args = parser.parse_args()

    use_estimator = default_depth_available()
    # Fewer Retinex iterations than the default keep this example quick on a CPU.
    relight = PhysicsRelight(severity=args.severity, seed=args.seed,
                             intrinsics=RetinexDecomposer(iterations=15, levels=2))
    with_relight = build_pipeline(relight, args.size)
    without = build_pipeline(None, args.size)
    rows = []
    for name in ("astronaut", "chelsea"):
        # Crops come from a twice larger image: shrinking keeps the photo sharp.
        sample = make_sample(getattr(data, name)(), 2 * args.size, with_depth=not use_estimator)
        original = v2.Resize((args.size, args.size), antialias=True)(sample["image"])
        row = [v2.ToDtype(torch.float32, scale=True)(original)]
        for variant in range(args.variants):
            torch.manual_seed(args.seed * 1000 + variant)
            out = with_relight(sample)
            torch.manual_seed(args.seed * 1000 + variant)
            reference = without(sample)
            assert torch.equal(out["mask"], reference["mask"])
            assert torch.equal(out["boxes"], reference["boxes"])
            params = relight.last_params
            assert params is not None
            change = (out["image"] - reference["image"]).abs().mean().item()
            print(f"{name} variant {variant}: azimuth {params.azimuth_deg.item():+6.1f} deg, "
                  f"exposure {params.stops.item():+.2f} stops, colour "
                  f"{params.mired_shift.item():+5.0f} mired, lamp {bool(params.lamp_on.item())}, "
                  f"sun {bool(params.sun_on.item())}; mean |change| {change:.3f}; "
                  "mask and boxes identical to the pipeline without relighting")
            row.append(out["image"])
        rows.extend(row)
    if args.out:
        save_image(make_grid(rows, nrow=args.variants + 1, padding=2), args.out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
