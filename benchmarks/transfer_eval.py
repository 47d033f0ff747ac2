"""Transfer to an independent renderer: relight path-traced scenes to a known lighting change.

    python benchmarks/transfer_eval.py [--data runs/mitsuba/eval_v2] [--weights DIR ...]
        [--out benchmarks/results] [--name transfer_eval]

The scenes are Mitsuba 3 renders that no code of this project's rasteriser made and no estimator
trained on (``training/render_mitsuba.py --split eval --relight``: evaluation seeds, evaluation
photo textures; rooms, kitchens, offices, corridors, table tops, outdoor scenes; global
illumination, area lights, glossy and metallic objects). Each carries its exact path-traced
target: the same scene with a known light added (a point lamp indoors, placed on the camera ray
to a visible surface point; a sun outdoors), at the same exposure.

A user's relight of that known change: ``pa.estimate(image, K=K)`` (the camera is known), then
the library's relight of a given lighting change (``PhysicsRelight(auto_exposure=False)
.transform`` with :class:`~physlit_aug.lighting.RelightParams` holding exactly the added light
and nothing else: no rotation, exposure, colour or ambient change; ray-traced screen-space
shadows at full strength), the same route as ``benchmarks/relight_accuracy.py`` on our own rooms.
The lamp is placed in each scene the way the renderer placed it: on the ray through its anchor
pixel at the same fraction of that scene's depth there, its intensity scaled by the square of the
scene's depth scale at the anchor (so that it delivers the same irradiance there; estimated
depth has no metric scale). Compared, on the same scenes:

(a) ``estimated scene``: the default (or ``--weights``) estimators, with their mirror
    confidence (the relight keeps only the smooth part of its change where the estimate of the
    image and of its mirror disagree, :mod:`physlit_aug.physics.fallback`) and, with a depth net
    that has the sky head, its sky (kept as it is); also the same scene without the confidence
    fallback (its confidence dropped);
(b) ``true scene``: depth, normals and albedo from the renderer's AOVs (shading = image / albedo),
    its mask the pixels with a surface (the relight leaves the sky as it is);
(c) ``oracle: best global gain``: one gain per channel fitted to the target by least squares in
    linear RGB (the ceiling of every exposure / white-balance jitter); also the quadratic gain
    field and the unchanged input;
(d) the estimated scene with true maps put in: the normals; the albedo and shading; the depth
    and normals (the true geometry);
(e) ``pa.relight``: the public function with ``fit_lighting(image, scene)`` plus the added
    light, on the estimated scene (no shadows, the estimate's own shading as the denominator);
(f) the estimated scene's relight without the fallback, its change (in linear RGB) blurred
    like the high-pass below: what falling back to the smooth part of the change everywhere, and
    in the additive domain, would give.

Reported: PSNR (sRGB) and SSIM against the exact render, the **recovered share**
``(a - c) / (b - c)`` of mean PSNR, by scene group (indoor lamp / outdoor sun); the estimators'
errors on these scenes (normals median and share within 11.25 deg, depth AbsRel after the
least-squares scale and shift, albedo scale-invariant MSE, all on the valid pixels); and the
graceful-failure measure (issue 24, item 4): the high-frequency energy of a relight's error
against the exact render, ``mean(hp(out - exact)^2)`` with ``hp`` the difference to a Gaussian
blur (sigma :data:`HF_SIGMA` px), over all pixels and over the pixels where the estimated normals
are more than :data:`WRONG_DEG` off (blotches: the estimate's errors painted into the image).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import kornia
import torch
from torch import Tensor

import physlit_aug as pa
from benchmarks.relight_accuracy import fit_gain_field, ssim
from physlit_aug.bench.agreement import spearman
from physlit_aug.estimators.bundled import BundledDepth, BundledIntrinsics
from physlit_aug.lighting import RelightParams
from physlit_aug.metrics import aligned_absrel, angular_error_deg, psnr, si_mse
from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.physics.lights import DirectionalLights, PointLights
from physlit_aug.scenes.mitsuba import KINDS, NEAR_CLIP, read_manifest, read_shards

DEFAULT_DATA = "runs/mitsuba/eval_v2"
"""The evaluation split rendered with maps version 2 (``python -m training.render_mitsuba --out
runs/mitsuba/eval_v2 --split eval --count 64 --size 128 160 --spp 64 --relight``)."""
HF_SIGMA = 4.0
"""Gaussian sigma (pixels) of the high-pass: structure finer than about 10 px (a 16th of the
images' 160 px width): blotches and edges, not the smooth part of a change."""
WRONG_DEG = 20.0
"""Estimated normals this far from the truth mark a pixel where the estimate is wrong."""
BATCH = 16
ESTIMATED, TRUE = "estimated scene", "true scene"
GAIN = "oracle: best global gain"
SMOOTHED = "estimated scene, its change low-passed"
NO_FALLBACK = "estimated scene without the fallback (confidence dropped)"
PUBLIC = "pa.relight, estimated scene (fit + added light, no shadows)"
METHODS = (ESTIMATED, NO_FALLBACK, TRUE, "estimated scene with the true normals",
           "estimated scene with the true albedo and shading",
           "estimated scene with the true depth and normals",
           PUBLIC, SMOOTHED, "unchanged", GAIN, "oracle: best quadratic gain field")
SWAPS = {"estimated scene with the true normals": ("normals",),
         "estimated scene with the true albedo and shading": ("albedo", "shading"),
         "estimated scene with the true depth and normals": ("depth", "normals")}
ORACLES = frozenset((GAIN, "oracle: best quadratic gain field"))
GROUPS = ("all", "indoor (lamp)", "outdoor (sun)")


# --- data ------------------------------------------------------------------------------------


def load_scenes(folder: str | Path) -> dict[str, Tensor]:
    """The evaluation shards as float32 tensors, plus ``image_srgb`` / ``target_srgb`` (what a
    user and the reference see: clipped sRGB) and ``K``. Shards of maps version 1 (depth short by
    the near clip) get their depth corrected.

    Raises:
        ValueError: the folder was rendered without ``--relight`` (no targets).
    """
    data = read_shards(folder)
    if "target_image" not in data:
        raise ValueError(f"{folder}: no target_image (render it with --relight)")
    out = {key: (value.float() if value.is_floating_point() else value)
           for key, value in data.items()}
    if read_manifest(folder).get("maps_version", 1) == 1:
        # Version 1: depth from the near plane, and the mask true on pixels only partly covered
        # (their depth and normals are means with the sky's zeros): those all border a pixel
        # without geometry, so the valid region loses its one-pixel rim against those.
        out["depth"] = torch.where(out["mask"], out["depth"] + NEAR_CLIP, out["depth"])
        empty = (~out["mask"]).float()
        out["mask"] = out["mask"] & (torch.nn.functional.max_pool2d(empty, 3, 1, 1) == 0)
    # float16 normals renormalised; a pixel whose samples' normals cancel has none (not valid).
    length = out["normals"].norm(dim=1, keepdim=True)
    out["mask"] = out["mask"] & ((length - 1.0).abs() < 0.01) & (out["depth"] > 0)
    out["normals"] = torch.where(out["mask"], out["normals"] / length.clamp_min(1e-6), 0.0)
    out["image_srgb"] = linear_to_srgb_clipped(out["image"])
    out["target_srgb"] = linear_to_srgb_clipped(out["target_image"])
    height, width = out["image"].shape[-2:]
    out["K"] = torch.cat([intrinsics_from_fov(float(f), height, width) for f in out["fov_deg"]])
    return out


def unit_rays(K: Tensor, height: int, width: int) -> Tensor:
    """``K^-1 (u, v, 1)`` through the pixel centres, ``(B,3,H,W)``, z component 1."""
    v, u = torch.meshgrid(torch.arange(height, dtype=K.dtype),
                          torch.arange(width, dtype=K.dtype), indexing="ij")
    x = (u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    y = (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return torch.stack([x, y, torch.ones_like(x)], dim=1)


def true_scene(data: dict[str, Tensor]) -> pa.SceneEstimate:
    """The renderer's scene as a :class:`~physlit_aug.SceneEstimate`. Pixels without a surface
    (sky, silhouettes) get twice the image's farthest depth and normals facing the camera; they
    are outside ``mask`` and :func:`relight_all` leaves them unchanged for this scene."""
    mask, depth = data["mask"], data["depth"]
    far = (depth * mask).flatten(1).amax(1).clamp_min(1.0)[:, None, None, None] * 2.0
    rays = unit_rays(data["K"], *depth.shape[-2:])
    toward = -rays / rays.norm(dim=1, keepdim=True)
    albedo = data["albedo"].clamp(0.0, 1.0)
    shading = data["image"] / albedo.clamp_min(0.02)
    return pa.SceneEstimate(depth=torch.where(mask, depth, far),
                            normals=torch.where(mask, data["normals"], toward),
                            albedo=albedo, shading=shading.clamp(0.0, 1e3), K=data["K"],
                            mask=mask)


def with_true(estimated: pa.SceneEstimate, truth: pa.SceneEstimate, fields: tuple[str, ...]
              ) -> pa.SceneEstimate:
    """``estimated`` with ``fields`` of ``truth`` put in where the truth has a surface."""
    assert truth.mask is not None
    mask = truth.mask
    return dataclasses.replace(estimated, **{
        name: torch.where(mask, getattr(truth, name),
                          getattr(estimated, name).expand_as(getattr(truth, name)))
        for name in fields})


def anchors(data: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """Each lamp's anchor pixel ``(B,2)`` (row, column: where its camera-frame position projects)
    and its depth fraction ``(B,)`` (lamp z over the true depth there)."""
    position, K = data["target_lamp_position"].double(), data["K"].double()
    pixel = (K @ (position / position[:, 2:3])[..., None])[..., 0]
    height, width = data["depth"].shape[-2:]
    col = pixel[:, 0].round().long().clamp(0, width - 1)
    row = pixel[:, 1].round().long().clamp(0, height - 1)
    index = torch.arange(len(row))
    fraction = position[:, 2] / data["depth"][index, 0, row, col].double().clamp_min(1e-6)
    return torch.stack([row, col], dim=1), fraction.float()


def relight_params(data: dict[str, Tensor], scene: pa.SceneEstimate) -> RelightParams:
    """The known lighting change, expressed in ``scene``: the added lamp on the ray through its
    anchor pixel at the same depth fraction of ``scene``'s depth there, intensity times the square
    of the depth scale (``scene`` depth over true depth at the anchor); the sun as rendered."""
    batch = data["image"].shape[0]
    pixel, fraction = anchors(data)
    index = torch.arange(batch)
    row, col = pixel[:, 0], pixel[:, 1]
    rays = unit_rays(data["K"], *data["depth"].shape[-2:])[index, :, row, col]
    here = scene.depth[index, 0, row, col].float()
    scale = here / data["depth"][index, 0, row, col].clamp_min(1e-6)
    zero = torch.zeros(batch)
    return RelightParams(
        applied=torch.ones(batch, dtype=torch.bool), azimuth_deg=zero, elevation_deg=zero,
        stops=zero, mired_shift=zero, ambient_stops=zero,
        lamp_on=data["target_lamp_on"].bool(),
        lamp_position=rays * (here * fraction)[:, None],
        lamp_intensity=data["target_lamp_intensity"] * scale.square()[:, None],
        sun_on=data["target_sun_on"].bool(),
        sun_direction=torch.nn.functional.normalize(data["target_sun_direction"], dim=1),
        sun_irradiance=data["target_sun_irradiance"], shadow_strength=torch.ones(batch))


def public_relight(image: Tensor, scene: pa.SceneEstimate, params: RelightParams) -> Tensor:
    """``pa.relight`` as its docstring offers it: the image's fitted lighting plus the added
    lights, on the scene as estimated (its own shading is the ratio's denominator)."""
    base = pa.fit_lighting(image, scene)
    on_lamp = params.lamp_on.float()[:, None]
    on_sun = params.sun_on.float()[:, None]
    lighting = pa.Lighting(
        sh=base.sh,
        point_lights=PointLights(params.lamp_position[:, None],
                                 (params.lamp_intensity * on_lamp)[:, None]),
        directional_lights=DirectionalLights(params.sun_direction[:, None],
                                             (params.sun_irradiance * on_sun)[:, None]))
    return pa.relight(image, lighting, scene)


# --- measures --------------------------------------------------------------------------------


def high_pass(x: Tensor) -> Tensor:
    """``x`` minus its Gaussian blur (sigma :data:`HF_SIGMA`), per channel."""
    size = 2 * math.ceil(3 * HF_SIGMA) + 1
    blurred = kornia.filters.gaussian_blur2d(x, (size, size), (HF_SIGMA, HF_SIGMA),
                                             border_type="reflect")
    return x - blurred


def hf_error(out: Tensor, exact: Tensor, where: Tensor) -> tuple[Tensor, Tensor]:
    """Per image: the high-frequency energy of the error (mean over pixels of
    ``|hp(out - exact)|^2`` summed over channels) over all pixels, and over ``where`` (NaN where
    an image has no such pixel)."""
    energy = high_pass(out - exact).square().sum(1, keepdim=True)
    keep = where.to(energy.dtype)
    inside = (energy * keep).flatten(1).sum(1) / keep.flatten(1).sum(1)
    return energy.flatten(1).mean(1), inside


def estimator_errors(estimated: pa.SceneEstimate, data: dict[str, Tensor]
                     ) -> dict[str, Any]:
    """Normals, depth and albedo errors on the valid pixels; per image lists plus the normals'
    pooled angles (for the median)."""
    mask = data["mask"][:, 0]
    angles = angular_error_deg(estimated.normals.float(), data["normals"])
    absrel, albedo = [], []
    for i in range(len(mask)):
        keep = mask[i]
        absrel.append(float(aligned_absrel(estimated.depth[i, 0][keep][None].float(),
                                           data["depth"][i, 0][keep][None])))
        a = estimated.albedo[i][:, keep].reshape(1, -1).float()
        albedo.append(float(si_mse(a, data["albedo"][i][:, keep].reshape(1, -1))))
    confidence = (torch.full_like(angles, float("nan")) if estimated.confidence is None
                  else estimated.confidence[:, 0].float())
    # Pixels without a surface (sky, void): what the estimate marks against the renderer's.
    marked = (torch.zeros_like(mask) if estimated.mask is None else ~estimated.mask[:, 0])
    sky = {"true_sky": int((~mask).sum()), "marked_sky": int(marked.sum()),
           "marked_true_sky": int((marked & ~mask).sum())}
    return {"angles": angles[mask], "confidence": confidence[mask], "absrel": absrel,
            "albedo_si_mse": albedo, "wrong": (angles > WRONG_DEG) & mask, "sky": sky}


def confidence_ranking(angles: Tensor, confidence: Tensor) -> dict[str, float]:
    """How well the estimate's confidence flags its normals' errors, over pooled valid pixels:
    the Spearman correlation of the normals' error with ``1 - confidence``, and the error's
    median over the quarter of pixels with the lowest confidence and over the rest."""
    if not bool(torch.isfinite(confidence).all()):
        return {}
    low = confidence <= torch.quantile(confidence, 0.25)
    rho = spearman(angles.tolist(), (1.0 - confidence).tolist())
    return {"spearman_error_vs_distrust": float("nan") if rho is None else rho,
            "normals_median_least_confident_quarter": float(angles[low].median()),
            "normals_median_rest": float(angles[~low].median())}


def relight_all(data: dict[str, Tensor], estimated: pa.SceneEstimate,
                transform: pa.PhysicsRelight) -> dict[str, Tensor]:
    """Every method's sRGB output for one batch of scenes."""
    image, exact = data["image_srgb"], data["target_srgb"]
    truth = true_scene(data)
    scenes = {ESTIMATED: estimated, NO_FALLBACK: dataclasses.replace(estimated, confidence=None),
              TRUE: truth}
    scenes.update({name: with_true(estimated, truth, fields) for name, fields in SWAPS.items()})
    outputs = {}
    for name, scene in scenes.items():
        params = relight_params(data, scene)
        outputs[name] = transform.transform(image, scene, params,
                                            context=transform.prepare(image, scene))
    outputs[PUBLIC] = public_relight(image, estimated, relight_params(data, estimated))
    source, target = srgb_to_linear(image), srgb_to_linear(exact)
    # The graceful-failure reference: only the smooth part of the estimated relight's change.
    change = srgb_to_linear(outputs[NO_FALLBACK]) - source
    outputs[SMOOTHED] = linear_to_srgb_clipped(source + change - high_pass(change))
    outputs["unchanged"] = image
    outputs[GAIN] = linear_to_srgb_clipped(fit_gain_field(source, target, 0))
    outputs["oracle: best quadratic gain field"] = linear_to_srgb_clipped(
        fit_gain_field(source, target, 2))
    return outputs


def estimators_from(weights: str | None) -> tuple[Any, Any]:
    """The depth and intrinsics estimators of a weights folder (None: the bundled ones)."""
    if weights is None:
        return "bundled", "bundled"
    folder = Path(weights)
    return (BundledDepth(folder / "bundled_depth.safetensors"),
            BundledIntrinsics(folder / "bundled_intrinsics.safetensors"))


def measure(folder: str | Path, weights: str | None = None,
            log: Callable[[str], None] = print) -> dict[str, Any]:
    """Per-scene PSNR, SSIM and HF errors of every method, and the estimators' errors."""
    data_all = load_scenes(folder)
    count = data_all["image"].shape[0]
    depth, intrinsics = estimators_from(weights)
    transform = pa.PhysicsRelight(auto_exposure=False)
    per_image: dict[str, dict[str, list[float]]] = {
        m: {"psnr": [], "ssim": [], "hf_all": [], "hf_wrong": []} for m in METHODS}
    angles, confidences, absrel, albedo, seconds = [], [], [], [], 0.0
    sky = {"true_sky": 0, "marked_sky": 0, "marked_true_sky": 0}
    for start in range(0, count, BATCH):
        data = {key: value[start:start + BATCH] for key, value in data_all.items()}
        with torch.no_grad():
            began = time.perf_counter()
            estimated = pa.estimate(data["image_srgb"], depth=depth, intrinsics=intrinsics,
                                    K=data["K"])
            seconds += time.perf_counter() - began
            errors = estimator_errors(estimated, data)
            outputs = relight_all(data, estimated, transform)
        exact = data["target_srgb"]
        for method, out in outputs.items():
            hf_all, hf_wrong = hf_error(out, exact, errors["wrong"][:, None])
            per_image[method]["psnr"] += psnr(out, exact).tolist()
            per_image[method]["ssim"] += ssim(out, exact).tolist()
            per_image[method]["hf_all"] += hf_all.tolist()
            per_image[method]["hf_wrong"] += hf_wrong.tolist()
        angles.append(errors["angles"])
        confidences.append(errors["confidence"])
        absrel += errors["absrel"]
        albedo += errors["albedo_si_mse"]
        sky = {key: sky[key] + errors["sky"][key] for key in sky}
        log(f"scenes {start}..{start + len(data['image']) - 1}: " + ", ".join(
            f"{m} {statistics.fmean(per_image[m]['psnr'][-len(data['image']):]):.1f} dB"
            for m in (ESTIMATED, TRUE, GAIN)))
    pooled = torch.cat(angles)
    return {
        "per_image": per_image,
        "kind": [KINDS[int(k)] for k in data_all["kind"]],
        "sun": data_all["target_sun_on"].bool().tolist(),
        "seed": data_all["seed"].tolist(),
        "estimators": {
            "normals_median_deg": float(pooled.median()),
            "normals_within_11_25": float((pooled < 11.25).float().mean()),
            "depth_absrel_aligned": statistics.fmean(absrel),
            "albedo_si_mse": statistics.fmean(albedo),
            "wrong_normals_share": float((pooled > WRONG_DEG).float().mean()),
            "estimate_ms_per_image": 1000.0 * seconds / count,
            "sky_recall": sky["marked_true_sky"] / max(sky["true_sky"], 1),
            "sky_precision": (sky["marked_true_sky"] / sky["marked_sky"]
                              if sky["marked_sky"] else float("nan")),
            "true_sky_share": sky["true_sky"] / data_all["mask"].numel(),
            **confidence_ranking(pooled, torch.cat(confidences))},
    }


# --- report ----------------------------------------------------------------------------------


def summarise(values: list[float]) -> dict[str, float]:
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return {"mean": float("nan"), "se": float("nan"), "n": 0}
    se = statistics.stdev(finite) / len(finite) ** 0.5 if len(finite) > 1 else 0.0
    return {"mean": statistics.fmean(finite), "se": se, "n": len(finite)}


def tables(raw: dict[str, Any]) -> dict[str, Any]:
    """``{"methods": {method: {group: {metric: summary}}}, "recovered": {group: share}}``."""
    sun: list[bool] = raw["sun"]
    keep = {"all": [True] * len(sun), "indoor (lamp)": [not s for s in sun],
            "outdoor (sun)": list(sun)}
    keep.update({kind: [k == kind for k in raw["kind"]] for kind in KINDS})
    methods: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for method, metrics in raw["per_image"].items():
        methods[method] = {
            group: {name: summarise([v for v, k in zip(values, mask, strict=True) if k])
                    for name, values in metrics.items()}
            for group, mask in keep.items() if any(mask)}
    recovered = {}
    for group in methods[ESTIMATED]:
        a, b, c = (methods[m][group]["psnr"]["mean"] for m in (ESTIMATED, TRUE, GAIN))
        recovered[group] = (a - c) / (b - c) if abs(b - c) > 1e-9 else float("nan")
    swaps = {}
    for method in SWAPS:
        a, b, c = (methods[m]["all"]["psnr"]["mean"] for m in (method, TRUE, GAIN))
        swaps[method] = (a - c) / (b - c) if abs(b - c) > 1e-9 else float("nan")
    return {"methods": methods, "recovered": recovered, "recovered_swaps": swaps}


def markdown(summary: dict[str, Any], raw: dict[str, Any], setup: dict[str, Any]) -> str:
    methods = summary["methods"]

    def cell(method: str, group: str, metric: str, spec: str, scale: float = 1.0) -> str:
        s = methods[method].get(group, {}).get(metric)
        if s is None or s["n"] == 0:
            return "-"
        text = format(s["mean"] * scale, spec)
        return f"{text} ± {s['se'] * scale:{spec}}" if metric == "psnr" else text

    def name(method: str) -> str:
        return f"*{method}*" if method in ORACLES else method

    counts = {g: methods[ESTIMATED][g]["psnr"]["n"] for g in GROUPS if g in methods[ESTIMATED]}
    kinds = {k: raw["kind"].count(k) for k in KINDS if k in raw["kind"]}
    est = raw["estimators"]
    lines = [
        f"Transfer to an independent renderer: {setup['scenes']} Mitsuba 3 evaluation scenes "
        f"({', '.join(f'{k} {n}' for k, n in kinds.items())}; {setup['size']}, "
        f"{setup['spp']} spp, maps version {setup['maps_version']}) relit to their known "
        f"lighting change (a lamp indoors, a sun outdoors) and compared with the exact path-"
        f"traced render. Estimators: {setup['weights']}. Command: `{setup['command']}`.", "",
        "PSNR in dB (± s.e. over scenes), SSIM, and the high-frequency energy of the error "
        f"(x1e-4; sigma {HF_SIGMA:g} px) over all pixels and where the estimated normals are "
        f">{WRONG_DEG:g} deg off ({100 * est['wrong_normals_share']:.0f}% of valid pixels); "
        "oracles in italics see the target.", "",
        "| method | " + " | ".join(f"PSNR {g} ({counts.get(g, 0)})" for g in GROUPS)
        + " | SSIM | HF error | HF error where wrong |",
        "|---|" + "---|" * (len(GROUPS) + 3)]
    for method in METHODS:
        lines.append(f"| {name(method)} | "
                     + " | ".join(cell(method, g, "psnr", ".1f") for g in GROUPS)
                     + f" | {cell(method, 'all', 'ssim', '.3f')}"
                     + f" | {cell(method, 'all', 'hf_all', '.2f', 1e4)}"
                     + f" | {cell(method, 'all', 'hf_wrong', '.2f', 1e4)} |")
    rec = summary["recovered"]
    lines += ["", "Recovered share of the true scene's gain over the best global gain, "
              "(a - c) / (b - c) of mean PSNR: "
              + ", ".join(f"{g} **{100 * rec[g]:.0f}%**" if g == "all" else
                          f"{g} {100 * rec[g]:.0f}%" for g in GROUPS if g in rec)
              + "; with true maps put in (all scenes): "
              + ", ".join(f"{m.replace('estimated scene with ', '')} {100 * v:.0f}%"
                          for m, v in summary["recovered_swaps"].items()) + ".", "",
              "By scene kind (PSNR; recovered share):", "",
              "| kind | scenes | (a) estimated | (b) true | (c) best global gain | recovered |",
              "|---|---|---|---|---|---|"]
    for kind in KINDS:
        if kind in methods[ESTIMATED]:
            lines.append(f"| {kind} | {methods[ESTIMATED][kind]['psnr']['n']} | "
                         + " | ".join(cell(m, kind, "psnr", ".1f") for m in (ESTIMATED, TRUE, GAIN))
                         + f" | {100 * rec[kind]:.0f}% |")
    lines += ["", "Estimators on these scenes (valid pixels): normals median "
              f"**{est['normals_median_deg']:.1f} deg**, within 11.25 deg "
              f"{est['normals_within_11_25']:.3f}, depth AbsRel after scale and shift "
              f"{est['depth_absrel_aligned']:.3f}, albedo si-MSE {est['albedo_si_mse']:.4f}; "
              f"estimation {est['estimate_ms_per_image']:.0f} ms/image at this size."]
    if "sky_recall" in est:
        lines += ["", "Pixels without a surface (sky, void; "
                  f"{100 * est['true_sky_share']:.1f}% of all pixels): the estimate marks "
                  f"{100 * est['sky_recall']:.0f}% of them (recall), and "
                  f"{100 * est['sky_precision']:.0f}% of what it marks is sky (precision); "
                  "relights keep the marked pixels as they are."]
    if "spearman_error_vs_distrust" in est:
        lines += ["", "The mirror confidence flags the normals' errors: Spearman "
                  f"{est['spearman_error_vs_distrust']:.2f} between the error and 1 - "
                  "confidence; normals median "
                  f"{est['normals_median_least_confident_quarter']:.1f} deg on the least "
                  f"confident quarter of pixels, {est['normals_median_rest']:.1f} deg on the rest."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=DEFAULT_DATA, help="shard folder (--relight)")
    parser.add_argument("--weights", default=None,
                        help="folder with bundled_depth/bundled_intrinsics.safetensors "
                             "(default: the bundled estimators)")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--name", default="transfer_eval", help="output file stem")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    raw = measure(args.data, args.weights)
    summary = tables(raw)
    manifest = read_manifest(args.data)
    command = "python benchmarks/transfer_eval.py " + " ".join(
        argv if argv is not None else sys.argv[1:])
    setup = {"data": str(args.data), "scenes": len(raw["seed"]),
             "size": "x".join(str(s) for s in manifest.get("size", [])),
             "spp": manifest.get("spp"), "maps_version": manifest.get("maps_version", 1),
             "weights": args.weights or "bundled (physlit_aug/assets)",
             "command": command.strip(), "seconds": round(time.perf_counter() - start, 1)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"setup": setup, "summary": summary, "raw": raw}
    (out / f"{args.name}.json").write_text(json.dumps(report, indent=1) + "\n")
    text = markdown(summary, raw, setup)
    (out / f"{args.name}.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main()
