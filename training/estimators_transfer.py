"""Estimator metrics on images our renderer did not make: path-traced scenes and a real photo.

    python -m training.eval_estimators --no-rooms --mitsuba runs/mitsuba/eval --rgbd \\
        [--assets DIR] [--out DIR]

* **Path-traced scenes** (Mitsuba 3, ``training/render_mitsuba.py --split eval``: seeds from
  :data:`~physlit_aug.scenes.mitsuba.EVAL_SEED_OFFSET`, photo textures of the eval split, never
  in a training shard). Only pixels with a surface (``mask``: no sky) count: normals median
  angular error and share within 11.25 deg (pixels pooled over the scenes, like the in-domain
  table), depth AbsRel after each image's least-squares scale and shift, albedo si-MSE. The
  depth net is run twice: told the default 60-degree field of view (what a user without the
  camera's intrinsics gets) and told each scene's true field of view. Baselines: flat
  ``(0, 0, -1)`` normals and the best constant depth.
* **A real RGB-D photograph**: ``skimage.data.stereo_motorcycle`` (Middlebury 2014, Scharstein
  et al. GCPR 2014; ground-truth disparity of the left view, its calibration in the skimage
  docstring: ``Z = f B / (d + doffs)``). AbsRel of the bundled depth after the least-squares
  scale and shift on the pixels with ground truth, against the best plane fitted to the true
  depth itself: the better of depth affine in the pixel coordinates and inverse depth affine in
  them (the exact form of a 3D plane seen by a pinhole camera), each fitted by least squares.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from physlit_aug.physics.color import linear_to_srgb
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG
from training.eval_estimators import EPS, angular_error_deg

MOTORCYCLE_FOCAL_PX = 994.978
MOTORCYCLE_BASELINE_MM = 193.001
MOTORCYCLE_DOFFS_PX = 31.086
"""Calibration of the down-sampled ``stereo_motorcycle`` pair (skimage's docstring)."""
MIN_DEPTH = 1e-3

DepthFactory = Callable[[float], Any]
"""``fov_deg -> depth estimator`` (a callable ``image -> DepthPrediction``)."""


# --- metrics with a validity mask ----------------------------------------------------------------


def masked_aligned_absrel(predicted: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Per-image AbsRel ``mean |s p + t - d| / d`` over ``mask`` after the least-squares scale
    and shift on the same pixels, ``(B,)`` (NaN for an image without valid pixels).

    Example:
        >>> d = torch.rand(1, 1, 4, 4) + 1
        >>> m = torch.ones_like(d, dtype=torch.bool); m[..., 0, 0] = False
        >>> p = 2 * d + 1; p[..., 0, 0] = 100.0  # a wrong pixel outside the mask
        >>> bool(masked_aligned_absrel(p, d, m)[0] < 1e-5)
        True
    """
    out = []
    for p, t, m in zip(predicted.double(), target.double(), mask.bool(), strict=True):
        keep = m.expand_as(p).flatten() & (t.flatten() > MIN_DEPTH)
        if int(keep.sum()) < 2:
            out.append(torch.tensor(float("nan"), dtype=torch.float64))
            continue
        pv, tv = p.flatten()[keep], t.flatten()[keep]
        design = torch.stack([pv, torch.ones_like(pv)], dim=1)
        solution = torch.linalg.lstsq(design, tv[:, None]).solution
        out.append(((design @ solution)[:, 0] - tv).abs().div(tv).mean())
    return torch.stack(out).float()


def masked_constant_absrel(target: Tensor, mask: Tensor) -> Tensor:
    """Per-image AbsRel of the least-squares constant (the mean) over ``mask``: no information."""
    return masked_aligned_absrel(torch.ones_like(target), target, mask)


def masked_si_mse(predicted: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Per-image scale-invariant MSE over the pixels of ``mask`` (all channels), ``(B,)``."""
    weight = mask.to(predicted.dtype).expand_as(predicted)
    p, t, w = (x.flatten(1).double() for x in (predicted, target, weight))
    scale = (w * p * t).sum(1, keepdim=True) / (w * p * p).sum(1, keepdim=True).clamp_min(EPS)
    return ((w * (scale * p - t).square()).sum(1) / w.sum(1).clamp_min(1.0)).float()


def normal_metrics(predicted: Tensor, target: Tensor, mask: Tensor) -> dict[str, float]:
    """Median / mean angle and shares within 11.25 and 30 deg over the pooled valid pixels."""
    angles = angular_error_deg(predicted.float(), target.float())[mask[:, 0].bool()]
    return {"normals_median_deg": float(angles.median()),
            "normals_mean_deg": float(angles.mean()),
            "normals_within_11_25": float((angles < 11.25).float().mean()),
            "normals_within_30": float((angles < 30.0).float().mean())}


# --- path-traced scenes --------------------------------------------------------------------------


def load_mitsuba_eval(folder: str | Path) -> dict[str, Tensor]:
    """The scenes of an eval shard folder: ``image`` sRGB ``(N,3,H,W)`` (the shard's exposed
    linear image, clipped to [0, 1]), ``depth``, ``normals``, ``albedo`` (clipped to [0, 1]),
    ``mask``, ``fov_deg``, ``kind``, ``seed``.

    Raises:
        FileNotFoundError: no shard in ``folder``.
        ValueError: a scene's seed is below the eval offset (a training scene).
    """
    from physlit_aug.scenes.mitsuba import EVAL_SEED_OFFSET, read_shards

    shards = read_shards(folder)
    seeds = shards["seed"]
    if bool((seeds < EVAL_SEED_OFFSET).any()):
        first = int(seeds[seeds < EVAL_SEED_OFFSET][0])
        raise ValueError(f"{folder}: scene seed {first} is a training seed (eval seeds start at "
                         f"{EVAL_SEED_OFFSET}); pass the eval split")
    depth = torch.nan_to_num(shards["depth"].float(), nan=0.0, posinf=0.0)
    normals = torch.nan_to_num(shards["normals"].float(), nan=0.0)
    mask = shards["mask"].bool() & (depth > MIN_DEPTH) & (normals.norm(dim=1, keepdim=True) > 0.5)
    image = torch.nan_to_num(shards["image"].float(), nan=0.0, posinf=1.0)
    return {"image": linear_to_srgb(image.clamp(0.0, 1.0)), "depth": depth.clamp_min(MIN_DEPTH),
            "normals": torch.nn.functional.normalize(normals, dim=1),
            "albedo": shards["albedo"].float().clamp(0.0, 1.0), "mask": mask,
            "fov_deg": shards["fov_deg"].float(), "kind": shards["kind"], "seed": seeds}


def _predict(estimator: Any, image: Tensor) -> tuple[Tensor, Tensor]:
    prediction = estimator(image)
    assert prediction.normals is not None, "the evaluation needs predicted normals"
    return prediction.depth, prediction.normals


def mitsuba_metrics(make_depth: DepthFactory, decomposer: Any,
                    data: dict[str, Tensor]) -> dict[str, Any]:
    """Metrics on path-traced scenes (:func:`load_mitsuba_eval`): rows ``assumed_fov`` (the
    depth net told :data:`DEFAULT_FOV_DEG`), ``true_fov`` and the two baselines, and the normals
    median per scene kind (assumed field of view)."""
    from physlit_aug.scenes.mitsuba import KINDS

    image, mask = data["image"], data["mask"]
    default = make_depth(DEFAULT_FOV_DEG)
    depth, normals = _predict(default, image)
    albedo, _ = decomposer(image, normals)
    rows: dict[str, dict[str, float]] = {}
    rows["assumed_fov"] = {
        **normal_metrics(normals, data["normals"], mask),
        "depth_absrel_aligned": float(masked_aligned_absrel(depth, data["depth"], mask).nanmean()),
        "albedo_si_mse": float(masked_si_mse(albedo, data["albedo"], mask).mean())}
    true_parts = [_predict(make_depth(float(fov)), image[i:i + 1])
                  for i, fov in enumerate(data["fov_deg"].tolist())]
    true_depth = torch.cat([d for d, _ in true_parts])
    true_normals = torch.cat([n for _, n in true_parts])
    rows["true_fov"] = {
        **normal_metrics(true_normals, data["normals"], mask),
        "depth_absrel_aligned": float(masked_aligned_absrel(true_depth, data["depth"],
                                                            mask).nanmean())}
    flat = torch.zeros_like(normals)
    flat[:, 2] = -1.0
    rows["flat normals, constant depth"] = {
        **normal_metrics(flat, data["normals"], mask),
        "depth_absrel_aligned": float(masked_constant_absrel(data["depth"], mask).nanmean())}
    per_kind = {}
    for index, kind in enumerate(KINDS):
        chosen = data["kind"] == index
        if bool(chosen.any()):
            per_kind[kind] = {"scenes": int(chosen.sum()), **{
                k: v for k, v in normal_metrics(normals[chosen], data["normals"][chosen],
                                                mask[chosen]).items()
                if k in ("normals_median_deg", "normals_within_11_25")},
                "depth_absrel_aligned": float(masked_aligned_absrel(
                    depth[chosen], data["depth"][chosen], mask[chosen]).nanmean())}
    return {"rows": rows, "per_kind": per_kind, "scenes": int(image.shape[0]),
            "size": list(image.shape[-2:]),
            "seeds": [int(data["seed"].min()), int(data["seed"].max())]}


# --- a real RGB-D photograph ---------------------------------------------------------------------


def motorcycle_rgbd() -> tuple[Tensor, Tensor, Tensor, float]:
    """``stereo_motorcycle``'s left view: sRGB ``(1,3,H,W)``, depth in mm ``(1,1,H,W)`` from the
    ground-truth disparity, the mask of pixels with ground truth, and the horizontal field of
    view (degrees) of its calibration."""
    import skimage.data

    left, _, disparity = skimage.data.stereo_motorcycle()
    image = torch.from_numpy(left[..., :3].copy()).permute(2, 0, 1)[None].float() / 255.0
    d = torch.from_numpy(disparity.astype("float32"))[None, None]
    valid = torch.isfinite(d) & (d + MOTORCYCLE_DOFFS_PX > 0)
    depth = MOTORCYCLE_FOCAL_PX * MOTORCYCLE_BASELINE_MM / (d + MOTORCYCLE_DOFFS_PX)
    depth = torch.where(valid, depth, torch.ones_like(depth))
    width = image.shape[-1]
    fov = math.degrees(2.0 * math.atan(0.5 * width / MOTORCYCLE_FOCAL_PX))
    return image, depth, valid, fov


def best_plane_absrel(depth: Tensor, mask: Tensor) -> dict[str, float]:
    """AbsRel of the least-squares planes fitted to the true depth over ``mask``: ``depth_affine``
    (``d = a u + b v + c``), ``inverse_affine`` (``1/d = a u + b v + c``: a 3D plane under a
    pinhole camera) and ``best`` (the smaller).

    Example:
        >>> v, u = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
        >>> plane = (1.0 / (0.2 + 0.01 * u + 0.02 * v))[None, None]
        >>> bool(best_plane_absrel(plane, torch.ones_like(plane, dtype=torch.bool))["best"] < 1e-6)
        True
    """
    height, width = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    keep = mask[0, 0].bool()
    t = depth[0, 0].double()[keep]
    design = torch.stack([u[keep] / width, v[keep] / height, torch.ones_like(t)], dim=1)
    out = {}
    for name, target in (("depth_affine", t), ("inverse_affine", 1.0 / t)):
        fit = design @ torch.linalg.lstsq(design, target[:, None]).solution[:, 0]
        plane = fit if name == "depth_affine" else 1.0 / fit.clamp_min(EPS)
        out[name] = float(((plane - t).abs() / t).mean())
    out["best"] = min(out["depth_affine"], out["inverse_affine"])
    return out


def rgbd_check(make_depth: DepthFactory) -> dict[str, Any]:
    """The bundled depth on ``stereo_motorcycle`` (told the default and the true field of view)
    against the best plane fitted to the true depth and the best constant."""
    image, depth, valid, fov = motorcycle_rgbd()
    results: dict[str, Any] = {"photo": "skimage.data.stereo_motorcycle (Middlebury 2014)",
                               "size": list(image.shape[-2:]),
                               "valid_fraction": float(valid.float().mean()),
                               "true_fov_deg": fov}
    for label, fov_deg in (("ours_assumed_fov", DEFAULT_FOV_DEG), ("ours_true_fov", fov)):
        predicted, _ = _predict(make_depth(fov_deg), image)
        results[label] = float(masked_aligned_absrel(predicted, depth, valid)[0])
    results["plane"] = best_plane_absrel(depth, valid)
    results["constant"] = float(masked_constant_absrel(depth, valid)[0])
    return results


# --- the report ----------------------------------------------------------------------------------


def _fmt(value: object, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def transfer_markdown(results: dict[str, Any]) -> str:
    """Tables for the results file: path-traced scenes (rows, per kind) and the RGB-D check."""
    lines: list[str] = []
    mitsuba = results.get("mitsuba")
    if mitsuba is not None:
        lines += [f"Path-traced scenes (Mitsuba 3, eval split, {mitsuba['scenes']} scenes, "
                  f"seeds {mitsuba['seeds'][0]}..{mitsuba['seeds'][1]}, "
                  f"{mitsuba['size'][0]}x{mitsuba['size'][1]}, surface pixels only):", "",
                  "| estimate | normals median (deg) | within 11.25 deg | depth AbsRel (aligned) "
                  "| albedo si-MSE |", "|---|---|---|---|---|"]
        for label, m in mitsuba["rows"].items():
            lines.append(f"| {label} | {_fmt(m.get('normals_median_deg'), '.1f')} | "
                         f"{_fmt(m.get('normals_within_11_25'), '.3f')} | "
                         f"{_fmt(m.get('depth_absrel_aligned'), '.3f')} | "
                         f"{_fmt(m.get('albedo_si_mse'), '.4f')} |")
        lines += ["", "| kind (assumed fov) | scenes | normals median (deg) | within 11.25 deg | "
                  "depth AbsRel |", "|---|---|---|---|---|"]
        for kind, m in mitsuba["per_kind"].items():
            lines.append(f"| {kind} | {m['scenes']} | {m['normals_median_deg']:.1f} | "
                         f"{m['normals_within_11_25']:.3f} | {m['depth_absrel_aligned']:.3f} |")
        lines.append("")
    rgbd = results.get("rgbd")
    if rgbd is not None:
        plane = rgbd["plane"]
        lines += [f"Real RGB-D photo: {rgbd['photo']}, {rgbd['size'][0]}x{rgbd['size'][1]}, "
                  f"{100 * rgbd['valid_fraction']:.0f}% of pixels with ground truth, depth "
                  "AbsRel after the least-squares scale and shift:", "",
                  "| depth | AbsRel |", "|---|---|",
                  f"| ours, told the default {DEFAULT_FOV_DEG:.0f}-deg field of view | "
                  f"{rgbd['ours_assumed_fov']:.3f} |",
                  f"| ours, told the true {rgbd['true_fov_deg']:.1f}-deg field of view | "
                  f"{rgbd['ours_true_fov']:.3f} |",
                  f"| best plane fitted to the true depth (depth affine / inverse depth affine "
                  f"in pixels) | {plane['best']:.3f} ({plane['depth_affine']:.3f} / "
                  f"{plane['inverse_affine']:.3f}) |",
                  f"| best constant | {rgbd['constant']:.3f} |", ""]
    return "\n".join(lines)


__all__ = ["best_plane_absrel", "load_mitsuba_eval", "masked_aligned_absrel",
           "masked_constant_absrel", "masked_si_mse", "mitsuba_metrics", "motorcycle_rgbd",
           "normal_metrics", "rgbd_check", "transfer_markdown"]
