"""The demo: procedural rooms relit under several lightings, written as one labelled PNG grid.

Rows are rooms (seeds ``seed .. seed + n_rooms - 1``); the first column is the room under its
sampled lighting ("original"), then, for each new lighting, two cells:

* ``relit``: the physics path, :func:`physlit_aug.physics.shading.relight` of the original sRGB
  image with the ground-truth scene (geometry, albedo, shading, materials in image units) and the
  new lighting's shadow visibility; this is what the augmentation does to a real image once the
  scene is estimated (the estimators replace the ground truth later);
* ``exact``: the exact re-render of the same room under that lighting.

Each column is exposed with its own automatic exposure (the original's rule), so brightness
stays readable while direction, colour and shadows change with the light. Sun presets pick,
per room, the sun azimuth that puts the most sunlight in view.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from torch import Tensor

from physlit_aug.physics.lights import DirectionalLights, Lighting
from physlit_aug.physics.shading import relight
from physlit_aug.scenes.layout import RoomBatch, sample_rooms
from physlit_aug.scenes.lighting import (
    PRESETS,
    lighting_preset,
    sample_room_lighting,
    scale_lighting,
)
from physlit_aug.scenes.render import RoomRender, render_room, room_visibility

GRID_NAME = "demo_grid.png"
SUN_AZIMUTHS_DEG = (-45.0, -15.0, 15.0, 45.0)
"""Candidate sun azimuths tried for the sun presets."""
LABEL_HEIGHT = 18
TITLE_HEIGHT = 40
GAP = 4
BACKGROUND = (24, 24, 28)
TEXT = (235, 235, 235)
DIM_TEXT = (170, 170, 180)


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType
        return ImageFont.load_default()


def _sunniest_azimuth(original: RoomRender, rooms: RoomBatch, name: str,
                      generator: torch.Generator) -> Tensor:
    """Per room, the candidate azimuth whose sun patch covers the most visible pixels."""
    geometry = original.geometry
    scores = []
    for azimuth in SUN_AZIMUTHS_DEG:
        fixed = torch.full((rooms.batch_size,), azimuth, dtype=rooms.dtype)
        lighting, _ = lighting_preset(rooms, name, generator, sun_azimuth_deg=fixed)
        sun = lighting.directional_lights
        assert sun is not None
        only_sun = Lighting(sh=torch.zeros_like(lighting.sh), directional_lights=DirectionalLights(
            direction=sun.direction, irradiance=sun.irradiance))
        visible = room_visibility(rooms, geometry, only_sun)[:, 0]
        cosine = (geometry.normals * sun.direction[:, 0, :, None, None]).sum(1).clamp_min(0)
        scores.append((visible * cosine).mean(dim=(1, 2)))
    best = torch.stack(scores).argmax(dim=0)
    return torch.tensor(SUN_AZIMUTHS_DEG, dtype=rooms.dtype)[best]


def _to_pil(image: Tensor) -> Image.Image:
    pixels = (image.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
    return Image.fromarray(pixels)


def run_demo(out: Path, n_rooms: int = 4, n_lightings: int = 4, size: int = 192,
             seed: int = 0) -> Path:
    """Render the demo grid and return the path of the PNG.

    Args:
        out: output folder (created).
        n_rooms: rows.
        n_lightings: new lightings per room (cycling through
            :data:`~physlit_aug.scenes.lighting.PRESETS`).
        size: cell size in pixels.
        seed: seed of the first room (and of the lighting draws).

    Returns:
        ``out / "demo_grid.png"``.
    """
    if n_rooms < 1 or n_lightings < 1 or size < 8:
        raise ValueError(f"need n_rooms >= 1, n_lightings >= 1, size >= 8; got {n_rooms}, "
                         f"{n_lightings}, {size}")
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rooms = sample_rooms(list(range(seed, seed + n_rooms)), size=size)
    original = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(seed)))
    scene_in_image_units = original.image_scene
    generator = torch.Generator().manual_seed(seed + 1)

    columns: list[tuple[str, Tensor, list[str]]] = [
        ("original", original.image_srgb, ["original"] * n_rooms)]
    for i in range(n_lightings):
        name = PRESETS[i % len(PRESETS)]
        azimuth = (_sunniest_azimuth(original, rooms, name, generator)
                   if name.startswith("sun") else None)
        lighting, labels = lighting_preset(rooms, name, generator, sun_azimuth_deg=azimuth)
        exact = render_room(rooms, lighting, geometry=original.geometry)
        # Physics path: ratio relight of the original image, in the new column's exposure.
        relit = relight(original.image_srgb, scale_lighting(exact.lighting, exact.exposure),
                        scene_in_image_units, visibility=exact.visibility)
        columns.append((f"{name}: relit", relit, [f"{label} · relit" for label in labels]))
        columns.append((f"{name}: exact", exact.image_srgb,
                        [f"{label} · exact" for label in labels]))

    width = len(columns) * size + (len(columns) + 1) * GAP
    height = TITLE_HEIGHT + n_rooms * (size + LABEL_HEIGHT + GAP) + GAP
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    draw.text((GAP, 4), "physlit-aug demo: procedural rooms relit with physics "
              "(rows: rooms; relit = physics.shading.relight with ground-truth geometry, "
              "exact = re-render)", fill=TEXT, font=_font(13))
    elapsed = time.perf_counter() - start
    draw.text((GAP, 22), f"seed {seed}, {size}x{size}, each column auto-exposed; rendered on "
              f"the CPU in {elapsed:.1f} s", fill=DIM_TEXT, font=_font(11))
    label_font = _font(12)
    for row in range(n_rooms):
        top = TITLE_HEIGHT + row * (size + LABEL_HEIGHT + GAP)
        for col, (_, images, labels) in enumerate(columns):
            left = GAP + col * (size + GAP)
            draw.text((left + 2, top + 2), labels[row], fill=TEXT, font=label_font)
            canvas.paste(_to_pil(images[row]), (left, top + LABEL_HEIGHT))
    path = out / GRID_NAME
    canvas.save(path)
    return path


ESTIMATED_GRID_NAME = "demo_estimated.png"
DIFFERENCE_GAIN = 2.0
"""Amplification of the ``|relit - original|`` maps in the estimated-geometry grid."""


def _photo_inputs(images: list[Path] | None, size: int) -> list[tuple[str, Tensor]]:
    """The user's images, or a few scikit-image photos when it is installed (dev extra)."""
    loaded: list[tuple[str, Tensor]] = []
    if images:
        from physlit_aug.image_types import read_image

        for path in images:  # EXIF orientation applied, 16-bit scaled (read_image)
            rgb = read_image(path)[0][0]
            loaded.append((Path(path).name, rgb.mul(255.0).round().to(torch.uint8)))
    else:
        try:
            from skimage import data
        except ImportError:
            return []
        loaded = [(name, torch.from_numpy(getattr(data, name)()).permute(2, 0, 1))
                  for name in ("astronaut", "coffee", "chelsea")]
    out = []
    for name, image in loaded:
        side = min(image.shape[1:])
        top, left = (image.shape[1] - side) // 2, (image.shape[2] - side) // 2
        crop = image[:, top:top + side, left:left + side][None].float() / 255.0
        out.append((name, torch.nn.functional.interpolate(crop, size=(size, size),
                                                          mode="area")[0].clamp(0, 1)))
    return out


def run_estimated_demo(out: Path, images: list[Path] | None = None, n_rooms: int = 2,
                       n_variants: int = 3, size: int = 160, seed: int = 0,
                       severity: int = 3) -> Path | None:
    """The product path on estimated geometry: rows are procedural rooms and photos; columns are
    the original, ``n_variants`` draws of :class:`~physlit_aug.transforms.PhysicsRelight` (scene
    estimated by the default estimators, nothing from the renderer) and, after them, each
    variant's ``|relit - original|`` amplified by :data:`DIFFERENCE_GAIN`.

    Returns the PNG path, or None (with a message) when the default depth network is missing.
    """
    from physlit_aug.estimators.base import EstimatorNotAvailableError
    from physlit_aug.transforms import PhysicsRelight

    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rooms = sample_rooms(list(range(seed + 100, seed + 100 + n_rooms)), size=size)
    rendered = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(seed)))
    inputs = [(f"room {seed + 100 + i}", rendered.image_srgb[i]) for i in range(n_rooms)]
    inputs += _photo_inputs(images, size)
    transform = PhysicsRelight(severity=severity, seed=seed)
    rows: list[tuple[str, list[Tensor]]] = []
    try:
        for name, image in inputs:
            scene = transform.estimate_scene(image[None])
            context = transform.prepare(image[None], scene)
            variants = []
            for _ in range(n_variants):
                params = transform.make_params(scene)
                variants.append(transform.transform(image[None], scene, params,
                                                    context=context)[0])
            differences = [((v - image).abs() * DIFFERENCE_GAIN).clamp(0, 1) for v in variants]
            rows.append((name, [image, *variants, *differences]))
    except EstimatorNotAvailableError as error:
        print(f"estimated-geometry grid skipped: {str(error).splitlines()[0]}")
        return None
    labels = (["original"] + [f"relit {k + 1}" for k in range(n_variants)]
              + [f"|diff {k + 1}| x{DIFFERENCE_GAIN:g}" for k in range(n_variants)])
    columns = len(labels)
    width = columns * size + (columns + 1) * GAP
    height = TITLE_HEIGHT + len(rows) * (size + LABEL_HEIGHT + GAP) + GAP
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    draw.text((GAP, 4), f"physlit-aug demo: PhysicsRelight(severity={severity}) on ESTIMATED "
              f"geometry ({transform.estimator_identity()[:90]})", fill=TEXT, font=_font(13))
    draw.text((GAP, 22), f"rows: procedural rooms and photos; {size}x{size}; "
              f"{time.perf_counter() - start:.1f} s on the CPU", fill=DIM_TEXT, font=_font(11))
    label_font = _font(12)
    for r, (name, cells) in enumerate(rows):
        top = TITLE_HEIGHT + r * (size + LABEL_HEIGHT + GAP)
        for c, cell in enumerate(cells):
            left = GAP + c * (size + GAP)
            text = f"{name}: {labels[c]}" if c == 0 else labels[c]
            draw.text((left + 2, top + 2), text, fill=TEXT, font=label_font)
            canvas.paste(_to_pil(cell), (left, top + LABEL_HEIGHT))
    path = out / ESTIMATED_GRID_NAME
    canvas.save(path)
    return path
