"""Physical relighting inside an albumentations pipeline, with boxes, a mask, depth and replay.

    python examples/albumentations_pipeline.py [--size 96] [--variants 3] [--out grid.png]

Each sample (a scikit-image photo, a foreground mask and a labelled box) goes through a random
crop and flip and ``PhysicsRelight``. ``A.Compose(seed=...)`` makes the run repeatable, masks and
boxes are exactly what the pipeline without relighting gives, and ``A.ReplayCompose`` replays a
recorded relighting bit for bit.
"""

from __future__ import annotations

import argparse

import albumentations as A
import numpy as np
from PIL import Image
from skimage import data

from physlit_aug.adapters.albumentations import PhysicsRelight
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


def synthetic_depth(height: int, width: int) -> np.ndarray:
    """A floor-like plane, 6 units away at the top row and 1.5 at the bottom (a plane's inverse
    depth is affine in the pixel coordinates)."""
    rows = 1.0 / np.linspace(1.0 / 6.0, 1.0 / 1.5, height, dtype=np.float32)[:, None]
    return np.ascontiguousarray(np.broadcast_to(rows, (height, width)))


def make_sample(image: np.ndarray, side: int, with_depth: bool) -> dict[str, object]:
    image = np.asarray(Image.fromarray(image).resize((side, side), Image.Resampling.LANCZOS))
    sample: dict[str, object] = {
        "image": image,
        "mask": (image.mean(axis=2) > 100).astype(np.uint8),  # a stand-in segmentation
        "bboxes": np.array([[side * 0.2, side * 0.1, side * 0.7, side * 0.9]]),
        "labels": [1],
    }
    if with_depth:
        sample["depth"] = synthetic_depth(side, side)
    return sample


def build(transforms: list[object], seed: int, with_depth: bool,
          replay: bool = False) -> A.Compose:
    # Crops and flips move a 'mask' target without resampling it. Resampling transforms
    # (RandomResizedCrop, Rotate, Affine) resize masks with nearest interpolation, which turns
    # smooth depth into terraces; prefer crops from larger images for the depth target.
    kwargs: dict[str, object] = {
        "bbox_params": A.BboxParams(format="pascal_voc", label_fields=["labels"]),
        "additional_targets": {"depth": "mask"} if with_depth else None,
    }
    if replay:
        pipeline = A.ReplayCompose(transforms, **kwargs)
        pipeline.set_random_seed(seed)
        return pipeline
    return A.Compose(transforms, seed=seed, **kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=96, help="output side in pixels (>= 16)")
    parser.add_argument("--variants", type=int, default=3, help="relit variants per image")
    parser.add_argument("--severity", type=int, default=3, help="1..5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="save a grid (original | variants) here")
    args = parser.parse_args()

    with_depth = not default_depth_available()
    # Fewer Retinex iterations than the default keep this example quick on a CPU.
    relight = PhysicsRelight(severity=args.severity, p=1.0,
                             intrinsics=RetinexDecomposer(iterations=15, levels=2))
    def geometry() -> list[object]:  # fresh objects per pipeline: each has its own generator
        return [A.RandomCrop(args.size, args.size), A.HorizontalFlip(p=0.5)]

    with_relight = build([*geometry(), relight], args.seed, with_depth)
    without = build(geometry(), args.seed, with_depth)
    rows = []
    for name in ("astronaut", "coffee"):
        sample = make_sample(getattr(data, name)(), int(args.size * 1.5), with_depth)
        row = [np.asarray(Image.fromarray(sample["image"]).resize((args.size, args.size)))]
        for variant in range(args.variants):
            out, reference = with_relight(**sample), without(**sample)
            assert np.array_equal(out["mask"], reference["mask"])
            assert np.array_equal(out["bboxes"], reference["bboxes"])
            params = relight.params["relight_params"]
            change = np.abs(out["image"].astype(float) - reference["image"]).mean() / 255
            print(f"{name} variant {variant}: azimuth {params['azimuth_deg'][0]:+6.1f} deg, "
                  f"exposure {params['stops'][0]:+.2f} stops, colour "
                  f"{params['mired_shift'][0]:+5.0f} mired, lamp {params['lamp_on'][0]}, "
                  f"sun {params['sun_on'][0]}; mean |change| {change:.3f}; mask and boxes "
                  "identical to the pipeline without relighting")
            row.append(out["image"])
        rows.append(np.concatenate(row, axis=1))

    recorder = build([*geometry(), relight], args.seed + 1, with_depth, replay=True)
    recorded = recorder(**sample)
    replayed = A.ReplayCompose.replay(recorded["replay"], **sample)
    assert np.array_equal(replayed["image"], recorded["image"])
    print("ReplayCompose: the replayed image equals the recorded one bit for bit")
    if args.out:
        Image.fromarray(np.concatenate(rows, axis=0)).save(args.out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
