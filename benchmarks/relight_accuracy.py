"""Relight accuracy against ground truth: is a relit image what the room shows under the new light?

    python benchmarks/relight_accuracy.py [--rooms 48] [--size 128] [--out benchmarks/results]

Held-out procedural rooms (seeds from :data:`SEED_OFFSET`, far from the estimators' training
seeds) under an overcast sky are relit at every severity, one draw per room and severity. The
reference is the renderer's exact image of the same room under its true lighting changed by the
same draw: rotation, exposure, colour temperature and ambient applied to the true environment,
the same lamp and sun, the same auto-exposure, and the renderer's ray-traced shadows (a sun only
enters through the window). Compared in one run, on the same rooms and draws:

* **ours, estimated scene**: ``PhysicsRelight``'s default estimators (what users get); the draw
  is made on the estimated scene with the same seed, so the lamp's anchor pixel, its depth
  fraction, the lights' power shares and every angle are the same numbers;
* **ours, true scene**: the same relight from the room's true depth, normals and albedo;
* the same two with the image's own lighting fitted without the smoothness prior
  (``fit_lighting(..., smoothness=0)``, passed as ``base``: the fit of earlier releases);
* diagnostics (:data:`HYBRIDS`): the estimated scene with the true normals, or with the true
  albedo, put in (where the gap to the true scene comes from);
* **unchanged**: the input image;
* oracles that *see the reference* (no augmentation can): the best global gain per channel (all
  an exposure / white-balance jitter can do), the best smooth gain field per channel (a quadratic
  polynomial in x and y, fitted by least squares in linear RGB: it contains the linear and
  corner gradients of albumentations' ``Illumination``), and our estimated-scene relight followed
  by the best global gain (its spatial error alone).

Reported: PSNR (sRGB, in [0, 1]) and SSIM to the exact render, mean over rooms with the
standard error, per severity; and, pooled over severities, split by the lights the draw added
(a lamp without a sun, a sun, neither): where geometry and shadows matter most. Then, on
``skimage.data`` photos (no ground truth), what the smoothness prior of the fit changes there
(:func:`photo_fits`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import kornia
import torch
from torch import Tensor

from physlit_aug.ground_truth import render_relit
from physlit_aug.lighting import ambient_floor, mean_sh_basis, sample_relight_params
from physlit_aug.metrics import psnr
from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.shading import diffuse_shading
from physlit_aug.relighting import FIT_SMOOTHNESS, fit_lighting
from physlit_aug.scenes import RoomRender, lighting_preset, render_room, sample_rooms
from physlit_aug.transforms import PhysicsRelight

SEED_OFFSET = 3_000_000
"""First room seed (the estimators trained on seeds 0..255 and chose on 500000..500015)."""
SEVERITIES = (1, 2, 3, 4, 5)
METHODS = ("ours, estimated scene", "ours, true scene",
           "ours, estimated scene, unsmoothed fit", "ours, true scene, unsmoothed fit",
           "ours, estimated scene with the true normals",
           "ours, estimated scene with the true albedo",
           "unchanged", "oracle: best global gain", "oracle: best quadratic gain field",
           "ours, estimated scene + oracle global gain")
ORACLES = frozenset(("oracle: best global gain", "oracle: best quadratic gain field",
                     "ours, estimated scene + oracle global gain"))
HYBRIDS = {"estimated scene with the true normals": ("normals",),
           "estimated scene with the true albedo": ("albedo",)}
"""Diagnostic scenes: the estimated scene with these fields of the true one (which estimate
the gap to the true scene comes from)."""
LIGHT_GROUPS = ("lamp, no sun", "sun", "neither")


def gain_basis(height: int, width: int, order: int, like: Tensor) -> Tensor:
    """Monomials ``x^i y^j`` with ``i + j <= order`` over ``[-1, 1]^2``, ``(P, H*W)``."""
    y, x = torch.meshgrid(torch.linspace(-1.0, 1.0, height, dtype=like.dtype),
                          torch.linspace(-1.0, 1.0, width, dtype=like.dtype), indexing="ij")
    terms = [x**i * y**j for i in range(order + 1) for j in range(order + 1 - i)]
    return torch.stack(terms).reshape(len(terms), -1).to(like.device)


def fit_gain_field(source: Tensor, target: Tensor, order: int) -> Tensor:
    """Least-squares gain field ``G`` (a polynomial of ``order`` in x, y, one per image and
    channel) minimising ``||G * source - target||^2`` over linear ``(B,3,H,W)`` images; returns
    ``G * source`` (order 0: one gain per channel)."""
    batch, channels, height, width = source.shape
    basis = gain_basis(height, width, order, source.double())  # (P, N)
    s = source.double().reshape(batch, channels, 1, -1)
    design = (basis * s).transpose(-1, -2)  # (B, C, N, P)
    t = target.double().reshape(batch, channels, -1, 1)
    coef = torch.linalg.lstsq(design, t).solution  # (B, C, P, 1)
    return (design @ coef).reshape(source.shape).to(source.dtype)


def ssim(a: Tensor, b: Tensor) -> Tensor:
    """Per-image SSIM (11-px Gaussian window, kornia)."""
    return kornia.metrics.ssim(a, b, window_size=11).mean(dim=(1, 2, 3))


def relit_by_method(image: Tensor, ours: dict[str, Tensor], exact: Tensor) -> dict[str, Tensor]:
    """Every method's output (sRGB ``(B,3,H,W)``) for one batch of draws, given ours."""
    source, target = srgb_to_linear(image), srgb_to_linear(exact)
    estimated = ours["ours, estimated scene"]
    return {
        **ours,
        "unchanged": image,
        "oracle: best global gain": linear_to_srgb_clipped(fit_gain_field(source, target, 0)),
        "oracle: best quadratic gain field":
            linear_to_srgb_clipped(fit_gain_field(source, target, 2)),
        "ours, estimated scene + oracle global gain":
            linear_to_srgb_clipped(fit_gain_field(srgb_to_linear(estimated), target, 0)),
    }


def measure(n: int, size: int, log: Callable[[str], None] = print,
            seed_offset: int = SEED_OFFSET) -> dict[str, object]:
    rooms = sample_rooms(list(range(seed_offset, seed_offset + n)), size=size)
    lighting, _ = lighting_preset(rooms, "overcast", torch.Generator().manual_seed(0))
    # The overcast preset's lamps and sun are off: its environment alone lights the rooms, all
    # that the transform's new lighting keeps of an image's own (see render_relit).
    original = render_room(rooms, lighting)
    image, true_scene = original.image_srgb, original.image_scene
    transform = PhysicsRelight()
    with torch.no_grad():
        start = time.perf_counter()
        estimated_scene = transform.estimate_scene(image)
        log(f"estimated {n} scenes in {time.perf_counter() - start:.1f} s")
        # One context per method: its scene and the image's own lighting it starts from.
        scenes = {"estimated scene": estimated_scene, "true scene": true_scene}
        contexts = {}
        for name, scene in scenes.items():
            contexts[f"ours, {name}"] = (name, transform.prepare(image, scene))
            plain = fit_lighting(image, scene, smoothness=0.0)
            contexts[f"ours, {name}, unsmoothed fit"] = (name, transform.prepare(image, scene,
                                                                                  base=plain))
        for name, fields in HYBRIDS.items():
            scenes[name] = dataclasses.replace(
                estimated_scene, **{field: getattr(true_scene, field) for field in fields})
            contexts[f"ours, {name}"] = (name, transform.prepare(image, scenes[name]))
    per_image: dict[str, dict[str, list[float]]] = {m: {"psnr": [], "ssim": []} for m in METHODS}
    lamp_flags: list[bool] = []
    sun_flags: list[bool] = []
    severity_of: list[int] = []
    for severity in SEVERITIES:
        with torch.no_grad():
            draws = {name: sample_relight_params(scene, severity,
                                                 torch.Generator().manual_seed(severity))
                     for name, scene in scenes.items()}
            params = draws["true scene"]
            ours = {method: transform.transform(image, scenes[name], draws[name], context=context)
                    for method, (name, context) in contexts.items()}
            exact = render_relit(rooms, original, params).image_srgb
        for method, out in relit_by_method(image, ours, exact).items():
            per_image[method]["psnr"] += psnr(out, exact).tolist()
            per_image[method]["ssim"] += ssim(out, exact).tolist()
        lamp_flags += params.lamp_on.tolist()
        sun_flags += params.sun_on.tolist()
        severity_of += [severity] * n
        log(f"severity {severity}: " + ", ".join(
            f"{m} {sum(per_image[m]['psnr'][-n:]) / n:.1f} dB" for m in METHODS[:5]))
    return {"per_image": per_image, "lamp": lamp_flags, "sun": sun_flags, "severity": severity_of,
            "fit_error": fit_errors(original)}


def fit_errors(original: RoomRender) -> dict[str, float]:
    """How far the floored fit of each room's own lighting (from its true scene, as the
    transform's context holds it) is from the true environment's shading of the view: mean
    absolute difference over the mean, averaged over rooms; for the fit without and with the
    smoothness prior, and for the true environment floored alike (what the floor alone does)."""
    scene = original.image_scene
    mean_basis = mean_sh_basis(scene)
    truth = Lighting(sh=original.exposed_lighting().sh)
    true = diffuse_shading(scene.normals, truth)
    lightings = {"unsmoothed": fit_lighting(original.image_srgb, scene, smoothness=0.0),
                 "default": fit_lighting(original.image_srgb, scene, smoothness=FIT_SMOOTHNESS),
                 "true environment": truth}
    errors = {}
    for name, lighting in lightings.items():
        shading = diffuse_shading(scene.normals, ambient_floor(lighting, mean_basis))
        error = (shading - true).abs().mean(dim=(1, 2, 3)) / true.mean(dim=(1, 2, 3))
        errors[name] = float(error.mean())
    return errors


PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "camera")
"""``skimage.data`` photos for the fit check (no ground truth; ``camera`` is grey)."""


def photo_fits(max_side: int = 256) -> dict[str, dict[str, float]]:
    """On photos, per fit (``smoothness`` 0 and the default): how much of the observed shading
    (linear image over estimated albedo) the fitted environment leaves unexplained (mean
    absolute residual over the mean), and how much uniform light the ambient floor then adds
    (share of the view's mean shading): light the image does not show, which dims every
    change the relight makes."""
    import skimage.data
    import torch.nn.functional as F

    from physlit_aug.lighting import ambient_floor, mean_sh_basis
    from physlit_aug.physics.color import luminance
    from physlit_aug.physics.shading import diffuse_shading
    from physlit_aug.relighting import FIT_SMOOTHNESS

    transform = PhysicsRelight()
    rows: dict[str, dict[str, float]] = {}
    for name in PHOTOS:
        array = getattr(skimage.data, name)()
        array = array[..., None].repeat(3, axis=-1) if array.ndim == 2 else array[..., :3]
        image = torch.from_numpy(array.copy()).permute(2, 0, 1)[None].float() / 255.0
        scale = max_side / max(image.shape[-2:])
        if scale < 1.0:
            image = F.interpolate(image, scale_factor=scale, mode="area").clamp(0.0, 1.0)
        with torch.no_grad():
            scene = transform.estimate_scene(image)
            mean_basis = mean_sh_basis(scene)
            observed = srgb_to_linear(image) / scene.albedo.clamp_min(0.03)
            row: dict[str, float] = {}
            for label, smoothness in (("unsmoothed", 0.0), ("default", FIT_SMOOTHNESS)):
                fit = fit_lighting(image, scene, smoothness=smoothness)
                floored = ambient_floor(fit, mean_basis)
                fitted = diffuse_shading(scene.normals, fit)
                row[f"{label}_residual"] = float((fitted - observed).abs().mean()
                                                 / observed.mean())
                before = luminance(fitted, dim=1).mean()
                after = luminance(diffuse_shading(scene.normals, floored), dim=1).mean()
                row[f"{label}_floor_share"] = float((after - before) / after)
        rows[name] = row
    return rows


def photos_markdown(rows: dict[str, dict[str, float]]) -> str:
    lines = ["On `skimage.data` photos (longer side 256, default estimators; no ground truth): "
             "the fitted environment's residual against the observed shading (image over "
             "estimated albedo), and the share of the view's shading the ambient floor then "
             "adds as uniform light, without and with the smoothness prior:", "",
             "| photo | residual, unsmoothed | floor share, unsmoothed | residual, default | "
             "floor share, default |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['unsmoothed_residual']:.2f} | "
                     f"{r['unsmoothed_floor_share']:.2f} | {r['default_residual']:.2f} | "
                     f"{r['default_floor_share']:.2f} |")
    return "\n".join(lines) + "\n"


def summarise(values: list[float]) -> dict[str, float]:
    t = torch.tensor(values, dtype=torch.float64)
    error = float(t.std() / len(values) ** 0.5) if len(values) > 1 else 0.0
    return {"mean": float(t.mean()), "se": error, "n": len(values)}


def tables(raw: dict[str, object]) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """``{method: {group: {metric: summary}}}``, groups ``severity 1``.. ``all``, and by the
    lights the draw added: ``lamp, no sun``, ``sun``, ``neither``."""
    per_image: dict[str, dict[str, list[float]]] = raw["per_image"]  # type: ignore[assignment]
    severity_of: list[int] = raw["severity"]  # type: ignore[assignment]
    lamp: list[bool] = raw["lamp"]  # type: ignore[assignment]
    sun: list[bool] = raw["sun"]  # type: ignore[assignment]
    groups: dict[str, list[bool]] = {f"severity {s}": [v == s for v in severity_of]
                                     for s in SEVERITIES}
    groups["all"] = [True] * len(severity_of)
    groups["lamp, no sun"] = [a and not b for a, b in zip(lamp, sun, strict=True)]
    groups["sun"] = list(sun)
    groups["neither"] = [not (a or b) for a, b in zip(lamp, sun, strict=True)]
    out: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for method, metrics in per_image.items():
        out[method] = {}
        for group, keep in groups.items():
            if any(keep):
                out[method][group] = {
                    metric: summarise([v for v, k in zip(values, keep, strict=True) if k])
                    for metric, values in metrics.items()}
    return out


def markdown(summary: dict[str, dict[str, dict[str, dict[str, float]]]], n: int,
             size: int, fit_error: dict[str, float]) -> str:
    def cell(method: str, group: str, metric: str = "psnr") -> str:
        s = summary[method].get(group)
        if s is None:
            return "-"
        value = s[metric]
        return (f"{value['mean']:.1f} ± {value['se']:.1f}" if metric == "psnr"
                else f"{value['mean']:.3f}")

    def name(method: str) -> str:
        return f"*{method}*" if method in ORACLES else method

    counts = {group: summary[METHODS[0]].get(group, {}).get("psnr", {}).get("n", 0)
              for group in LIGHT_GROUPS}
    lines = [f"Relight accuracy against the exact render of the same change: {n} held-out rooms "
             f"at {size}x{size}, one draw per room and severity "
             "(`python benchmarks/relight_accuracy.py`). PSNR in dB (± s.e. over rooms); "
             "oracles in italics see the reference.", "",
             "| method | " + " | ".join(f"s{s}" for s in SEVERITIES)
             + " | all | SSIM (all) |", "|---|" + "---|" * (len(SEVERITIES) + 2)]
    for method in METHODS:
        lines.append(f"| {name(method)} | "
                     + " | ".join(cell(method, f"severity {s}") for s in SEVERITIES)
                     + f" | {cell(method, 'all')} | {cell(method, 'all', 'ssim')} |")
    lines += ["", "Pooled over severities, by the lights the draw added ("
              + ", ".join(f"{group}: {counts[group]} draws" for group in LIGHT_GROUPS) + "):",
              "", "| method | " + " | ".join(f"{g}: PSNR | SSIM" for g in LIGHT_GROUPS) + " |",
              "|---|" + "---|---|" * len(LIGHT_GROUPS)]
    for method in METHODS:
        lines.append(f"| {name(method)} | " + " | ".join(
            f"{cell(method, group)} | {cell(method, group, 'ssim')}" for group in LIGHT_GROUPS)
            + " |")
    lines += ["", "The image's own lighting as the relight starts from it (fitted from the true "
              "scene, then floored): mean absolute difference to the true environment's shading "
              "of the view, over its mean, averaged over rooms: "
              + ", ".join(f"{name} {value:.2f}" for name, value in fit_error.items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rooms", type=int, default=48)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed-offset", type=int, default=SEED_OFFSET,
                        help="first room seed (FIT_SMOOTHNESS was chosen on 4000000+)")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--no-photos", action="store_true",
                        help="skip the fit check on skimage.data photos")
    args = parser.parse_args(argv)
    if args.rooms < 2 or args.size < 32:
        parser.error("--rooms must be >= 2 and --size >= 32")
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    raw = measure(args.rooms, args.size, seed_offset=args.seed_offset)
    summary = tables(raw)
    photos = {} if args.no_photos else photo_fits()
    report = {"setup": {"rooms": args.rooms, "size": args.size, "seed_offset": args.seed_offset,
                        "lighting": "overcast", "severities": list(SEVERITIES),
                        "seconds": round(time.perf_counter() - start, 1)},
              "summary": summary, "photos": photos, "per_image": raw}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "relight_accuracy.json").write_text(json.dumps(report, indent=1) + "\n")
    text = markdown(summary, args.rooms, args.size, raw["fit_error"])  # type: ignore[arg-type]
    if photos:
        text += "\n" + photos_markdown(photos)
    (out / "relight_accuracy.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main()
