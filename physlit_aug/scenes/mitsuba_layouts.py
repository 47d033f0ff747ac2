"""Domain-randomised scenes for :mod:`physlit_aug.scenes.mitsuba`: :func:`random_scene`.

Layouts (:data:`KINDS`): rooms, kitchens, offices, corridors, close-ups of objects on a table and
outdoor-like ground + buildings + trees under a sky and a sun; clutter of spheres, capped
cylinders, tori, blobs, boxes, thin rods and boards; textures cut from natural photographs by split
(:mod:`physlit_aug.scenes.photo_textures`); diffuse, glossy and metallic materials; one to three
coloured point, spot and rectangular area lights, windows, a constant sky; the camera heights,
tilts, rolls and fields of view of real photos. A scene is a deterministic function of its seed,
split and kind.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from physlit_aug.scenes.mitsuba_scene import (
    Camera,
    Light,
    Material,
    MitsubaScene,
    Shape,
    Vector,
    affine,
    blob_mesh,
    box_frame,
    kelvin_rgb,
    rect_frame,
    sphere_frame,
    torus_mesh,
    unit,
    upright_frame,
)

KINDS = ("room", "kitchen", "office", "corridor", "tabletop", "outdoor")
KIND_WEIGHTS = (0.22, 0.16, 0.16, 0.1, 0.2, 0.16)
TEXTURE_SIZE = (96, 96)

# --------------------------------------------------------------------------- random scenes


def _light_colour(rng: np.random.Generator) -> np.ndarray:
    """Mostly warm-to-cool white lights; sometimes a saturated coloured one."""
    if rng.random() < 0.2:
        hue = rng.random()
        c = np.clip(np.abs((hue * 6 + np.array([0, 4, 2])) % 6 - 3) - 1, 0, 1)
        return 0.3 + 0.7 * c
    return kelvin_rgb(rng.uniform(2500, 7500))


class _Builder:
    """Accumulates shapes and materials of one scene (randomness from ``rng``)."""

    def __init__(self, rng: np.random.Generator, textures: Tensor) -> None:
        self.rng = rng
        self.textures = textures
        self.shapes: list[Shape] = []
        self.materials: list[Material] = []
        self.meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def material(self, textured: float = 0.5, glossy: float = 0.25, metal: float = 0.08,
                 uv_scale: float = 1.0) -> int:
        rng = self.rng
        u = rng.random()
        if u < metal:
            rgb = tuple(float(x) for x in rng.uniform(0.45, 0.95) * (0.7 + 0.3 * rng.random(3)))
            mat = Material("metal", rgb, roughness=float(rng.uniform(0.12, 0.5)))
        else:
            kind = "plastic" if u < metal + glossy else "diffuse"
            hsv = rng.random(3)
            base = np.clip(np.abs((hsv[0] * 6 + np.array([0, 4, 2])) % 6 - 3) - 1, 0, 1)
            sat = rng.uniform(0.0, 0.8)
            rgb = tuple(float(x) for x in rng.uniform(0.05, 0.85) * (1 - sat + sat * base))
            texture = (int(rng.integers(len(self.textures))) if rng.random() < textured
                       else None)
            mat = Material(kind, rgb, texture, uv_scale=uv_scale,
                           roughness=float(rng.uniform(0.1, 0.4)))
        self.materials.append(mat)
        return len(self.materials) - 1

    def add(self, kind: str, to_world: list[list[float]], material: int | None = None,
            mesh: str | None = None) -> None:
        self.shapes.append(Shape(kind, to_world, self.material() if material is None else material,
                                 mesh))

    def box(self, centre: Vector, half: Vector, yaw: float = 0.0,
            material: int | None = None) -> None:
        self.add("cube", box_frame(centre, half, yaw), material)

    def cylinder(self, base: Vector, radius: float, height: float,
                 material: int | None = None) -> None:
        mat = self.material() if material is None else material
        self.add("cylinder", upright_frame(base, radius, height), mat)
        top = (base[0], base[1] + height, base[2])
        self.add("disk", affine(top, (radius, 0, 0), (0, 0, -radius), (0, 1, 0)), mat)

    def object_on(self, x: float, y: float, z: float, scale: float) -> None:
        """One random object standing on the surface at height ``y``."""
        rng = self.rng
        kind = rng.choice(["sphere", "cylinder", "torus", "blob", "box", "rod", "board"],
                          p=[0.2, 0.2, 0.12, 0.16, 0.16, 0.08, 0.08])
        s = scale * rng.uniform(0.5, 1.5)
        if kind == "sphere":
            self.add("sphere", sphere_frame((x, y + s, z), s))
        elif kind == "cylinder":
            self.cylinder((x, y, z), s * rng.uniform(0.3, 0.9), s * rng.uniform(1.0, 4.0))
        elif kind == "torus":
            name = f"torus{len(self.meshes)}"
            ratio = rng.uniform(0.15, 0.45)
            self.meshes[name] = torus_mesh(1.0, ratio)
            tilt = rng.uniform(0, math.pi / 2)
            c, sn = math.cos(tilt), math.sin(tilt)
            lift = s * (ratio + (1 + ratio) * abs(sn)) if tilt > 0.1 else s * ratio
            self.add("mesh", affine((x, y + lift, z), (s, 0, 0), (0, s * sn, s * c),
                                    (0, s * c, -s * sn)), mesh=name)
        elif kind == "blob":
            name = f"blob{len(self.meshes)}"
            self.meshes[name] = blob_mesh(rng)
            sy = s * rng.uniform(0.6, 1.2)
            self.add("mesh", affine((x, y + 0.8 * sy, z), (s, 0, 0), (0, sy, 0), (0, 0, s)),
                     mesh=name)
        elif kind == "box":
            half = s * rng.uniform(0.4, 1.2, 3)
            self.box((x, y + half[1], z), half, rng.uniform(0, math.pi))
        elif kind == "rod":  # thin: standing or lying
            r = s * rng.uniform(0.04, 0.1)
            if rng.random() < 0.5:
                self.cylinder((x, y, z), r, s * rng.uniform(2, 6))
            else:
                yaw = rng.uniform(0, math.pi)
                length = s * rng.uniform(2, 5)
                d = (math.cos(yaw) * length, 0.0, math.sin(yaw) * length)
                e1 = unit(np.cross(d, (0, 1, 0))) * r
                self.add("cylinder", affine((x - d[0] / 2, y + r, z - d[2] / 2), e1,
                                            np.cross(unit(d), e1), d))
        else:  # board: a thin upright panel (book, picture, screen)
            self.box((x, y + s, z), (s * rng.uniform(0.5, 1.2), s, s * 0.06),
                     rng.uniform(0, math.pi))

    def clutter(self, centre: Vector, half_x: float, half_z: float, count: int,
                scale: float) -> None:
        for _ in range(count):
            self.object_on(centre[0] + self.rng.uniform(-0.8, 0.8) * half_x, centre[1],
                           centre[2] + self.rng.uniform(-0.8, 0.8) * half_z, scale)

    def room_shell(self, width: float, depth: float, height: float, open_back: bool) -> None:
        """Floor, ceiling and walls of a box room: x in [-w/2, w/2], y in [0, h], z in [0, d]."""
        w, d, h = width / 2, depth, height
        floor = self.material(textured=0.8, uv_scale=float(self.rng.uniform(1, 4)))
        walls = self.material(textured=0.5, glossy=0.1, metal=0.0,
                              uv_scale=float(self.rng.uniform(1, 3)))
        ceiling = self.material(textured=0.2, glossy=0.0, metal=0.0)
        self.add("rectangle", rect_frame((0, 0, d / 2), (w, 0, 0), (0, 0, -d / 2)), floor)
        self.add("rectangle", rect_frame((0, h, d / 2), (w, 0, 0), (0, 0, d / 2)), ceiling)
        self.add("rectangle", rect_frame((0, h / 2, d), (w, 0, 0), (0, h / 2, 0)), walls)
        other = self.material(textured=0.5, glossy=0.1, metal=0.0) if self.rng.random() < 0.4 \
            else walls
        self.add("rectangle", rect_frame((-w, h / 2, d / 2), (0, 0, d / 2), (0, h / 2, 0)), other)
        self.add("rectangle", rect_frame((w, h / 2, d / 2), (0, 0, d / 2), (0, h / 2, 0)), walls)
        if not open_back:
            self.add("rectangle", rect_frame((0, h / 2, 0), (w, 0, 0), (0, h / 2, 0)), walls)


def _camera_looking(rng: np.random.Generator, origin: Vector, yaw: float,
                    pitch: float, roll_sd: float, fov: tuple[float, float]) -> Camera:
    forward = np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch),
                        math.cos(yaw) * math.cos(pitch)])
    roll = float(np.clip(rng.normal(0, roll_sd), -3 * roll_sd, 3 * roll_sd))
    right = unit(np.cross(forward, (0, 1, 0)))
    up = np.cross(right, forward)
    up = math.cos(math.radians(roll)) * up + math.sin(math.radians(roll)) * right
    target = np.asarray(origin) + forward
    return Camera(tuple(float(x) for x in origin), tuple(float(x) for x in target),
                  tuple(float(x) for x in up), float(rng.uniform(*fov)))


def _indoor_lights(rng: np.random.Generator, width: float, depth: float, height: float,
                   open_back: bool) -> list[Light]:
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        colour = _light_colour(rng)
        x, z = rng.uniform(-0.4, 0.4) * width, rng.uniform(0.25, 0.85) * depth
        kind = rng.choice(["area", "point", "spot"], p=[0.5, 0.3, 0.2])
        power = rng.uniform(0.5, 2.0)
        if kind == "area":
            a, b = rng.uniform(0.15, 0.6, 2)
            lights.append(Light("area", tuple(float(c) for c in colour * power * 6.0),
                                position=(x, height - 1e-3, z), axis_u=(a, 0, 0),
                                axis_v=(0, 0, b)))
        elif kind == "point":
            y = rng.uniform(0.6, 0.95) * height
            lights.append(Light("point", tuple(float(c) for c in colour * power * 4.0),
                                position=(x, y, z)))
        else:
            tx, tz = rng.uniform(-0.5, 0.5) * width, rng.uniform(0.2, 1.0) * depth
            lights.append(Light("spot", tuple(float(c) for c in colour * power * 12.0),
                                position=(x, height - 0.05, z), target=(tx, 0.0, tz),
                                cutoff_deg=float(rng.uniform(20, 50))))
    if rng.random() < 0.5:  # a window on a side wall
        side = rng.choice([-1.0, 1.0]) * (width / 2 - 1e-3)
        a, b = rng.uniform(0.3, 0.8), rng.uniform(0.4, 0.8)
        colour = kelvin_rgb(rng.uniform(6000, 12000)) * rng.uniform(1.0, 4.0)
        lights.append(Light("area", tuple(float(c) for c in colour),
                            position=(side, rng.uniform(1.2, 1.8), rng.uniform(0.3, 0.8) * depth),
                            axis_u=(0, 0, a * np.sign(side)), axis_v=(0, b, 0)))
    if open_back or rng.random() < 0.5:
        sky = kelvin_rgb(rng.uniform(5500, 11000)) * rng.uniform(0.05, 0.5)
        lights.append(Light("constant", tuple(float(c) for c in sky)))
    return lights


def _room(b: _Builder, kind: str) -> tuple[Camera, list[Light]]:
    rng = b.rng
    if kind == "corridor":
        width, depth, height = rng.uniform(1.5, 2.6), rng.uniform(6, 12), rng.uniform(2.3, 3.0)
    else:
        width, depth, height = rng.uniform(3, 6.5), rng.uniform(3, 7), rng.uniform(2.4, 3.2)
    open_back = bool(rng.random() < 0.5)
    b.room_shell(width, depth, height, open_back)
    w = width / 2
    if kind == "kitchen":
        counter_h, counter_d = rng.uniform(0.85, 0.95), rng.uniform(0.5, 0.7)
        top = b.material(textured=0.6, glossy=0.4, metal=0.1)
        body = b.material(textured=0.3, glossy=0.3)
        b.box((0, counter_h / 2, depth - counter_d / 2), (w * 0.95, counter_h / 2, counter_d / 2),
              material=body)
        b.box((0, counter_h + 0.02, depth - counter_d / 2), (w * 0.95, 0.02, counter_d / 2 + 0.02),
              material=top)
        b.box((0, 1.9, depth - 0.2), (w * 0.9, 0.35, 0.18), material=body)
        b.clutter((0, counter_h + 0.04, depth - counter_d / 2), w * 0.9, counter_d / 2,
                  int(rng.integers(4, 10)), 0.08)
        if rng.random() < 0.6:  # a fridge or a table
            b.box((w - 0.4, 0.9, depth * 0.5), (0.35, 0.9, 0.35))
        else:
            b.box((0, 0.75, depth * 0.5), (0.6, 0.02, 0.4))
            b.clutter((0, 0.77, depth * 0.5), 0.55, 0.35, int(rng.integers(2, 6)), 0.07)
    elif kind == "office":
        for _ in range(int(rng.integers(1, 4))):
            x, z = rng.uniform(-0.5, 0.5) * width, rng.uniform(0.45, 0.85) * depth
            top = b.material(textured=0.5, glossy=0.3)
            legs = b.material(textured=0.0, metal=0.4)
            b.box((x, 0.74, z), (0.7, 0.02, 0.4), material=top)
            for dx in (-0.65, 0.65):
                for dz in (-0.35, 0.35):
                    b.cylinder((x + dx, 0, z + dz), 0.02, 0.72, material=legs)
            b.box((x, 0.76 + 0.22, z + 0.2), (0.3, 0.18, 0.015))  # monitor
            b.clutter((x, 0.76, z - 0.1), 0.6, 0.2, int(rng.integers(1, 5)), 0.07)
            b.box((x, 0.45, z - 0.7), (0.25, 0.03, 0.25))  # chair seat
            b.cylinder((x, 0, z - 0.7), 0.03, 0.42, material=legs)
        if rng.random() < 0.7:  # a shelf against a side wall
            side = rng.choice([-1.0, 1.0]) * (w - 0.2)
            mat = b.material(textured=0.5)
            for level in range(int(rng.integers(3, 6))):
                y = 0.3 + 0.4 * level
                b.box((side, y, depth * 0.5), (0.18, 0.015, 0.6), material=mat)
                b.clutter((side, y + 0.015, depth * 0.5), 0.15, 0.55, int(rng.integers(1, 4)),
                          0.05)
    elif kind == "corridor":
        for z in np.arange(rng.uniform(1, 2), depth - 0.5, rng.uniform(1.5, 3.0)):
            side = rng.choice([-1.0, 1.0])
            b.box((side * (w - 0.02), 1.0, z), (0.03, 1.0, 0.45))  # door
        b.clutter((0, 0, depth * 0.5), w * 0.8, depth * 0.4, int(rng.integers(0, 4)), 0.15)
    else:  # a living/bed room: a few pieces of furniture with things on them
        for _ in range(int(rng.integers(2, 5))):
            hx, hy, hz = rng.uniform(0.2, 1.0), rng.uniform(0.2, 0.9), rng.uniform(0.2, 0.8)
            x, z = rng.uniform(-w + hx, w - hx), rng.uniform(depth * 0.35, depth - hz)
            b.box((x, hy, z), (hx, hy, hz), float(rng.choice([0.0, rng.uniform(-0.4, 0.4)])))
            b.clutter((x, 2 * hy, z), hx, hz, int(rng.integers(0, 4)), 0.1)
        b.clutter((0, 0, depth * 0.6), w * 0.8, depth * 0.3, int(rng.integers(1, 5)), 0.22)
    height_cam = rng.uniform(0.5, 1.0) if rng.random() < 0.2 else rng.uniform(1.1, 1.8)
    origin = (rng.uniform(-0.5, 0.5) * w, height_cam, rng.uniform(0.15, 0.6))
    camera = _camera_looking(rng, origin, rng.uniform(-0.5, 0.5), math.radians(
        rng.uniform(-30, 8)), 3.0, (40.0, 90.0))
    return camera, _indoor_lights(rng, width, depth, height, open_back)


def _tabletop(b: _Builder) -> tuple[Camera, list[Light]]:
    rng = b.rng
    table_y = rng.uniform(0.7, 0.8)
    half = (rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.8))
    top = b.material(textured=0.8, glossy=0.35, metal=0.0, uv_scale=float(rng.uniform(1, 2)))
    b.box((0, table_y - 0.02, 0), (half[0], 0.02, half[1]), material=top)
    b.add("rectangle", rect_frame((0, 0, 0), (4, 0, 0), (0, 0, -4)),
          b.material(textured=0.7, uv_scale=4.0))
    wall_z = half[1] + rng.uniform(0.05, 1.0)
    b.add("rectangle", rect_frame((0, 1.5, wall_z), (4, 0, 0), (0, 1.5, 0)),
          b.material(textured=0.6, glossy=0.0, metal=0.0))
    b.clutter((0, table_y, 0), half[0] * 0.7, half[1] * 0.8, int(rng.integers(3, 10)), 0.06)
    distance = rng.uniform(0.45, 1.3)
    pitch = math.radians(rng.uniform(15, 50))
    yaw = rng.uniform(-0.4, 0.4)
    origin = (-math.sin(yaw) * distance * math.cos(pitch),
              table_y + distance * math.sin(pitch),
              -math.cos(yaw) * distance * math.cos(pitch))
    camera = _camera_looking(rng, origin, yaw, -pitch, 4.0, (40.0, 70.0))
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        colour = _light_colour(rng)
        pos = (rng.uniform(-1, 1), table_y + rng.uniform(0.5, 1.5), rng.uniform(-1.0, 0.3))
        if rng.random() < 0.5:
            a = rng.uniform(0.1, 0.4)
            lights.append(Light("area", tuple(float(c) for c in colour * rng.uniform(2, 8)),
                                position=pos, axis_u=(a, 0, 0), axis_v=(0, 0, a)))
        else:
            lights.append(Light("point", tuple(float(c) for c in colour * rng.uniform(0.5, 2)),
                                position=pos))
    sky = kelvin_rgb(rng.uniform(5000, 10000)) * rng.uniform(0.1, 0.6)
    lights.append(Light("constant", tuple(float(c) for c in sky)))
    return camera, lights


def _outdoor(b: _Builder) -> tuple[Camera, list[Light]]:
    rng = b.rng
    b.add("rectangle", rect_frame((0, 0, 20), (60, 0, 0), (0, 0, -60)),
          b.material(textured=0.9, glossy=0.05, metal=0.0, uv_scale=float(rng.uniform(8, 30))))
    for _ in range(int(rng.integers(2, 7))):  # buildings
        hx, hy, hz = rng.uniform(1.5, 6), rng.uniform(2, 10), rng.uniform(1.5, 6)
        x, z = rng.uniform(-25, 25), rng.uniform(8, 40)
        b.box((x, hy, z), (hx, hy, hz), rng.uniform(-0.6, 0.6),
              material=b.material(textured=0.7, glossy=0.1, uv_scale=float(rng.uniform(2, 6))))
    for _ in range(int(rng.integers(2, 8))):  # trees and poles
        x, z = rng.uniform(-10, 10), rng.uniform(3, 25)
        if rng.random() < 0.6:
            b.cylinder((x, 0, z), rng.uniform(0.08, 0.25), rng.uniform(1.5, 3.0))
            name = f"blob{len(b.meshes)}"
            b.meshes[name] = blob_mesh(rng, amplitude=0.35)
            r = rng.uniform(0.8, 2.0)
            b.add("mesh", affine((x, 2.2 + r, z), (r, 0, 0), (0, r, 0), (0, 0, r)), mesh=name)
        else:
            b.cylinder((x, 0, z), rng.uniform(0.04, 0.1), rng.uniform(2.5, 6.0))
    b.clutter((0, 0, 6), 5, 4, int(rng.integers(2, 8)), 0.35)
    origin = (rng.uniform(-2, 2), rng.uniform(1.2, 1.9), 0.0)
    camera = _camera_looking(rng, origin, rng.uniform(-0.4, 0.4),
                             math.radians(rng.uniform(-18, 6)), 2.0, (40.0, 90.0))
    sky = kelvin_rgb(rng.uniform(7000, 14000)) * rng.uniform(0.4, 1.5)
    lights = [Light("constant", tuple(float(c) for c in sky))]
    if rng.random() < 0.8:
        elevation, azimuth = math.radians(rng.uniform(10, 70)), rng.uniform(-math.pi, math.pi)
        direction = (math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                     math.cos(elevation) * math.cos(azimuth))
        sun = kelvin_rgb(rng.uniform(4000, 6500)) * rng.uniform(3.0, 10.0)
        lights.append(Light("sun", tuple(float(c) for c in sun), direction=direction))
    return camera, lights


@functools.lru_cache(maxsize=4)
def _split_textures(split: str, count: int) -> Tensor:
    from physlit_aug.scenes.photo_textures import texture_bank

    offset = 0 if split == "train" else 1
    return texture_bank(split, TEXTURE_SIZE, torch.Generator().manual_seed(1234 + offset),
                        count=count)


def random_scene(seed: int, split: str = "train", kind: str | None = None,
                 textures_per_scene: int = 8) -> MitsubaScene:
    """A random scene, a deterministic function of ``seed``, ``split`` and ``kind``.

    ``split`` picks the photo textures (:mod:`~physlit_aug.scenes.photo_textures`); ``kind``
    one of :data:`KINDS` (None: drawn from the seed with :data:`KIND_WEIGHTS`).
    """
    if split not in ("train", "eval"):
        raise ValueError(f"random_scene: split must be 'train' or 'eval', got {split!r}")
    rng = np.random.default_rng([seed, 0 if split == "train" else 1])
    if kind is None:
        kind = str(rng.choice(KINDS, p=KIND_WEIGHTS))
    if kind not in KINDS:
        raise ValueError(f"random_scene: kind must be one of {KINDS}, got {kind!r}")
    pool = _split_textures(split, 96)
    pick = torch.from_numpy(rng.choice(len(pool), size=textures_per_scene, replace=False))
    builder = _Builder(rng, pool[pick])
    if kind == "tabletop":
        camera, lights = _tabletop(builder)
    elif kind == "outdoor":
        camera, lights = _outdoor(builder)
    else:
        camera, lights = _room(builder, kind)
    return MitsubaScene(seed, split, kind, camera, builder.shapes, builder.materials, lights,
                        builder.textures, builder.meshes)
