"""Generate the README figures and tables under docs/ (run from the repository root).

    python docs/make_figures.py            # all outputs (a few minutes on one CPU core)
    python docs/make_figures.py --only table imagenet_c

Outputs:

* ``docs/figures/rooms_severities.png``: procedural rooms relit by ``PhysicsRelight`` at
  severities 1..5, from the estimated scene (what users get) and from the true scene, next to
  the exact render of the room's true lighting changed by the same parameters (the renderer's
  ray-traced shadows; a sun only enters through the window);
* ``docs/figures/photos_severities.png``: ``skimage.data`` photos (astronaut, coffee, chelsea)
  at severities 1..5 with ``PhysicsRelight``'s default estimators;
* ``docs/figures/photos_lights.png``: the same photos and ``stereo_motorcycle`` with one lamp or
  one sun added (left or right), with the estimated normals and the mirror confidence;
* ``docs/severity_table.md``: the severity levels (:data:`physlit_aug.lighting.SEVERITY_LEVELS`)
  as a markdown table (also printed);
* ``docs/figures/imagenet_c_vs_physics.png``, ``docs/imagenet_c_comparison.md`` and ``.json``:
  ImageNet-C brightness (Hendrycks & Dietterich 2019) against our severities on the same photo,
  with measured luminance statistics per severity;
* ``docs/figures/robustness_study.png``: the plot of ``benchmarks/results/robustness_study.json``
  (written by ``examples/robustness_study.py``), when that file exists.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import kornia
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

import physlit_aug as pa
from physlit_aug.ground_truth import render_relit
from physlit_aug.lighting import (
    SEVERITY_LEVELS,
    RelightParams,
    sample_relight_params,
)
from physlit_aug.lighting.sampling import DRAWS
from physlit_aug.physics.color import luminance, srgb_to_linear
from physlit_aug.physics.lights import Lighting
from physlit_aug.scenes import lighting_preset, render_room, sample_rooms

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
FIGURES = DOCS / "figures"
SEVERITIES = (1, 2, 3, 4, 5)
PHOTOS = ("astronaut", "coffee", "chelsea")
PHOTO_MAX_SIDE = 256
"""Photos are downscaled to this longer side before relighting (figures stay small)."""
ROOM_SEEDS = (3_000_003, 3_000_011)
"""Rooms the estimators never trained on (their training seeds are 0..255)."""
ROOM_SIZE = 128
IMAGENET_C_BRIGHTNESS = (0.1, 0.2, 0.3, 0.4, 0.5)
"""ImageNet-C ``brightness`` constants ``c`` for severities 1..5 (Hendrycks & Dietterich 2019)."""
DRAWS_PER_SEVERITY = 4
"""Draws of our relighting per photo and severity in the measured statistics."""
MAX_PNG_BYTES = 400_000
DPI = 100


# ---------------------------------------------------------------------------------------------
# Corruptions and statistics


def imagenet_c_brightness(image: Tensor, severity: int) -> Tensor:
    """ImageNet-C ``brightness``: add ``c`` to the HSV value channel, clip, back to RGB.

    ``c = (0.1, 0.2, 0.3, 0.4, 0.5)[severity - 1]`` (Hendrycks & Dietterich, "Benchmarking
    Neural Network Robustness to Common Corruptions and Perturbations", ICLR 2019); our own
    implementation with kornia's HSV conversion, on sRGB values as in the original.

    Shape:
        ``(B,3,H,W)`` sRGB in [0, 1] -> same.

    Example:
        >>> grey = torch.full((1, 3, 2, 2), 0.5)
        >>> float(imagenet_c_brightness(grey, 1)[0, 0, 0, 0])  # V: 0.5 + 0.1
        0.6000000238418579
    """
    if severity not in SEVERITIES:
        raise ValueError(f"severity must be in 1..5, got {severity!r}")
    hsv = kornia.color.rgb_to_hsv(image)
    value = (hsv[:, 2:3] + IMAGENET_C_BRIGHTNESS[severity - 1]).clamp(0.0, 1.0)
    return kornia.color.hsv_to_rgb(torch.cat([hsv[:, :2], value], dim=1)).clamp(0.0, 1.0)


@dataclass(frozen=True)
class ChangeStats:
    """How an image's linear luminance changed (means over images and draws).

    Attributes:
        mean_abs_change: ``mean |Y' - Y|`` of linear luminance (image units, 1 = white).
        gain_r2: fraction of the change a single global gain explains:
            ``1 - sum (Y' - g Y)^2 / sum (Y' - Y)^2`` with the least-squares
            ``g = sum Y Y' / sum Y^2`` (1: a pure exposure change; 0: no better than g = 1).
        dark_lift: mean change of the darkest 10% of pixels (by original luminance) divided by
            the mean change of all pixels, both signed: 1 for an additive offset, the original's
            dark-to-mean luminance ratio (small) for a gain, above 1 when blacks lift most.
    """

    mean_abs_change: float
    gain_r2: float
    dark_lift: float


def change_stats(before: Tensor, after: Tensor) -> ChangeStats:
    """:class:`ChangeStats` of sRGB ``(B,3,H,W)`` images ``before -> after`` (averaged over B).

    Example:
        >>> x = torch.rand(1, 3, 8, 8) * 0.5
        >>> lin = srgb_to_linear(x)
        >>> from physlit_aug.physics.color import linear_to_srgb
        >>> s = change_stats(x, linear_to_srgb(lin * 1.5))  # a pure gain
        >>> round(s.gain_r2, 3)
        1.0
    """
    y0 = luminance(srgb_to_linear(before), dim=1).flatten(1).double()
    y1 = luminance(srgb_to_linear(after), dim=1).flatten(1).double()
    change = y1 - y0
    gain = (y0 * y1).sum(1) / (y0 * y0).sum(1).clamp_min(1e-12)
    residual = ((y1 - gain[:, None] * y0) ** 2).sum(1)
    r2 = 1.0 - residual / (change**2).sum(1).clamp_min(1e-12)
    dark = y0 <= y0.quantile(0.1, dim=1, keepdim=True)
    dark_change = (change * dark).sum(1) / dark.sum(1)
    lift = dark_change / change.mean(1).abs().clamp_min(1e-12) * change.mean(1).sign()
    return ChangeStats(mean_abs_change=float(change.abs().mean()), gain_r2=float(r2.mean()),
                       dark_lift=float(lift.mean()))


def load_photo(name: str, max_side: int = PHOTO_MAX_SIDE) -> Tensor:
    """A ``skimage.data`` photo as sRGB ``(1,3,H,W)`` float, longer side at most ``max_side``
    (of a stereo pair such as ``stereo_motorcycle``, the left view)."""
    import skimage.data

    array = getattr(skimage.data, name)()
    if isinstance(array, tuple):
        array = array[0]
    image = torch.from_numpy(np.ascontiguousarray(array[..., :3])).permute(2, 0, 1)[None]
    image = image.float() / 255.0
    scale = max_side / max(image.shape[-2:])
    if scale < 1.0:
        size = (round(image.shape[-2] * scale), round(image.shape[-1] * scale))
        image = F.interpolate(image, size=size, mode="area")
    return image.clamp(0.0, 1.0)


@torch.no_grad()
def relit_severities(transform: pa.PhysicsRelight, image: Tensor, seed: int,
                     scene: pa.SceneEstimate | None = None,
                     draws: list[RelightParams] | None = None) -> list[Tensor]:
    """One relit copy of a ``(1,3,H,W)`` image per severity 1..5, ``[(3,H,W)] * 5``.

    The scene is estimated once with ``transform``'s estimators (unless given); the draw of
    severity ``s`` comes from a generator seeded with ``(seed, s)`` and is appended to
    ``draws`` when a list is given.
    """
    scene = transform.estimate_scene(image) if scene is None else scene
    context = transform.prepare(image, scene)
    out = []
    for severity in SEVERITIES:
        generator = torch.Generator().manual_seed(1000 * seed + severity)
        params = sample_relight_params(scene, severity, generator)
        if draws is not None:
            draws.append(params)
        out.append(transform.transform(image, scene, params, context=context)[0])
    return out


def describe_draw(params: RelightParams) -> str:
    """A draw of one image in words: ``+1.8 stops, +1.2 ambient stops, a lamp and a sun``."""
    values = params.as_dict()
    parts = [f"{values['stops'][0]:+.1f} stops", f"{values['ambient_stops'][0]:+.1f} ambient "
             f"stops", f"{values['azimuth_deg'][0]:+.0f} deg rotation",
             f"{values['mired_shift'][0]:+.0f} mireds"]
    lights = [name for name, on in (("a lamp", values["lamp_on"][0]),
                                    ("a sun", values["sun_on"][0])) if on]
    return ", ".join(parts) + (" and " + " and ".join(lights) + " added" if lights else "")


# ---------------------------------------------------------------------------------------------
# Figures


def to_numpy(image: Tensor) -> np.ndarray:
    return image.clamp(0, 1).permute(1, 2, 0).cpu().numpy()


def image_grid(rows: Sequence[Sequence[Tensor]], row_labels: Sequence[str],
               column_labels: Sequence[str], path: Path, cell_inches: float = 1.25,
               title: str | None = None) -> None:
    """Save a labelled grid of ``(3,H,W)`` images as PNG (checked against the size limit)."""
    height, width = rows[0][0].shape[-2:]
    aspect = height / width
    figure, axes = plt.subplots(len(rows), len(rows[0]), squeeze=False,
                                figsize=(cell_inches * len(rows[0]) + 1.3,
                                         cell_inches * aspect * len(rows) + 0.5))
    for r, row in enumerate(rows):
        for c, image in enumerate(row):
            axis = axes[r][c]
            axis.imshow(to_numpy(image), interpolation="nearest")
            axis.set_xticks([])
            axis.set_yticks([])
            if r == 0:
                axis.set_title(column_labels[c], fontsize=8)
            if c == 0:
                axis.set_ylabel(row_labels[r], fontsize=7, rotation=0, ha="right", va="center")
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout(pad=0.3, w_pad=0.1, h_pad=0.2,
                        rect=(0.0, 0.0, 1.0, 1.0 - 0.35 / figure.get_figheight()))
    save_png(figure, path)


def save_png(figure: plt.Figure, path: Path) -> None:
    """Save a figure as a palette PNG (256 colours: a third of the bytes of full RGB)."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    figure.savefig(buffer, dpi=DPI, format="png")
    plt.close(figure)
    buffer.seek(0)
    with Image.open(buffer) as image:
        palette = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                                dither=Image.Dither.NONE)
    palette.save(path, optimize=True)
    size = path.stat().st_size
    if size > MAX_PNG_BYTES:
        raise RuntimeError(f"{path} is {size} bytes, over the {MAX_PNG_BYTES} byte limit")
    print(f"wrote {path.relative_to(ROOT)} ({size // 1000} KB)")


def rooms_figure(path: Path) -> None:
    """Rooms at severities 1..5: ours from the estimated scene (what users get), ours from the
    true scene, and the exact render of the room under its true lighting changed by the same
    parameters (the same draws in all three rows): rotation, exposure, colour temperature and
    ambient applied to the renderer's own environment, the same lamp and sun added, the same
    auto-exposure, with the renderer's ray-traced shadows (a sun only enters through the
    window)."""
    rooms = sample_rooms(list(ROOM_SEEDS), size=ROOM_SIZE)
    lighting, _ = lighting_preset(rooms, "overcast", torch.Generator().manual_seed(0))
    transform = pa.PhysicsRelight()
    rows: list[list[Tensor]] = []
    labels: list[str] = []
    for b in range(rooms.batch_size):
        room = rooms.select(b)
        # The overcast preset's lamps and sun are off: its environment alone lights the room.
        single = render_room(room, Lighting(sh=lighting.sh[b:b + 1]))
        image, true_scene = single.image_srgb, single.image_scene
        # The same draws (one seed per severity) on both scenes: the same angles, stops,
        # mireds, lamp anchor pixel and light shares, placed in each scene's own geometry.
        estimated_row = [image[0], *relit_severities(transform, image, seed=b)]
        draws: list[RelightParams] = []
        true_row = [image[0], *relit_severities(transform, image, seed=b, scene=true_scene,
                                                draws=draws)]
        with torch.no_grad():
            exact_row = [image[0], *(render_relit(room, single, params).image_srgb[0]
                                     for params in draws)]
        rows += [estimated_row, true_row, exact_row]
        labels += [f"held-out\nroom {b + 1}:\nours,\nestimated\nscene", "ours,\ntrue scene",
                   "exact render,\ntrue light,\nsame change"]
    image_grid(rows, labels, ["original", *[f"severity {s}" for s in SEVERITIES]], path,
               title="PhysicsRelight on procedural rooms vs the exact render of the same change")


def photos_figure(path: Path) -> None:
    """skimage photos at severities 1..5 with the default estimators."""
    transform = pa.PhysicsRelight()
    rows = []
    for index, name in enumerate(PHOTOS):
        image = load_photo(name)
        rows.append([image[0], *relit_severities(transform, image, seed=index)])
    image_grid(rows, list(PHOTOS), ["original", *[f"severity {s}" for s in SEVERITIES]], path,
               cell_inches=1.4, title="PhysicsRelight (default estimators) on skimage.data photos")


LIGHT_PHOTOS = ("astronaut", "coffee", "chelsea", "stereo_motorcycle")
LIGHTS = {"lamp, left": dict(lamp=0.12), "lamp, right": dict(lamp=0.88),
          "sun from the left": dict(sun=0.25), "sun from the right": dict(sun=0.75)}
"""The figure's added lights: a lamp at 12% or 88% of the width (a third of the way down, in
front of the surface seen there), a sun 40 deg high from the left or right (azimuth -90 / +90
deg), each with the severity-5 share of the view's light and nothing else changed."""


def added_light(scene: pa.SceneEstimate, lamp: float | None = None,
                sun: float | None = None) -> RelightParams:
    """One added lamp (at ``lamp`` of the width) or sun (azimuth ``sun`` of the full circle),
    placed and sized by the library's sampler at severity 5 (:func:`sample_relight_params`
    with fixed numbers) and nothing else changed: no rotation, exposure, colour or ambient."""
    numbers = torch.full((1, DRAWS), 0.5)
    numbers[0, 0] = 0.0  # applied
    numbers[0, 11] = 0.0 if lamp is not None else 1.0  # lamp on / off
    numbers[0, 12] = lamp if lamp is not None else 0.5  # its pixel column
    numbers[0, 13] = 0.45  # its row: a third of the way down
    numbers[0, 16] = numbers[0, 21] = 1.0  # the full share of the view's light
    numbers[0, 17] = 0.0 if sun is not None else 1.0  # sun on / off
    numbers[0, 19] = sun if sun is not None else 0.5
    params = sample_relight_params(scene, 5, None, uniforms=numbers)
    zero = torch.zeros_like(params.stops)
    return replace(params, azimuth_deg=zero, elevation_deg=zero, stops=zero,
                   mired_shift=zero, ambient_stops=zero)


def normals_rgb(normals: Tensor) -> Tensor:
    """Camera-frame normals as colours: x to red, up (-y) to green, toward the camera (-z)
    to blue."""
    x, y, z = normals.unbind(0)
    return torch.stack([0.5 + 0.5 * x, 0.5 - 0.5 * y, 0.5 - 0.5 * z]).clamp(0.0, 1.0)


@torch.no_grad()
def photos_lights_figure(path: Path) -> None:
    """Real photos with one lamp or one sun added, from the estimated scene, next to the
    estimated normals and the estimate's mirror confidence: the light follows the geometry
    (lit faces turn toward it, shadows fall away from it) where the relight trusts it."""
    transform = pa.PhysicsRelight()
    rows, labels = [], []
    for name in LIGHT_PHOTOS:
        image = load_photo(name)
        scene = transform.estimate_scene(image)
        context = transform.prepare(image, scene)
        confidence = (torch.ones_like(scene.depth[0]) if scene.confidence is None
                      else scene.confidence[0]).expand(3, -1, -1)
        row = [image[0], normals_rgb(scene.normals[0]), confidence]
        for light in LIGHTS.values():
            params = added_light(scene, **light)
            row.append(transform.transform(image, scene, params, context=context)[0])
        rows.append(row)
        labels.append(name.replace("_", "\n"))
    image_grid(rows, labels, ["original", "estimated\nnormals", "confidence", *LIGHTS], path,
               cell_inches=1.4, title="One added light, from the estimated scene: it follows "
               "the geometry (default estimators, skimage.data photos)")


# ---------------------------------------------------------------------------------------------
# Tables and the ImageNet-C comparison


SEVERITY_COLUMNS = (
    ("rotation_deg", "rotate (deg)", "{:g}"),
    ("elevation_deg", "elevation (deg)", "{:g}"),
    ("stops", "exposure (stops)", "{:.2f}"),
    ("mireds", "colour temp. (mireds)", "{:g}"),
    ("ambient_stops", "ambient (stops)", "{:.2f}"),
    ("lamp_probability", "lamp p", "{:.2f}"),
    ("sun_probability", "sun p", "{:.2f}"),
    ("shadow_strength", "shadow strength", "{:.2f}"),
    ("lamp_share", "lamp share", "{:.1f}"),
    ("sun_share", "sun share", "{:.1f}"),
)


def severity_table() -> str:
    """The severity levels as a markdown table, read from :data:`SEVERITY_LEVELS`.

    Example:
        >>> severity_table().splitlines()[2].startswith("| 1 | 30 |")
        True
    """
    names = {f.name for f in fields(next(iter(SEVERITY_LEVELS.values())))}
    missing = names - {c[0] for c in SEVERITY_COLUMNS}
    if missing:
        raise RuntimeError(f"severity fields without a column: {sorted(missing)}")
    lines = ["| severity | " + " | ".join(c[1] for c in SEVERITY_COLUMNS) + " |",
             "|---|" + "---|" * len(SEVERITY_COLUMNS)]
    for severity, level in sorted(SEVERITY_LEVELS.items()):
        cells = [fmt.format(getattr(level, name)) for name, _, fmt in SEVERITY_COLUMNS]
        lines.append(f"| {severity} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


SEVERITY_NOTES = """\
Each magnitude (rotation, elevation, stops, mireds, ambient) is drawn uniformly in
`[0.5, 1] x` the bound with a random sign, so levels are distinct on average and varied within a
level. Rotation turns the image's fitted lighting environment about the camera's vertical, then
horizontal axis. Ambient changes only the uniform (band-0) part of the environment. With
probability *lamp p* a point lamp (inverse-square falloff) is placed inside the room in front of
a visible surface, at least 0.3 x the median scene distance from every surface, and with
probability *sun p* a distant sun is added; *shadow strength* is how dark their shadows are
(1 = black behind an occluder), and the *share* columns size the new light against the image's
own mean irradiance (at the scene's median distance for the lamp), drawn in `[0.5, 1] x` the
share. The colour temperature moves away from D65 by the given mireds (`1e6 / K`), applied as the
ratio of black-body white points (Planck's law). The camera then auto-exposes: the whole new
lighting is scaled so that the view's mean diffuse shading is `2^stops` times the original's, so
*stops* is the exposure change and a lamp or sun makes its part of the room brighter and the rest
darker, not the whole image brighter.
"""


def write_severity_table(path: Path) -> str:
    text = (
        "# Severity levels in physical units\n\n"
        "Generated by `python docs/make_figures.py` from `physlit_aug.lighting.SEVERITY_LEVELS` "
        "(`physlit_aug/lighting/severity.py`).\n\n" + severity_table() + "\n\n" + SEVERITY_NOTES)
    path.write_text(text, encoding="utf-8")
    print(severity_table())
    print(f"wrote {path.relative_to(ROOT)}")
    return text


def imagenet_c_measurements() -> dict[str, dict[int, ChangeStats]]:
    """:class:`ChangeStats` per severity for ImageNet-C brightness and ours, over :data:`PHOTOS`
    (ours: :data:`DRAWS_PER_SEVERITY` draws per photo)."""
    per_method: dict[str, dict[int, list[ChangeStats]]] = {"imagenet_c": {}, "ours": {}}
    transform = pa.PhysicsRelight(severity=3)
    for index, name in enumerate(PHOTOS):
        image = load_photo(name)
        with torch.no_grad():
            scene = transform.estimate_scene(image)
            context = transform.prepare(image, scene)
        for severity in SEVERITIES:
            per_method["imagenet_c"].setdefault(severity, []).append(
                change_stats(image, imagenet_c_brightness(image, severity)))
            generator = torch.Generator().manual_seed(1000 * index + severity)
            for _ in range(DRAWS_PER_SEVERITY):
                with torch.no_grad():
                    params = sample_relight_params(scene, severity, generator)
                    relit = transform.transform(image, scene, params, context=context)
                per_method["ours"].setdefault(severity, []).append(change_stats(image, relit))
    return {method: {s: ChangeStats(*(float(np.mean([getattr(x, f.name) for x in values]))
                                      for f in fields(ChangeStats)))
                     for s, values in table.items()}
            for method, table in per_method.items()}


def imagenet_c_figure(path: Path, photo: str = "chelsea") -> list[str]:
    """The side-by-side figure; returns our draw at each severity in words."""
    image = load_photo(photo)
    transform = pa.PhysicsRelight(severity=3)
    brightness = [imagenet_c_brightness(image, s)[0] for s in SEVERITIES]
    draws: list[RelightParams] = []
    ours = relit_severities(transform, image, seed=7, draws=draws)
    image_grid([[image[0], *brightness], [image[0], *ours]],
               ["ImageNet-C\nbrightness", "ours\n(PhysicsRelight)"],
               ["original", *[f"severity {s}" for s in SEVERITIES]], path, cell_inches=1.45,
               title=f"The same photo ({photo}) at the same severities")
    return [describe_draw(params) for params in draws]


COMPARISON_TEXT = """\
# Our severities against ImageNet-C brightness

Generated by `python docs/make_figures.py` (figure: `docs/figures/imagenet_c_vs_physics.png`).

ImageNet-C's `brightness` corruption (Hendrycks & Dietterich, "Benchmarking Neural Network
Robustness to Common Corruptions and Perturbations", ICLR 2019) converts the sRGB image to HSV,
adds `c = 0.1, 0.2, 0.3, 0.4, 0.5` (severities 1..5) to the value channel, clips and converts
back. We implement it ourselves (`imagenet_c_brightness` in `docs/make_figures.py`, kornia's HSV
conversion); our severities are `physlit_aug.lighting.SEVERITY_LEVELS`
(`docs/severity_table.md`).

![ImageNet-C brightness vs ours](figures/imagenet_c_vs_physics.png)

## Which changes are physical

* **ImageNet-C brightness** is one uniform operation on pixel values: every pixel's value rises
  by the same `c` in sRGB, whatever surface it shows. Dark pixels gain relatively the most, so
  blacks lift toward grey and contrast falls, which no change of the light does (a surface that
  reflects nothing stays black under any light; a brighter light multiplies radiance, it does
  not add a constant). Shading does not change: a shadow stays where it was with the same shape,
  only greyer; no side of an object becomes brighter than another.
* **Ours** changes the light and re-renders the shading through the scene's geometry: the
  environment turns (light comes from another direction, so surfaces facing it brighten and
  others darken), its colour follows a black body (warmer or cooler by a number of mireds),
  exposure is a gain in stops (multiplicative, blacks stay black), and a lamp inside the room
  (inverse-square falloff from a 3D position in front of a visible surface) or a sun can be
  added, casting shadows along the depth map away from the light. Albedo and texture are kept
  (the quotient `I * S'/S` touches only shading). What ours cannot do: light that the estimated
  geometry does not explain (an occluder outside the view, a sun that a closed room would block;
  see `docs/figures/rooms_severities.png`, where the exact render of the same change is shown
  next to ours), and estimation errors of depth and albedo carry into the shading.

## Measured on the same photos

Linear luminance `Y` (Rec. 709 weights on linear RGB) before and after, over the
`skimage.data` photos {photos} (longer side {max_side} px), ours averaged over {draws} draws per
photo and severity:

* **mean abs change**: `mean |Y' - Y|` (1 = white);
* **gain R^2**: the fraction of the change a single global gain explains,
  `1 - sum (Y' - g Y)^2 / sum (Y' - Y)^2` with the least-squares `g`: 1 for a pure exposure
  change, near 0 when the change has nothing to do with one;
* **dark lift**: the mean change of the darkest 10% of pixels over the mean change of all
  pixels (signed): 1 for an additive offset, small for a gain (dark pixels change little).

{table}

{reading}
"""


def comparison_table(stats: dict[str, dict[int, ChangeStats]]) -> str:
    lines = ["| severity | brightness c | brightness: mean abs change | brightness: gain R^2 | "
             "brightness: dark lift | ours: mean abs change | ours: gain R^2 | ours: dark lift |",
             "|---|---|---|---|---|---|---|---|"]
    for severity in SEVERITIES:
        b, o = stats["imagenet_c"][severity], stats["ours"][severity]
        lines.append(f"| {severity} | {IMAGENET_C_BRIGHTNESS[severity - 1]:.1f} | "
                     f"{b.mean_abs_change:.3f} | {b.gain_r2:.2f} | {b.dark_lift:.2f} | "
                     f"{o.mean_abs_change:.3f} | {o.gain_r2:.2f} | {o.dark_lift:.2f} |")
    return "\n".join(lines)


def gain_dark_lift() -> float:
    """The dark lift a pure gain would give on :data:`PHOTOS`: mean over the photos of
    ``mean(Y of the darkest 10%) / mean(Y)``."""
    ratios = []
    for name in PHOTOS:
        y = luminance(srgb_to_linear(load_photo(name)), dim=1).flatten().double()
        ratios.append(float(y[y <= y.quantile(0.1)].mean() / y.mean()))
    return float(np.mean(ratios))


def reading(stats: dict[str, dict[int, ChangeStats]], gain_lift: float,
            figure_draws: Sequence[str]) -> str:
    """The measured contrast between the two corruptions, in words with the numbers."""
    def span(method: str, name: str, digits: int = 2) -> str:
        values = [getattr(stats[method][s], name) for s in SEVERITIES]
        return f"{values[0]:.{digits}f} (severity 1) to {values[-1]:.{digits}f} (severity 5)"

    ours_r2 = [stats["ours"][s].gain_r2 for s in SEVERITIES]
    ours_lift = [stats["ours"][s].dark_lift for s in SEVERITIES]
    return (
        f"Reading. In linear light, most of ImageNet-C brightness is a global gain (gain R^2 "
        f"{span('imagenet_c', 'gain_r2')}, falling as clipping at V = 1 and the black lift "
        f"grow), plus an offset that lifts the dark pixels: their share of the change rises "
        f"{span('imagenet_c', 'dark_lift')}, against {gain_lift:.2f} for a pure gain on these "
        f"photos. Ours leaves blacks where a change of light leaves them (dark lift "
        f"{min(ours_lift):.2f} to {max(ours_lift):.2f}, close to the pure gain's "
        f"{gain_lift:.2f}). A global gain explains {min(ours_r2):.2f} to {max(ours_r2):.2f} "
        f"of its change (most of it is the drawn exposure change in stops; the camera "
        f"auto-exposes, so added lights do not brighten the whole image): the rest is shading "
        f"that differs with surface orientation (a turned environment), falls off with "
        f"distance from an added lamp, and stops at shadows. The mean change grows with "
        f"severity for both "
        f"(ours is averaged over {DRAWS_PER_SEVERITY} random draws per photo, so neighbouring "
        f"severities can swap).\n\nThe figure shows one draw per severity: "
        + "; ".join(f"severity {s}: {text}" for s, text in zip(SEVERITIES, figure_draws,
                                                              strict=True))
        + f". Positive stops brighten; at severity 5 (up to +{SEVERITY_LEVELS[5].stops:g} stops) "
        "bright regions clip toward white, as a photo of the scene exposed that much longer "
        "would.")


def write_comparison(path: Path, stats: dict[str, dict[int, ChangeStats]],
                     figure_draws: Sequence[str]) -> str:
    text = COMPARISON_TEXT.format(photos=", ".join(PHOTOS), max_side=PHOTO_MAX_SIDE,
                                  draws=DRAWS_PER_SEVERITY, table=comparison_table(stats),
                                  reading=reading(stats, gain_dark_lift(), figure_draws))
    path.write_text(text, encoding="utf-8")
    json_path = path.with_suffix(".json")
    json_path.write_text(json.dumps({m: {str(s): vars(v) for s, v in t.items()}
                                     for m, t in stats.items()}, indent=2) + "\n",
                         encoding="utf-8")
    print(comparison_table(stats))
    print(f"wrote {path.relative_to(ROOT)} and {json_path.relative_to(ROOT)}")
    return text


def robustness_figure(path: Path) -> None:
    """Re-plot the committed robustness study (examples/robustness_study.py)."""
    source = ROOT / "benchmarks" / "results" / "robustness_study.json"
    if not source.exists():
        print(f"skipped {path.relative_to(ROOT)}: {source.relative_to(ROOT)} does not exist "
              "(run examples/robustness_study.py first)")
        return
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from robustness_study import plot_results
    finally:
        sys.path.pop(0)
    path.parent.mkdir(parents=True, exist_ok=True)
    plot_results(json.loads(source.read_text(encoding="utf-8")), path)
    size = path.stat().st_size
    if size > MAX_PNG_BYTES:
        raise RuntimeError(f"{path} is {size} bytes, over the {MAX_PNG_BYTES} byte limit")
    print(f"wrote {path.relative_to(ROOT)} ({size // 1000} KB)")


def make_outputs() -> dict[str, Callable[[], object]]:
    return {
        "table": lambda: write_severity_table(DOCS / "severity_table.md"),
        "rooms": lambda: rooms_figure(FIGURES / "rooms_severities.png"),
        "photos": lambda: photos_figure(FIGURES / "photos_severities.png"),
        "lights": lambda: photos_lights_figure(FIGURES / "photos_lights.png"),
        "imagenet_c": lambda: write_comparison(
            DOCS / "imagenet_c_comparison.md", imagenet_c_measurements(),
            imagenet_c_figure(FIGURES / "imagenet_c_vs_physics.png")),
        "robustness": lambda: robustness_figure(FIGURES / "robustness_study.png"),
    }


def main(argv: Sequence[str] | None = None) -> None:
    outputs = make_outputs()
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=sorted(outputs), default=sorted(outputs),
                        help="generate only these outputs")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    for name in args.only:
        outputs[name]()


if __name__ == "__main__":
    main()
