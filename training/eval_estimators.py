"""Evaluate scene estimators on held-out procedural rooms and on ``skimage.data`` photos.

    python -m training.eval_estimators [--rooms 48] [--size 192 256] [--out DIR]
        [--cache-dir DIR] [--depth bundled] [--intrinsics bundled] [--threads 2] [--no-retinex]
        [--assets DIR] [--mitsuba runs/mitsuba/eval] [--rgbd] [--no-rooms]

Held-out rooms (seeds :data:`EVAL_SEEDS`, never used for training or validation, lightings drawn
from a generator of their own) have exact ground truth:

* normals: median / mean angular error and the fraction within 11.25 / 22.5 / 30 degrees, against
  two baselines: Sobel-from-luminance normals (the seed's first prototype,
  :func:`physlit_aug.physics.geometry.sobel_normals`) and flat ``(0, 0, -1)`` normals;
* depth: AbsRel ``mean |d' - d| / d`` after the per-image least-squares scale and shift ``d' = s d̂ +
  t`` (baseline: a constant depth, i.e. the best affine fit of nothing);
* albedo and shading: scale-invariant MSE (per-image least-squares scale, Grosse et al. 2009)
  against the ground truth in image units (shading times exposure), baselines the Retinex
  decomposer and "albedo = image, shading = 1";
* reconstruction: RMSE of ``albedo * shading`` against the linear image on unclipped pixels;
* albedo across lightings: the scale-invariant MSE between the albedos estimated for each room
  under two independent lightings (``image`` and ``image_other``, the second from
  :data:`EVAL_OTHER_LIGHTING_SEED`): 0 for a decomposition the light does not change (baseline:
  "albedo = image").

Photos have no ground truth: the script reports reconstruction RMSE and plausibility statistics
(fraction of normals within 75 degrees of facing the viewer, mean neighbour angle of the normals
(smoothness), albedo and shading ranges) and writes a grid to look at.

Writes ``estimators_eval.json``, ``estimators_eval.md`` (a table for the README) and
``estimators_rooms.png`` / ``estimators_photos.png`` grids (columns: image, ground-truth normals,
predicted normals, Sobel normals, predicted depth, ground-truth albedo, predicted albedo, predicted
shading; photos: image, normals, depth, albedo, shading, ``albedo * shading``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.metrics import aligned_absrel, angular_error_deg, si_mse
from physlit_aug.physics.color import linear_to_srgb, luminance, srgb_to_linear
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG, intrinsics_from_fov, sobel_normals

EVAL_SEEDS = range(1_000_000, 1_000_064)
"""Held-out room seeds: never in a training pool or a validation set."""
EVAL_LIGHTING_SEED = 4242
EVAL_OTHER_LIGHTING_SEED = 4243
PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "stereo_motorcycle")
EPS = 1e-6
CLIPPED = 0.999
RENDER_CHUNK = 16
RETINEX_ROOMS = 16
"""The Retinex baseline (an optimisation, slow) runs on this many of the rooms."""


# --- metrics -------------------------------------------------------------------------------------


def constant_depth_absrel(target: Tensor) -> Tensor:
    """Per-image AbsRel of the best constant (the mean) depth: the no-information baseline.

    Example:
        >>> constant_depth_absrel(torch.tensor([1.0, 3.0]).view(1, 1, 1, 2)).tolist()
        [0.6666666865348816]
    """
    t = target.flatten(1)
    return ((t.mean(1, keepdim=True) - t).abs() / t.clamp_min(EPS)).mean(1)


def reconstruction_rmse(albedo: Tensor, shading: Tensor, image_srgb: Tensor) -> Tensor:
    """Per-image RMSE of ``albedo * shading`` against the linear image (unclipped pixels)."""
    linear = srgb_to_linear(image_srgb)
    keep = (image_srgb.amax(dim=1, keepdim=True) < CLIPPED).to(linear.dtype)
    error = (albedo * shading - linear).square() * keep
    return (error.flatten(1).sum(1) / (3 * keep.flatten(1).sum(1)).clamp_min(1.0)).sqrt()


def prediction_metrics(depth: Tensor, normals: Tensor, albedo: Tensor, shading: Tensor,
                       target: dict[str, Tensor]) -> dict[str, float]:
    """Scalar metrics of one prediction against ground truth (``target``: image, depth, normals,
    albedo, shading in image units)."""
    angles = angular_error_deg(normals.float(), target["normals"].float())
    shading_target = target["shading"]
    if shading.shape[1] == 1:
        shading_target = luminance(shading_target)
    return {
        "normals_median_deg": float(angles.median()),
        "normals_mean_deg": float(angles.mean()),
        "normals_within_11_25": float((angles < 11.25).float().mean()),
        "normals_within_30": float((angles < 30.0).float().mean()),
        "depth_absrel_aligned": float(aligned_absrel(depth, target["depth"]).mean()),
        "albedo_si_mse": float(si_mse(albedo, target["albedo"]).mean()),
        "shading_si_mse": float(si_mse(shading, shading_target).mean()),
        "reconstruction_rmse": float(reconstruction_rmse(albedo, shading,
                                                         target["image"]).mean()),
    }


# --- plausibility statistics (no ground truth) ---------------------------------------------------


def _rays(batch: int, height: int, width: int, device: torch.device) -> Tensor:
    K = intrinsics_from_fov(DEFAULT_FOV_DEG, height, width, batch_size=batch, device=device,
                            dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=torch.float32),
                          torch.arange(width, device=device, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None],
                        (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None],
                        torch.ones(batch, height, width, device=device)], dim=1)
    return rays / rays.norm(dim=1, keepdim=True)


def plausibility(normals: Tensor, albedo: Tensor, shading: Tensor,
                 image: Tensor) -> dict[str, float]:
    """Statistics that need no ground truth (photos), means over the batch.

    ``facing_75``: fraction of normals within 75 degrees of facing the viewer (default field of
    view); ``normals_neighbour_deg``: mean angle between 4-neighbour normals (smoothness);
    ``albedo_shading_log_corr``: correlation of log albedo and log shading luminance (a good
    decomposition keeps them nearly independent); ``shading_p98_over_p2``: dynamic range of
    the shading; reconstruction RMSE of ``A * S`` (linear, unclipped pixels).
    """
    batch, _, height, width = normals.shape
    rays = _rays(batch, height, width, normals.device)
    facing = (-(normals * rays).sum(1) > torch.cos(torch.deg2rad(torch.tensor(75.0)))).float()
    dx = angular_error_deg(normals[..., 1:], normals[..., :-1])
    dy = angular_error_deg(normals[..., 1:, :], normals[..., :-1, :])
    log_a = luminance(albedo).clamp_min(1e-4).log().flatten(1)
    log_s = luminance(shading).clamp_min(1e-4).log().flatten(1) if shading.shape[1] == 3 else \
        shading.clamp_min(1e-4).log().flatten(1)
    a, b = log_a - log_a.mean(1, keepdim=True), log_s - log_s.mean(1, keepdim=True)
    corr = (a * b).mean(1) / (a.std(1) * b.std(1)).clamp_min(EPS)
    lum = (luminance(shading) if shading.shape[1] == 3 else shading).flatten(1)
    ratio = lum.quantile(0.98, dim=1) / lum.quantile(0.02, dim=1).clamp_min(1e-4)
    return {
        "facing_75": float(facing.mean()),
        "normals_neighbour_deg": float(0.5 * (dx.mean() + dy.mean())),
        "albedo_shading_log_corr": float(corr.mean()),
        "shading_p98_over_p2": float(ratio.median()),
        "albedo_mean": float(albedo.mean()),
        "reconstruction_rmse": float(reconstruction_rmse(albedo, shading, image).mean()),
    }


# --- data ----------------------------------------------------------------------------------------


def render_eval_rooms(count: int, size: tuple[int, int], cache: Path | None,
                      log: Callable[[str], None] = print) -> dict[str, Tensor]:
    """The first ``count`` held-out rooms under lightings from :data:`EVAL_LIGHTING_SEED`, and
    (``image_other``) the same rooms under lightings from :data:`EVAL_OTHER_LIGHTING_SEED`."""
    from physlit_aug.scenes import render_room, sample_room_lighting, sample_rooms

    if count > len(EVAL_SEEDS):
        raise ValueError(f"at most {len(EVAL_SEEDS)} held-out rooms, got {count}")
    if cache is not None and cache.is_file():
        return dict(torch.load(cache, weights_only=True))
    start = time.time()
    seeds = list(EVAL_SEEDS[:count])
    generator = torch.Generator().manual_seed(EVAL_LIGHTING_SEED)
    other_generator = torch.Generator().manual_seed(EVAL_OTHER_LIGHTING_SEED)
    parts: dict[str, list[Tensor]] = {k: [] for k in ("image", "depth", "normals", "albedo",
                                                      "shading", "image_other")}
    for first in range(0, count, RENDER_CHUNK):
        rooms = sample_rooms(seeds[first:first + RENDER_CHUNK], size=size)
        render = render_room(rooms, sample_room_lighting(rooms, generator))
        other = render_room(rooms, sample_room_lighting(rooms, other_generator),
                            geometry=render.geometry)
        exposure = render.exposure[:, None, None, None]
        for key, value in (("image", render.image_srgb), ("depth", render.depth),
                           ("normals", render.normals), ("albedo", render.albedo),
                           ("shading", render.shading * exposure),
                           ("image_other", other.image_srgb)):
            parts[key].append(value.float())
    data = {key: torch.cat(values) for key, values in parts.items()}
    log(f"rendered {count} held-out rooms at {size} in {time.time() - start:.0f} s")
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        torch.save(data, cache)
    return data


def load_photos(names: Sequence[str] = PHOTOS, short_side: int = 256) -> dict[str, Tensor]:
    """``skimage.data`` photos as ``(1,3,H,W)`` sRGB in [0, 1], resized to ``short_side``."""
    import skimage.data

    photos = {}
    for name in names:
        array = getattr(skimage.data, name)()
        if isinstance(array, tuple):  # stereo pairs: the left view
            array = array[0]
        image = torch.from_numpy(array[..., :3].copy()).permute(2, 0, 1)[None].float() / 255.0
        scale = short_side / min(image.shape[-2:])
        size = (round(image.shape[-2] * scale), round(image.shape[-1] * scale))
        photos[name] = F.interpolate(image, size=size, mode="bilinear", align_corners=False,
                                     antialias=True).clamp(0.0, 1.0)
    return photos


# --- running estimators --------------------------------------------------------------------------


def _batched(fn: Callable[[Tensor], tuple[Tensor, ...]], image: Tensor,
             batch: int = 16) -> tuple[Tensor, ...]:
    parts = [fn(image[i:i + batch]) for i in range(0, image.shape[0], batch)]
    return tuple(torch.cat([p[k] for p in parts]) for k in range(len(parts[0])))


def flat_normals_like(image: Tensor) -> Tensor:
    normals = torch.zeros_like(image)
    normals[:, 2] = -1.0
    return normals


def time_per_image(depth: Any, decomposer: Any, size: int = 256, batch: int = 16,
                   repeats: int = 3) -> dict[str, float]:
    """Seconds per image for depth + normals and for intrinsics at ``size x size`` (median of
    ``repeats`` batches of ``batch`` random images, after one warm-up)."""
    image = torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(0))
    prediction = depth(image)
    decomposer(image, prediction.normals)
    depth_times, intrinsic_times = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        prediction = depth(image)
        middle = time.perf_counter()
        decomposer(image, prediction.normals)
        depth_times.append(middle - start)
        intrinsic_times.append(time.perf_counter() - middle)
    per_depth = statistics.median(depth_times) / batch
    per_intrinsics = statistics.median(intrinsic_times) / batch
    return {"depth_normals_s_per_image": per_depth, "intrinsics_s_per_image": per_intrinsics,
            "total_s_per_image": per_depth + per_intrinsics,
            "images_per_s": 1.0 / (per_depth + per_intrinsics), "batch": batch, "size": size,
            "threads": torch.get_num_threads()}


# --- figures -------------------------------------------------------------------------------------


def normals_to_rgb(normals: Tensor) -> Tensor:
    """OpenGL-style normal map colours: right -> red, up -> green, toward the viewer -> blue."""
    sign = torch.tensor([1.0, -1.0, -1.0], device=normals.device).view(1, 3, 1, 1)
    return (0.5 + 0.5 * sign * normals).clamp(0.0, 1.0)


def depth_to_rgb(depth: Tensor) -> Tensor:
    inverse = 1.0 / depth.clamp_min(EPS)
    flat = inverse.flatten(1)
    low, high = flat.quantile(0.02, dim=1), flat.quantile(0.98, dim=1)
    scaled = (inverse - low.view(-1, 1, 1, 1)) / (high - low).clamp_min(EPS).view(-1, 1, 1, 1)
    return scaled.clamp(0.0, 1.0).expand(-1, 3, -1, -1)


def shading_to_rgb(shading: Tensor) -> Tensor:
    shading = shading.expand(-1, 3, -1, -1) if shading.shape[1] == 1 else shading
    high = luminance(shading).flatten(1).quantile(0.98, dim=1).clamp_min(EPS)
    return linear_to_srgb((shading / high.view(-1, 1, 1, 1)).clamp(0.0, 1.0))


def save_grid(rows: list[list[Tensor]], path: Path, cell: int = 128) -> None:
    """Rows of ``(1,3,h,w)`` images, each resized to height ``cell``, written as one PNG."""
    from torchvision.utils import save_image

    lines = []
    for row in rows:
        resized = [F.interpolate(x.float().cpu(), size=(cell, round(cell * x.shape[-1]
                                                                    / x.shape[-2])),
                                 mode="bilinear", align_corners=False, antialias=True)
                   for x in row]
        lines.append(torch.cat([F.pad(x, (2, 2, 2, 2), value=1.0) for x in resized], dim=-1))
    width = max(line.shape[-1] for line in lines)
    lines = [F.pad(line, (0, width - line.shape[-1]), value=1.0) for line in lines]
    save_image(torch.cat(lines, dim=-2), str(path))


# --- the evaluation ------------------------------------------------------------------------------


def evaluate(depth_name: str = "bundled", intrinsics_name: str = "bundled", rooms: int = 48,
             size: tuple[int, int] = (192, 256), out: Path = Path("runs/eval_estimators"),
             photos: Sequence[str] = PHOTOS, with_retinex: bool = True,
             cache_dir: Path | None = Path("runs/eval_estimators/cache"),
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the evaluation and write JSON, markdown and grids into ``out``; returns the JSON.

    The rendered held-out rooms are cached in ``cache_dir`` (``None``: not cached)."""
    from physlit_aug.estimators import get_decomposer, get_depth_estimator

    out.mkdir(parents=True, exist_ok=True)
    depth = get_depth_estimator(depth_name)
    decomposer = get_decomposer(intrinsics_name)
    cache = None if cache_dir is None else (
        cache_dir / f"eval_rooms_{rooms}_{size[0]}x{size[1]}_two_lightings.pt")
    data = render_eval_rooms(rooms, size, cache, log)
    image = data["image"]

    def run_depth(x: Tensor) -> tuple[Tensor, Tensor]:
        prediction = depth(x)
        assert prediction.normals is not None, "the evaluation needs predicted normals"
        return prediction.depth, prediction.normals

    start = time.time()
    pred_depth, pred_normals = _batched(run_depth, image)
    albedo, shading = _batched(lambda x: decomposer(x[:, :3], x[:, 3:]),
                               torch.cat([image, pred_normals], dim=1))
    log(f"estimated {rooms} rooms in {time.time() - start:.1f} s")
    results: dict[str, Any] = {"rooms": {}, "photos": {}}
    main = prediction_metrics(pred_depth, pred_normals, albedo, shading, data)
    other = data["image_other"]
    _, other_normals = _batched(run_depth, other)
    other_albedo, _ = _batched(lambda x: decomposer(x[:, :3], x[:, 3:]),
                               torch.cat([other, other_normals], dim=1))
    main["albedo_pair_si_mse"] = float(si_mse(other_albedo, albedo).mean())
    results["rooms"][f"{depth_name} depth + {intrinsics_name} intrinsics"] = main
    sobel = sobel_normals(image)
    flat = flat_normals_like(image)
    ones = torch.ones_like(shading[:, :1])
    for label, normals, d, a, s in (
            ("Sobel-from-luminance normals", sobel, pred_depth, srgb_to_linear(image), ones),
            ("flat (0,0,-1) normals, constant depth", flat, pred_depth, srgb_to_linear(image),
             ones)):
        metrics = prediction_metrics(d, normals, a, s, data)
        metrics = {k: v for k, v in metrics.items() if k.startswith("normals")}
        if label.startswith("flat"):  # with flat normals goes constant depth
            metrics["depth_absrel_aligned"] = float(constant_depth_absrel(data["depth"]).mean())
        results["rooms"][label] = metrics
    baseline = {"albedo_si_mse": float(si_mse(srgb_to_linear(image), data["albedo"]).mean()),
                "albedo_pair_si_mse": float(si_mse(srgb_to_linear(other),
                                                   srgb_to_linear(image)).mean()),
                "shading_si_mse": float(si_mse(ones.expand_as(luminance(data["shading"])),
                                               luminance(data["shading"])).mean())}
    results["rooms"]["albedo = image, shading = 1"] = baseline
    if with_retinex and intrinsics_name != "retinex":
        # The optimisation is slow: on the first RETINEX_ROOMS rooms, with ours on the same ones.
        retinex = get_decomposer("retinex")
        start = time.time()
        n = min(RETINEX_ROOMS, rooms)
        subset = {key: value[:n] for key, value in data.items()}
        r_albedo, r_shading = _batched(lambda x: retinex(x[:, :3], x[:, 3:]),
                                       torch.cat([image[:n], pred_normals[:n]], dim=1))
        keep = ("albedo_si_mse", "shading_si_mse", "reconstruction_rmse")
        for label, a, s in ((f"retinex intrinsics ({depth_name} normals), first {n} rooms",
                             r_albedo, r_shading),
                            (f"{intrinsics_name} intrinsics, same {n} rooms", albedo[:n],
                             shading[:n])):
            metrics = prediction_metrics(pred_depth[:n], pred_normals[:n], a, s, subset)
            results["rooms"][label] = {k: v for k, v in metrics.items() if k in keep}
        log(f"retinex baseline: {time.time() - start:.1f} s")
    results["rooms_setup"] = {"count": rooms, "size": list(size),
                              "seeds": [EVAL_SEEDS.start, EVAL_SEEDS.start + rooms],
                              "lighting_seed": EVAL_LIGHTING_SEED}

    # Photos: plausibility only.
    photo_rows = []
    for name, photo in load_photos(photos).items():
        prediction = depth(photo)
        assert prediction.normals is not None
        p_albedo, p_shading = decomposer(photo, prediction.normals)
        stats: dict[str, Any] = dict(plausibility(prediction.normals, p_albedo, p_shading,
                                                  photo))
        sobel_stats = plausibility(sobel_normals(photo), p_albedo, p_shading, photo)
        stats["sobel_normals_neighbour_deg"] = sobel_stats["normals_neighbour_deg"]
        stats["size"] = list(photo.shape[-2:])
        results["photos"][name] = stats
        photo_rows.append([photo, normals_to_rgb(prediction.normals),
                           depth_to_rgb(prediction.depth), linear_to_srgb(p_albedo),
                           shading_to_rgb(p_shading),
                           linear_to_srgb((p_albedo * p_shading).clamp(0.0, 1.0))])
    results["timing_256"] = time_per_image(depth, decomposer)
    results["machine"] = {"platform": platform.platform(), "torch": torch.__version__,
                          "threads": torch.get_num_threads(),
                          "load_average_1min": os.getloadavg()[0]}
    room_rows = [[image[i:i + 1], normals_to_rgb(data["normals"][i:i + 1]),
                  normals_to_rgb(pred_normals[i:i + 1]), normals_to_rgb(sobel[i:i + 1]),
                  depth_to_rgb(pred_depth[i:i + 1]), linear_to_srgb(data["albedo"][i:i + 1]),
                  linear_to_srgb(albedo[i:i + 1]), shading_to_rgb(shading[i:i + 1])]
                 for i in range(min(8, rooms))]
    save_grid(room_rows, out / "estimators_rooms.png")
    save_grid(photo_rows, out / "estimators_photos.png")
    (out / "estimators_eval.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "estimators_eval.md").write_text(markdown_report(results))
    log(f"wrote {out / 'estimators_eval.json'}, .md and grids")
    return results


def _fmt(value: object, spec: str = ".3g") -> str:
    """``-`` for a missing value, else ``format(value, spec)``."""
    return "-" if value is None else format(value, spec)


def markdown_report(results: dict[str, Any]) -> str:
    """The README tables: held-out rooms, photos, timing."""
    setup = results["rooms_setup"]
    lines = [f"Held-out procedural rooms (seeds {setup['seeds'][0]}..{setup['seeds'][1] - 1}, "
             f"{setup['size'][0]}x{setup['size'][1]}, never seen in training):", "",
             "| method | normals median (deg) | normals mean (deg) | within 11.25 deg | "
             "depth AbsRel (aligned) | albedo si-MSE | albedo across lightings | "
             "shading si-MSE | recon RMSE |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, m in results["rooms"].items():
        lines.append(f"| {label} | {_fmt(m.get('normals_median_deg'), '.1f')} | "
                     f"{_fmt(m.get('normals_mean_deg'), '.1f')} | "
                     f"{_fmt(m.get('normals_within_11_25'), '.3f')} | "
                     f"{_fmt(m.get('depth_absrel_aligned'), '.3f')} | "
                     f"{_fmt(m.get('albedo_si_mse'), '.4f')} | "
                     f"{_fmt(m.get('albedo_pair_si_mse'), '.4f')} | "
                     f"{_fmt(m.get('shading_si_mse'), '.4f')} | "
                     f"{_fmt(m.get('reconstruction_rmse'), '.4f')} |")
    lines += ["", "skimage.data photos (no ground truth; plausibility):", "",
              "| photo | normals facing (<75 deg) | neighbour angle (deg, Sobel) | "
              "log A/S corr. | recon RMSE |", "|---|---|---|---|---|"]
    for name, m in results["photos"].items():
        lines.append(f"| {name} | {_fmt(m['facing_75'], '.3f')} | "
                     f"{_fmt(m['normals_neighbour_deg'], '.2f')} "
                     f"({_fmt(m['sobel_normals_neighbour_deg'], '.2f')}) | "
                     f"{_fmt(m['albedo_shading_log_corr'], '.2f')} | "
                     f"{_fmt(m['reconstruction_rmse'], '.4f')} |")
    t = results["timing_256"]
    lines += ["", f"Time at {t['size']}x{t['size']} (batch {t['batch']}, {t['threads']} threads, "
              f"load average {results['machine']['load_average_1min']:.1f}): depth + normals "
              f"{1000 * t['depth_normals_s_per_image']:.1f} ms/image, intrinsics "
              f"{1000 * t['intrinsics_s_per_image']:.1f} ms/image, "
              f"{t['images_per_s']:.1f} images/s together.", ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m training.eval_estimators",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--depth", default="bundled", help="registered depth estimator")
    parser.add_argument("--intrinsics", default="bundled", help="registered decomposer")
    parser.add_argument("--rooms", type=int, default=48, help="held-out rooms to render")
    parser.add_argument("--size", type=int, nargs=2, default=(192, 256), metavar=("H", "W"))
    parser.add_argument("--out", default="runs/eval_estimators",
                        help="where the JSON, markdown and PNG grids go")
    parser.add_argument("--cache-dir", default="runs/eval_estimators/cache",
                        help="cache of the rendered held-out rooms (large; keep it out of git)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-retinex", action="store_true", help="skip the Retinex baseline")
    parser.add_argument("--assets", default=None,
                        help="folder with the bundled weights to evaluate (default: the "
                             "bundled ones); sets --depth and --intrinsics to bundled:DIR")
    parser.add_argument("--mitsuba", default=None, metavar="DIR",
                        help="also evaluate on the path-traced eval shards in DIR "
                             "(training/render_mitsuba.py --split eval)")
    parser.add_argument("--rgbd", action="store_true",
                        help="also the real RGB-D check (skimage.data.stereo_motorcycle)")
    parser.add_argument("--no-rooms", action="store_true",
                        help="skip the held-out procedural rooms (and photos, timing)")
    parser.add_argument("--record", action="store_true",
                        help="write the headline metrics into the manifest of --assets "
                             "(default: the bundled nets in physlit_aug/assets)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.assets is not None:
        args.depth = args.intrinsics = f"bundled:{args.assets}"
    results: dict[str, Any] = {}
    if not args.no_rooms:
        results = evaluate(args.depth, args.intrinsics, args.rooms, tuple(args.size),
                           Path(args.out), with_retinex=not args.no_retinex,
                           cache_dir=Path(args.cache_dir))
    if args.mitsuba is not None or args.rgbd:
        results["transfer"] = evaluate_transfer(args.depth, args.intrinsics, args.mitsuba,
                                                args.rgbd, Path(args.out))
    if args.record:
        from physlit_aug.estimators.bundled import ASSETS_DIR

        assets = ASSETS_DIR if args.assets is None else Path(args.assets)
        record_metrics(assets, results, "python -m training.eval_estimators "
                       + " ".join(sys.argv[1:] if argv is None else list(argv)))
    return results


def record_metrics(assets: Path, results: dict[str, Any], command: str) -> dict[str, Any]:
    """Put the headline numbers of ``results`` (:func:`main`'s) into the manifest of ``assets``
    under ``metrics``: ``held_out_rooms`` (the estimators' row), ``mitsuba_eval`` (its rows) and
    ``rgbd_stereo_motorcycle``; each with the command that measured it. Keys the run did not
    measure are kept as they were. Returns the new manifest."""
    from physlit_aug.estimators.bundled import MANIFEST_FILE

    path = assets / MANIFEST_FILE
    manifest = json.loads(path.read_text())
    metrics = manifest.setdefault("metrics", {})
    rooms = results.get("rooms")
    if rooms:
        label = next(iter(rooms))
        metrics["held_out_rooms"] = {**rooms[label], **results["rooms_setup"],
                                     "command": command}
    transfer = results.get("transfer", {})
    if "mitsuba" in transfer:
        m = transfer["mitsuba"]
        metrics["mitsuba_eval"] = {**{k: m[k] for k in ("scenes", "seeds", "size", "folder")},
                                   **m["rows"], "command": command}
    if "rgbd" in transfer:
        metrics["rgbd_stereo_motorcycle"] = {**transfer["rgbd"], "command": command}
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def evaluate_transfer(depth_name: str, intrinsics_name: str, mitsuba: str | None, rgbd: bool,
                      out: Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Path-traced scenes and the RGB-D check (:mod:`training.estimators_transfer`), written to
    ``estimators_transfer.json`` / ``.md`` in ``out``."""
    from physlit_aug.estimators import get_decomposer, get_depth_estimator
    from training import estimators_transfer as transfer

    def make_depth(fov_deg: float) -> Any:
        kwargs = {"fov_deg": fov_deg} if depth_name.split(":")[0] == "bundled" else {}
        return get_depth_estimator(depth_name, **kwargs)

    results: dict[str, Any] = {"depth": depth_name, "intrinsics": intrinsics_name}
    start = time.time()
    if mitsuba is not None:
        results["mitsuba"] = transfer.mitsuba_metrics(
            make_depth, get_decomposer(intrinsics_name), transfer.load_mitsuba_eval(mitsuba))
        results["mitsuba"]["folder"] = str(mitsuba)
    if rgbd:
        results["rgbd"] = transfer.rgbd_check(make_depth)
    out.mkdir(parents=True, exist_ok=True)
    (out / "estimators_transfer.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "estimators_transfer.md").write_text(transfer.transfer_markdown(results))
    log(f"wrote {out / 'estimators_transfer.json'} and .md ({time.time() - start:.0f} s)")
    return results


if __name__ == "__main__":
    main()
