"""Scenes of the value study: a textured floor and back wall, a central object and a few smaller
ones, rendered by Mitsuba 3 (an independent path tracer) under named lighting families.

A scene is a JSON-able dict drawn by :func:`sample_scene` from a seed; a lighting is one drawn by
:func:`sample_lighting` from ``(scene seed, family)``. :func:`render` path-traces both and returns
the exposed linear image, its sRGB uint8 encoding and the renderer's own scene maps (z-depth,
unit normals in the OpenCV camera frame of DESIGN.md, albedo) and per-pixel shape classes.

World frame: y up, the floor is ``y = 0``, the back wall is ``z = WALL_Z``, the camera looks at
the central object from the ``+z`` side.
"""

from __future__ import annotations

import colorsys
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

SHAPES = ("sphere", "cube", "cylinder")
"""Shape classes; segmentation class ``k + 1`` is ``SHAPES[k]``, class 0 the floor and wall."""
ALBEDO_CLASSES = ("red", "yellow", "green", "blue")
"""Colour classes of the central object (the global task)."""
ALBEDO_HUES_DEG = (0.0, 55.0, 130.0, 225.0)
HUE_JITTER_DEG = 12.0
TRAIN_FAMILY = "lamps"
TEST_FAMILIES = ("sun_sky", "coloured", "night", "side_lamp")
FAMILIES = (TRAIN_FAMILY, *TEST_FAMILIES)
LAMP_KELVIN = 3500.0
"""Colour temperature of every lamp of the training family."""
WALL_Z = -2.0
FOV_DEG = 40.0
EXPOSURE_KEY = 0.18
"""Mean linear luminance the auto exposure scales every image to (night: NIGHT_KEY)."""
NIGHT_KEY = 0.05
MAX_DEPTH = 5
"""Path length of the integrator (up to three indirect bounces)."""
VARIANT_ENV = "PHYSLIT_MITSUBA_VARIANT"
"""Environment variable naming the Mitsuba variant (default ``scalar_rgb``: single-threaded,
the llvm variant is no faster and needs ``DRJIT_LIBLLVM_PATH`` to name libLLVM 19, since
mitsuba 3.9's JIT emits ``fminimum``, which libLLVM 14-16 cannot select)."""


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, sum(ord(c) * 31 ** i for i, c in enumerate(name))])


def srgb_to_linear(value: np.ndarray) -> np.ndarray:
    return np.where(value <= 0.04045, value / 12.92, ((value + 0.055) / 1.055) ** 2.4)


def hsv_linear(hue_deg: float, saturation: float, value: float) -> list[float]:
    """Linear RGB of an sRGB colour given as HSV."""
    rgb = np.array(colorsys.hsv_to_rgb((hue_deg % 360.0) / 360.0, saturation, value))
    return [float(c) for c in srgb_to_linear(rgb)]


def kelvin_rgb(kelvin: float) -> list[float]:
    """Linear sRGB of a black body at ``kelvin`` (luminance 1), from the library's colour maths."""
    from physlit_aug.physics.color import kelvin_to_rgb

    return [float(c) for c in kelvin_to_rgb(float(kelvin))]


def sample_scene(seed: int, split: str) -> dict[str, Any]:
    """A random scene: camera, textures of floor and wall, central object and 1-3 others.

    ``split`` (``"train"`` or ``"eval"``) picks the photo-texture split of floor and wall.
    """
    rng = _rng(seed, "scene")
    distance = float(rng.uniform(3.0, 3.8))
    azimuth = math.radians(float(rng.uniform(-30.0, 30.0)))
    elevation = math.radians(float(rng.uniform(18.0, 35.0)))
    target = [0.0, 0.4, 0.0]
    origin = [distance * math.sin(azimuth) * math.cos(elevation),
              0.4 + distance * math.sin(elevation),
              distance * math.cos(azimuth) * math.cos(elevation)]
    albedo_class = int(rng.integers(len(ALBEDO_CLASSES)))
    hue = ALBEDO_HUES_DEG[albedo_class] + float(rng.uniform(-HUE_JITTER_DEG, HUE_JITTER_DEG))
    central = {"shape": int(rng.integers(len(SHAPES))), "size": float(rng.uniform(0.38, 0.52)),
               "x": float(rng.uniform(-0.15, 0.15)), "z": float(rng.uniform(-0.15, 0.15)),
               "yaw_deg": float(rng.uniform(0.0, 90.0)),
               "albedo": hsv_linear(hue, float(rng.uniform(0.55, 0.9)),
                                    float(rng.uniform(0.35, 0.9)))}
    others = []
    for _ in range(int(rng.integers(1, 4))):
        # Beside or behind the central object as the camera sees it, never in front of it.
        angle = azimuth + math.radians(float(rng.uniform(50.0, 310.0)))
        radius = float(rng.uniform(0.95, 1.6))
        others.append({"shape": int(rng.integers(len(SHAPES))),
                       "size": float(rng.uniform(0.14, 0.28)),
                       "x": radius * math.sin(angle), "z": radius * math.cos(angle),
                       "yaw_deg": float(rng.uniform(0.0, 90.0)),
                       "albedo": hsv_linear(float(rng.uniform(0, 360)),
                                            float(rng.uniform(0.0, 0.8)),
                                            float(rng.uniform(0.3, 0.9)))})
    return {"seed": seed, "split": split, "origin": origin, "target": target, "fov_deg": FOV_DEG,
            "central": central, "others": others, "albedo_class": albedo_class,
            "shape_class": central["shape"]}


def surface_textures(scene: dict[str, Any], size: int = 64) -> np.ndarray:
    """Floor and wall albedo textures ``(2,size,size,3)`` in linear RGB: crops of natural photos
    from ``physlit_aug.scenes.photo_textures`` (its split of the scene), else smooth noise."""
    generator = torch.Generator().manual_seed(int(scene["seed"]) * 7 + 1)
    try:
        from physlit_aug.scenes.photo_textures import texture_bank

        bank = texture_bank(scene["split"], (size, size), generator, count=2,
                            albedo_range=(0.08, 0.8))
        return bank.permute(0, 2, 3, 1).numpy().astype(np.float32)
    except (ImportError, ValueError):
        rng = _rng(int(scene["seed"]), "texture")
        cells = rng.uniform(0.0, 1.0, (2, 8, 8, 1))
        low = np.kron(cells, np.ones((1, size // 8, size // 8, 1)))
        tint = rng.uniform(0.1, 0.7, (2, 1, 1, 3))
        return (tint * (0.6 + 0.8 * low)).clip(0, 1).astype(np.float32)


def sample_lighting(scene: dict[str, Any], family: str) -> dict[str, Any]:
    """A lighting of ``family`` for ``scene`` (drawn from the scene seed and the family name).

    * ``lamps`` (training): one or two warm-white sphere lamps (``LAMP_KELVIN``) above the scene
      and a dim ambient of the same colour;
    * ``sun_sky``: a hard sun (directional, 15-55 degrees up, 5500 K) and a blue sky;
    * ``coloured``: two sphere lamps of saturated, different hues;
    * ``night``: one small, dim lamp near the objects, almost no ambient, exposed darker;
    * ``side_lamp``: one sphere lamp low at the side (grazing light, long shadows), 2700-6500 K.
    """
    if family not in FAMILIES:
        raise ValueError(f"lighting family must be one of {FAMILIES}, got {family!r}")
    rng = _rng(int(scene["seed"]), family)
    lamps: list[dict[str, Any]] = []
    sun: dict[str, Any] | None = None
    key = EXPOSURE_KEY
    if family == "lamps":
        white = kelvin_rgb(LAMP_KELVIN)
        for _ in range(int(rng.integers(1, 3))):
            lamps.append({"position": [float(rng.uniform(-1.5, 1.5)), float(rng.uniform(2.0, 3.0)),
                                       float(rng.uniform(-1.2, 0.8))],
                          "radius": float(rng.uniform(0.15, 0.3)),
                          "rgb": [c * float(rng.uniform(8.0, 16.0)) for c in white]})
        ambient = [0.05 * c for c in white]
    elif family == "sun_sky":
        elevation = math.radians(float(rng.uniform(15.0, 55.0)))
        azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
        toward = [math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                  math.cos(elevation) * math.cos(azimuth)]
        sun = {"direction": [-c for c in toward], "rgb": [3.0 * c for c in kelvin_rgb(5500.0)]}
        ambient = [0.12, 0.2, 0.4]
    elif family == "coloured":
        first = float(rng.uniform(0.0, 360.0))
        for hue in (first, first + float(rng.uniform(90.0, 270.0))):
            rgb = np.array(colorsys.hsv_to_rgb((hue % 360) / 360, float(rng.uniform(0.7, 1)), 1))
            power = float(rng.uniform(8.0, 16.0)) / max(float(rgb @ [0.2126, 0.7152, 0.0722]), .1)
            lamps.append({"position": [float(rng.uniform(-1.5, 1.5)), float(rng.uniform(1.8, 3.0)),
                                       float(rng.uniform(-1.2, 0.8))],
                          "radius": float(rng.uniform(0.15, 0.3)),
                          "rgb": [float(c) * power for c in rgb]})
        ambient = [0.01, 0.01, 0.01]
    elif family == "night":
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        lamps.append({"position": [1.1 * math.sin(angle), float(rng.uniform(0.8, 1.6)),
                                   1.1 * math.cos(angle)],
                      "radius": 0.05, "rgb": [c * 2.0 for c in kelvin_rgb(2700.0)]})
        ambient = [0.002, 0.003, 0.006]
        key = NIGHT_KEY
    else:  # side_lamp
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        lamps.append({"position": [side * float(rng.uniform(1.8, 2.4)),
                                   float(rng.uniform(0.3, 0.8)), float(rng.uniform(-0.5, 1.5))],
                      "radius": float(rng.uniform(0.1, 0.2)),
                      "rgb": [c * 25.0 for c in kelvin_rgb(float(rng.uniform(2700, 6500)))]})
        ambient = [0.01, 0.01, 0.01]
    return {"family": family, "lamps": lamps, "sun": sun, "ambient": ambient, "key": key}


def _object_shapes(name: str, spec: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Mitsuba shape dicts of one object resting on the floor (a cylinder gets a top cap)."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": spec["albedo"]}}
    size, x, z = spec["size"], spec["x"], spec["z"]
    shape = SHAPES[spec["shape"]]
    if shape == "sphere":
        return {name: {"type": "sphere", "center": [x, size, z], "radius": size, "bsdf": bsdf}}
    if shape == "cube":
        half = 0.8 * size
        world = T().translate([x, half, z]).rotate([0, 1, 0], spec["yaw_deg"]).scale(half)
        return {name: {"type": "cube", "to_world": world, "bsdf": bsdf}}
    radius, height = 0.75 * size, 1.8 * size
    cap = T().translate([x, height, z]).rotate([1, 0, 0], -90.0).scale(radius)
    return {name: {"type": "cylinder", "p0": [x, 0.0, z], "p1": [x, height, z],
                   "radius": radius, "bsdf": bsdf},
            f"{name}_cap": {"type": "disk", "to_world": cap, "bsdf": bsdf}}


def camera_axes(scene: dict[str, Any]) -> np.ndarray:
    """Rows: the camera's right, down and forward axes in world coordinates (OpenCV frame)."""
    origin, target = np.array(scene["origin"]), np.array(scene["target"])
    forward = (target - origin) / np.linalg.norm(target - origin)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def intrinsics(scene: dict[str, Any], size: int) -> np.ndarray:
    """Pinhole ``K`` of the render (horizontal field of view; pixel centres at integers)."""
    focal = 0.5 * size / math.tan(math.radians(scene["fov_deg"]) / 2.0)
    centre = (size - 1) / 2.0
    return np.array([[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]])


def mitsuba_dict(scene: dict[str, Any], lighting: dict[str, Any], size: int, spp: int,
                 textures: np.ndarray) -> dict[str, Any]:
    """The Mitsuba scene dict: camera, floor, wall, objects, lamps (sphere area lights), sun
    (directional) and ambient (constant environment); an AOV integrator around a path tracer."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    camera = T().look_at(origin=scene["origin"], target=scene["target"], up=[0, 1, 0])
    out: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "alb:albedo,pos:position,nn:sh_normal",
                       "image": {"type": "path", "max_depth": MAX_DEPTH}},
        "sensor": {"type": "perspective", "fov": scene["fov_deg"], "fov_axis": "x",
                   "to_world": camera,
                   "film": {"type": "hdrfilm", "width": size, "height": size,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": spp}},
    }
    for index, (name, world) in enumerate((
            ("floor", T().translate([0, 0, 2.0]).rotate([1, 0, 0], -90.0).scale([6.0, 6.0, 1])),
            ("wall", T().translate([0, 3.0, WALL_Z]).scale([6.0, 3.0, 1])))):
        texture = mi.Bitmap(np.ascontiguousarray(textures[index]))
        out[name] = {"type": "rectangle", "to_world": world,
                     "bsdf": {"type": "diffuse",
                              "reflectance": {"type": "bitmap", "bitmap": texture,
                                              "raw": True, "wrap_mode": "mirror",
                                              "to_uv": T().scale([4.0, 4.0, 1.0])}}}
    out.update(_object_shapes("obj_central", scene["central"]))
    for k, spec in enumerate(scene["others"]):
        out.update(_object_shapes(f"obj_other{k}", spec))
    for k, lamp in enumerate(lighting["lamps"]):
        out[f"lamp{k}"] = {"type": "sphere", "center": lamp["position"], "radius": lamp["radius"],
                           "emitter": {"type": "area",
                                       "radiance": {"type": "rgb", "value": lamp["rgb"]}}}
    if lighting["sun"] is not None:
        out["sun"] = {"type": "directional", "direction": lighting["sun"]["direction"],
                      "irradiance": {"type": "rgb", "value": lighting["sun"]["rgb"]}}
    out["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": lighting["ambient"]}}
    return out


_VARIANT: list[str] = []


def set_variant(threads: int = 1) -> str:
    """Select the Mitsuba variant named by ``PHYSLIT_MITSUBA_VARIANT`` (default ``scalar_rgb``);
    ``threads`` is drjit's thread count for the llvm variants."""
    if _VARIANT:
        return _VARIANT[0]
    import mitsuba as mi

    variant = os.environ.get(VARIANT_ENV, "scalar_rgb")
    if variant not in mi.variants():
        raise ValueError(f"{VARIANT_ENV}={variant!r} is not a Mitsuba variant of this build "
                         f"({', '.join(mi.variants())})")
    mi.set_variant(variant)
    if variant.startswith("llvm"):
        import drjit as dr

        dr.set_thread_count(threads)
    _VARIANT.append(variant)
    return variant


@dataclass
class Render:
    """One path-traced image and the renderer's own maps of it (all ``H x W`` first)."""

    image: np.ndarray  # uint8 (H,W,3), sRGB after auto exposure
    linear: np.ndarray  # float32 (H,W,3), linear after the same exposure
    depth: np.ndarray  # float32 (H,W), z-depth along the camera's forward axis
    normals: np.ndarray  # float32 (H,W,3), OpenCV camera frame, oriented toward the camera
    albedo: np.ndarray  # float32 (H,W,3), linear
    segmentation: np.ndarray  # uint8 (H,W): 0 floor/wall, k+1 SHAPES[k]
    exposure: float


def label_pass(scene: dict[str, Any], lighting: dict[str, Any], size: int,
               textures: np.ndarray, seed: int) -> np.ndarray:
    """Per-pixel shape classes ``(H,W)`` uint8: the same scene with every surface's reflectance
    replaced by a code of its class, one sample per pixel of the albedo AOV (exact labels, no
    pixel mixes two surfaces). Lamps code as class 0."""
    import mitsuba as mi

    description = mitsuba_dict(scene, lighting, size, 1, textures)
    description["integrator"] = {"type": "aov", "aovs": "alb:albedo"}
    for name, shape in description.items():
        if not isinstance(shape, dict) or "bsdf" not in shape:
            continue
        label = 0
        if name.startswith("obj_central"):
            label = scene["central"]["shape"] + 1
        elif name.startswith("obj_other"):
            label = scene["others"][int(name.removeprefix("obj_other")[:1])]["shape"] + 1
        shape["bsdf"] = {"type": "diffuse",
                         "reflectance": {"type": "rgb", "value": [0.1 * label + 0.05] * 3}}
    # The stubs type the seed as the llvm variants' UInt32; a Python int is what scalar takes.
    image = np.array(mi.render(mi.load_dict(description), spp=1,
                               seed=seed + 1))[..., 0]  # type: ignore[arg-type]
    classes = np.floor(image * 10.0).astype(np.int64)
    return np.where((classes >= 1) & (classes <= len(SHAPES)), classes, 0).astype(np.uint8)


def linear_to_srgb(value: np.ndarray) -> np.ndarray:
    value = np.clip(value, 0.0, 1.0)
    return np.where(value <= 0.0031308, 12.92 * value, 1.055 * value ** (1 / 2.4) - 0.055)


def render(scene: dict[str, Any], lighting: dict[str, Any], size: int = 64, spp: int = 64,
           seed: int = 0) -> Render:
    """Path-trace ``scene`` under ``lighting`` (Mitsuba 3) with auto exposure to the lighting's
    key; the maps come from the renderer's AOVs (labels from a one-sample shape-index pass, so
    no pixel averages two shapes' indices)."""
    set_variant()
    import mitsuba as mi

    textures = surface_textures(scene)
    loaded = mi.load_dict(mitsuba_dict(scene, lighting, size, spp, textures))
    mi.render(loaded, spp=spp, seed=seed)  # type: ignore[arg-type]
    channels = {name: np.array(bitmap, dtype=np.float32)
                for name, bitmap in loaded.sensors()[0].film().bitmap().split()}
    segmentation = label_pass(scene, lighting, size, textures, seed)
    rgb = channels["<root>"][..., :3] if "<root>" in channels else channels["image"][..., :3]
    luminance = rgb @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    exposure = float(lighting["key"] / max(float(luminance.mean()), 1e-6))
    linear = (rgb * exposure).astype(np.float32)
    axes = camera_axes(scene)
    points = channels["pos"] - np.array(scene["origin"], dtype=np.float32)
    depth = (points @ axes[2].astype(np.float32)).clip(1e-3, None)
    normals = channels["nn"] @ axes.T.astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True).clip(1e-6, None)
    toward = (points @ axes.T.astype(np.float32) * normals).sum(-1, keepdims=True) > 0
    normals = np.where(toward, -normals, normals)
    image = np.rint(linear_to_srgb(linear) * 255.0).astype(np.uint8)
    return Render(image=image, linear=linear, depth=depth.astype(np.float32),
                  normals=normals.astype(np.float32), albedo=channels["alb"].clip(0, 1),
                  segmentation=segmentation, exposure=exposure)
