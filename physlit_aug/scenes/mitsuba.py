"""Path-traced scenes from an independent renderer (Mitsuba 3): training and evaluation data.

Optional dependency: ``pip install physlit-aug[render]``. Mitsuba is imported on first use.

``random_scene(seed, split, kind)`` describes a scene in plain dataclasses (geometry, materials,
lights, camera; world frame y up, metres) with domain randomisation: rooms, kitchens, offices,
corridors, close-ups of objects on a table and outdoor-like ground + sky + sun; boxes, planes,
spheres, capped cylinders, thin rods and boards, tori and blobs (meshes generated here);
textures cut from natural photographs (:mod:`physlit_aug.scenes.photo_textures`, by split);
diffuse, glossy (rough plastic) and metallic (rough conductor) materials; several coloured point,
spot and rectangular area lights, a constant sky and a directional sun; the heights, tilts,
rolls and fields of view (40-90 degrees) of real photos.

``render(scene, lighting, size, spp)`` path-traces it (``path`` integrator, interreflection up to
``max_depth`` bounces, wrapped in ``aov``) and returns, in this project's conventions (OpenCV
camera frame: x right, y down, z forward):

* ``image`` (3,H,W): linear RGB radiance (physical units of the scene's lights, not exposed);
* ``albedo`` (3,H,W): linear diffuse reflectance (Mitsuba's ``albedo`` AOV);
* ``normals`` (3,H,W): unit shading normals in the camera frame, oriented toward the camera;
* ``depth`` (1,H,W): z-depth along the optical axis in metres (Mitsuba's ``depth`` AOV is the
  distance along the ray; it is converted with each pixel centre's ray);
* ``mask`` (1,H,W) bool: pixels fully covered by geometry (no environment seen through them);
* ``K`` (3,3): intrinsics with pixel centres at integer coordinates
  (:func:`physlit_aug.physics.geometry.intrinsics_from_fov`).

:func:`read_shards` loads the shards that ``training/render_mitsuba.py`` writes.
"""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from physlit_aug.physics.geometry import intrinsics_from_fov

KINDS = ("room", "kitchen", "office", "corridor", "tabletop", "outdoor")
KIND_WEIGHTS = (0.22, 0.16, 0.16, 0.1, 0.2, 0.16)
VARIANT_ENV = "PHYSLIT_MITSUBA_VARIANT"
"""Environment variable naming the Mitsuba variant to use (default: :func:`choose_variant`)."""
LLVM_VARIANT, SCALAR_VARIANT = "llvm_ad_rgb", "scalar_rgb"
EVAL_SEED_OFFSET = 10_000_000
"""Evaluation scenes use seeds from here (training seeds start at 0)."""
TEXTURE_SIZE = (96, 96)
SAMPLER = "multijitter"

Vec3 = tuple[float, float, float]


# --------------------------------------------------------------------------- description


@dataclass
class Material:
    """``kind``: ``"diffuse"``, ``"plastic"`` (rough plastic: diffuse + glossy coat) or
    ``"metal"`` (rough conductor). ``rgb`` is the diffuse reflectance (the specular reflectance
    of a metal); ``texture`` indexes the scene's textures (replaces ``rgb`` as the diffuse
    reflectance), tiled ``uv_scale`` times; ``roughness`` is the GGX alpha."""

    kind: str
    rgb: Vec3
    texture: int | None = None
    uv_scale: float = 1.0
    roughness: float = 0.3


@dataclass
class Shape:
    """``kind``: ``"rectangle"`` ([-1,1]^2, z=0), ``"cube"`` ([-1,1]^3), ``"sphere"`` (unit),
    ``"cylinder"`` (unit radius, z in [0,1], open), ``"disk"`` (unit) or ``"mesh"`` (``mesh``
    names an entry of the scene's meshes). ``to_world`` is the 4x4 affine matrix placing it."""

    kind: str
    to_world: list[list[float]]
    material: int
    mesh: str | None = None


@dataclass
class Light:
    """``kind``: ``"point"`` (``position``, ``rgb`` radiant intensity W/sr), ``"spot"``
    (``position``, ``target``, ``rgb`` intensity, ``cutoff_deg``), ``"area"`` (a rectangle at
    ``position`` spanned by ``axis_u``/``axis_v`` half-extents, emitting ``rgb`` radiance on
    the side of ``axis_u x axis_v``), ``"constant"`` (environment radiance ``rgb``) or ``"sun"``
    (``direction`` toward the sun, ``rgb`` irradiance on a surface facing it)."""

    kind: str
    rgb: Vec3
    position: Vec3 = (0.0, 0.0, 0.0)
    target: Vec3 = (0.0, 0.0, 1.0)
    direction: Vec3 = (0.0, 1.0, 0.0)
    axis_u: Vec3 = (0.5, 0.0, 0.0)
    axis_v: Vec3 = (0.0, 0.0, 0.5)
    cutoff_deg: float = 30.0


@dataclass
class Camera:
    """Pinhole camera at ``origin`` looking at ``target`` with ``up`` (world); ``fov_deg`` is the
    horizontal field of view."""

    origin: Vec3
    target: Vec3
    up: Vec3
    fov_deg: float

    def rotation(self) -> np.ndarray:
        """World-to-camera rotation ``R`` (rows: camera x right, y down, z forward in world
        coordinates): ``p_cam = R @ (p_world - origin)``."""
        forward = _unit(np.subtract(self.target, self.origin))
        right = _unit(np.cross(forward, self.up))
        down = np.cross(forward, right)
        return np.stack([right, down, forward])

    def to_camera(self, point: Sequence[float]) -> np.ndarray:
        return self.rotation() @ (np.asarray(point, dtype=np.float64) - np.asarray(self.origin))

    def to_world(self, point: Sequence[float]) -> np.ndarray:
        return np.asarray(self.origin) + self.rotation().T @ np.asarray(point, dtype=np.float64)


@dataclass
class MitsubaScene:
    """A scene description: everything :func:`to_mitsuba` needs, plain data."""

    seed: int
    split: str
    kind: str
    camera: Camera
    shapes: list[Shape]
    materials: list[Material]
    lights: list[Light]
    textures: Tensor  # (T,3,h,w) linear RGB
    meshes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


# --------------------------------------------------------------------------- geometry helpers


def _unit(v: Any) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _frame(centre: Sequence[float], u: Sequence[float], v: Sequence[float],
           w: Sequence[float]) -> list[list[float]]:
    """4x4 affine matrix with columns ``u, v, w`` (scaled axes) and translation ``centre``."""
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u, v, w, centre
    return m.tolist()


def _box(centre: Sequence[float], half: Sequence[float], yaw: float = 0.0) -> list[list[float]]:
    c, s = math.cos(yaw), math.sin(yaw)
    return _frame(centre, (half[0] * c, 0.0, -half[0] * s), (0.0, half[1], 0.0),
                  (half[2] * s, 0.0, half[2] * c))


def _rect(centre: Sequence[float], u: Sequence[float], v: Sequence[float]) -> list[list[float]]:
    """Rectangle spanned by half-extent vectors ``u``, ``v`` (normal ``u x v``)."""
    return _frame(centre, u, v, _unit(np.cross(u, v)))


def _sphere(centre: Sequence[float], radius: float) -> list[list[float]]:
    return _frame(centre, (radius, 0, 0), (0, radius, 0), (0, 0, radius))


def _upright(base: Sequence[float], radius: float, height: float) -> list[list[float]]:
    """Unit cylinder/disk frame standing on ``base`` along world +y."""
    return _frame(base, (radius, 0, 0), (0, 0, -radius), (0, height, 0))


def torus_mesh(major: float, minor: float, rings: int = 32, sides: int = 16
               ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V,3)`` and triangles ``(F,3)`` of a torus about the z axis."""
    a = np.linspace(0, 2 * np.pi, rings, endpoint=False)[:, None]
    b = np.linspace(0, 2 * np.pi, sides, endpoint=False)[None, :]
    r = major + minor * np.cos(b)
    verts = np.stack(np.broadcast_arrays(r * np.cos(a), r * np.sin(a), minor * np.sin(b)), -1)
    i, j = np.meshgrid(np.arange(rings), np.arange(sides), indexing="ij")
    i2, j2 = (i + 1) % rings, (j + 1) % sides
    quad = np.stack([i * sides + j, i2 * sides + j, i2 * sides + j2, i * sides + j2], -1)
    faces = np.concatenate([quad[..., [0, 1, 2]], quad[..., [0, 2, 3]]]).reshape(-1, 3)
    return verts.reshape(-1, 3).astype(np.float32), faces.astype(np.uint32)


def blob_mesh(rng: np.random.Generator, subdivisions: int = 3, bumps: int = 4,
              amplitude: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere (icosphere) displaced by a few random smooth bumps: a rock, bush or fruit."""
    t = (1 + 5**0.5) / 2
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
             (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v = [np.asarray(p, dtype=np.float64) / np.linalg.norm(p) for p in verts]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def middle(a: int, b: int, cache: dict[tuple[int, int], int] = cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                v.append(_unit(v[a] + v[b]))
                cache[key] = len(v) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    points = np.stack(v)
    radius = np.ones(len(points))
    for _ in range(bumps):
        centre = _unit(rng.normal(size=3))
        width = rng.uniform(0.3, 0.9)
        radius += rng.uniform(-1, 1) * amplitude * np.exp(-((points - centre) ** 2).sum(1)
                                                          / width**2)
    return (points * radius[:, None]).astype(np.float32), np.asarray(faces, dtype=np.uint32)


# --------------------------------------------------------------------------- random scenes


def _kelvin_rgb(kelvin: float) -> np.ndarray:
    """Approximate black-body colour (linear RGB, max 1) for 1000-12000 K."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.7 * (t - 60) ** -0.1332
    g = 99.47 * math.log(t) - 161.1 if t <= 66 else 288.1 * (t - 60) ** -0.0755
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5 * math.log(t - 10) - 305.0)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    return linear / linear.max()


def _light_colour(rng: np.random.Generator) -> np.ndarray:
    """Mostly warm-to-cool white lights; sometimes a saturated coloured one."""
    if rng.random() < 0.2:
        hue = rng.random()
        c = np.clip(np.abs((hue * 6 + np.array([0, 4, 2])) % 6 - 3) - 1, 0, 1)
        return 0.3 + 0.7 * c
    return _kelvin_rgb(rng.uniform(2500, 7500))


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

    def box(self, centre: Sequence[float], half: Sequence[float], yaw: float = 0.0,
            material: int | None = None) -> None:
        self.add("cube", _box(centre, half, yaw), material)

    def cylinder(self, base: Sequence[float], radius: float, height: float,
                 material: int | None = None) -> None:
        mat = self.material() if material is None else material
        self.add("cylinder", _upright(base, radius, height), mat)
        top = (base[0], base[1] + height, base[2])
        self.add("disk", _frame(top, (radius, 0, 0), (0, 0, -radius), (0, 1, 0)), mat)

    def object_on(self, x: float, y: float, z: float, scale: float) -> None:
        """One random object standing on the surface at height ``y``."""
        rng = self.rng
        kind = rng.choice(["sphere", "cylinder", "torus", "blob", "box", "rod", "board"],
                          p=[0.2, 0.2, 0.12, 0.16, 0.16, 0.08, 0.08])
        s = scale * rng.uniform(0.5, 1.5)
        if kind == "sphere":
            self.add("sphere", _sphere((x, y + s, z), s))
        elif kind == "cylinder":
            self.cylinder((x, y, z), s * rng.uniform(0.3, 0.9), s * rng.uniform(1.0, 4.0))
        elif kind == "torus":
            name = f"torus{len(self.meshes)}"
            ratio = rng.uniform(0.15, 0.45)
            self.meshes[name] = torus_mesh(1.0, ratio)
            tilt = rng.uniform(0, math.pi / 2)
            c, sn = math.cos(tilt), math.sin(tilt)
            lift = s * (ratio + (1 + ratio) * abs(sn)) if tilt > 0.1 else s * ratio
            self.add("mesh", _frame((x, y + lift, z), (s, 0, 0), (0, s * sn, s * c),
                                    (0, s * c, -s * sn)), mesh=name)
        elif kind == "blob":
            name = f"blob{len(self.meshes)}"
            self.meshes[name] = blob_mesh(rng)
            sy = s * rng.uniform(0.6, 1.2)
            self.add("mesh", _frame((x, y + 0.8 * sy, z), (s, 0, 0), (0, sy, 0), (0, 0, s)),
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
                e1 = _unit(np.cross(d, (0, 1, 0))) * r
                self.add("cylinder", _frame((x - d[0] / 2, y + r, z - d[2] / 2), e1,
                                            np.cross(_unit(d), e1), d))
        else:  # board: a thin upright panel (book, picture, screen)
            self.box((x, y + s, z), (s * rng.uniform(0.5, 1.2), s, s * 0.06),
                     rng.uniform(0, math.pi))

    def clutter(self, centre: Sequence[float], half_x: float, half_z: float, count: int,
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
        self.add("rectangle", _rect((0, 0, d / 2), (w, 0, 0), (0, 0, -d / 2)), floor)
        self.add("rectangle", _rect((0, h, d / 2), (w, 0, 0), (0, 0, d / 2)), ceiling)
        self.add("rectangle", _rect((0, h / 2, d), (w, 0, 0), (0, h / 2, 0)), walls)
        other = self.material(textured=0.5, glossy=0.1, metal=0.0) if self.rng.random() < 0.4 \
            else walls
        self.add("rectangle", _rect((-w, h / 2, d / 2), (0, 0, d / 2), (0, h / 2, 0)), other)
        self.add("rectangle", _rect((w, h / 2, d / 2), (0, 0, d / 2), (0, h / 2, 0)), walls)
        if not open_back:
            self.add("rectangle", _rect((0, h / 2, 0), (w, 0, 0), (0, h / 2, 0)), walls)


def _camera_looking(rng: np.random.Generator, origin: Sequence[float], yaw: float,
                    pitch: float, roll_sd: float, fov: tuple[float, float]) -> Camera:
    forward = np.array([math.sin(yaw) * math.cos(pitch), math.sin(pitch),
                        math.cos(yaw) * math.cos(pitch)])
    roll = float(np.clip(rng.normal(0, roll_sd), -3 * roll_sd, 3 * roll_sd))
    right = _unit(np.cross(forward, (0, 1, 0)))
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
        colour = _kelvin_rgb(rng.uniform(6000, 12000)) * rng.uniform(1.0, 4.0)
        lights.append(Light("area", tuple(float(c) for c in colour),
                            position=(side, rng.uniform(1.2, 1.8), rng.uniform(0.3, 0.8) * depth),
                            axis_u=(0, 0, a * np.sign(side)), axis_v=(0, b, 0)))
    if open_back or rng.random() < 0.5:
        sky = _kelvin_rgb(rng.uniform(5500, 11000)) * rng.uniform(0.05, 0.5)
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
    b.add("rectangle", _rect((0, 0, 0), (4, 0, 0), (0, 0, -4)),
          b.material(textured=0.7, uv_scale=4.0))
    wall_z = half[1] + rng.uniform(0.05, 1.0)
    b.add("rectangle", _rect((0, 1.5, wall_z), (4, 0, 0), (0, 1.5, 0)),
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
    sky = _kelvin_rgb(rng.uniform(5000, 10000)) * rng.uniform(0.1, 0.6)
    lights.append(Light("constant", tuple(float(c) for c in sky)))
    return camera, lights


def _outdoor(b: _Builder) -> tuple[Camera, list[Light]]:
    rng = b.rng
    b.add("rectangle", _rect((0, 0, 20), (60, 0, 0), (0, 0, -60)),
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
            b.add("mesh", _frame((x, 2.2 + r, z), (r, 0, 0), (0, r, 0), (0, 0, r)), mesh=name)
        else:
            b.cylinder((x, 0, z), rng.uniform(0.04, 0.1), rng.uniform(2.5, 6.0))
    b.clutter((0, 0, 6), 5, 4, int(rng.integers(2, 8)), 0.35)
    origin = (rng.uniform(-2, 2), rng.uniform(1.2, 1.9), 0.0)
    camera = _camera_looking(rng, origin, rng.uniform(-0.4, 0.4),
                             math.radians(rng.uniform(-18, 6)), 2.0, (40.0, 90.0))
    sky = _kelvin_rgb(rng.uniform(7000, 14000)) * rng.uniform(0.4, 1.5)
    lights = [Light("constant", tuple(float(c) for c in sky))]
    if rng.random() < 0.8:
        elevation, azimuth = math.radians(rng.uniform(10, 70)), rng.uniform(-math.pi, math.pi)
        direction = (math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                     math.cos(elevation) * math.cos(azimuth))
        sun = _kelvin_rgb(rng.uniform(4000, 6500)) * rng.uniform(3.0, 10.0)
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


# --------------------------------------------------------------------------- Mitsuba


def _probe_llvm() -> bool:
    """Whether the LLVM variant renders in this environment (probed in a subprocess: a broken
    libLLVM aborts the process that loads it)."""
    code = ("import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); s = mi.load_dict("
            "{'type': 'scene', 'e': {'type': 'constant'}, 'b': {'type': 'sphere', 'center': "
            "[0, 0, 3]}, 'integrator': {'type': 'path'}, 'sensor': {'type': 'perspective', "
            "'film': {'type': 'hdrfilm', 'width': 4, 'height': 4}}}); mi.render(s, spp=1)")
    try:
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120,
                                check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


@functools.lru_cache(maxsize=1)
def choose_variant() -> str:
    """:data:`VARIANT_ENV` if set; else ``llvm_ad_rgb`` where ``DRJIT_LIBLLVM_PATH`` names a
    libLLVM that works (much faster); else ``scalar_rgb`` (always available)."""
    chosen = os.environ.get(VARIANT_ENV)
    if chosen:
        return chosen
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path and Path(path).exists() and _probe_llvm():
        return LLVM_VARIANT
    return SCALAR_VARIANT


def mitsuba_module(variant: str | None = None, threads: int | None = None) -> Any:
    """Import Mitsuba, set ``variant`` (default :func:`choose_variant`) and, if given, the number
    of render threads.

    Raises:
        ImportError: Mitsuba is not installed (with the install command).
    """
    try:
        import drjit
        import mitsuba
    except ImportError as error:
        raise ImportError("path-traced scenes need Mitsuba 3: pip install 'physlit-aug[render]' "
                          "(or pip install mitsuba)") from error
    wanted = variant or choose_variant()
    if mitsuba.variant() != wanted:
        mitsuba.set_variant(wanted)
    if threads is not None:
        drjit.set_thread_count(threads)
    return mitsuba


def _rgb(value: Sequence[float]) -> dict[str, Any]:
    return {"type": "rgb", "value": [float(x) for x in value]}


def _bsdf(mi: Any, scene: MitsubaScene, material: Material) -> dict[str, Any]:
    reflectance: dict[str, Any] = _rgb(material.rgb)
    if material.texture is not None:
        array = scene.textures[material.texture].permute(1, 2, 0).contiguous().numpy()
        reflectance = {"type": "bitmap", "bitmap": mi.Bitmap(array.astype(np.float32)),
                       "raw": True, "filter_type": "bilinear",
                       "to_uv": mi.ScalarTransform4f().scale([material.uv_scale,
                                                              material.uv_scale, 1.0])}
    if material.kind == "metal":
        inner = {"type": "roughconductor", "material": "none", "alpha": material.roughness,
                 "specular_reflectance": _rgb(material.rgb)}
    elif material.kind == "plastic":
        inner = {"type": "roughplastic", "alpha": material.roughness,
                 "diffuse_reflectance": reflectance}
    else:
        inner = {"type": "diffuse", "reflectance": reflectance}
    return {"type": "twosided", "material": inner}


def _mesh(mi: Any, name: str, vertices: np.ndarray, faces: np.ndarray, bsdf: Any) -> Any:
    props = mi.Properties()
    props["bsdf"] = bsdf
    mesh = mi.Mesh(name, len(vertices), len(faces), props=props, has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = vertices.astype(np.float32).ravel()
    params["faces"] = faces.astype(np.uint32).ravel()
    params.update()
    return mesh


def _emitter(mi: Any, light: Light) -> dict[str, Any]:
    if light.kind == "point":
        return {"type": "point", "position": list(light.position), "intensity": _rgb(light.rgb)}
    if light.kind == "spot":
        return {"type": "spot", "intensity": _rgb(light.rgb), "cutoff_angle": light.cutoff_deg,
                "beam_width": 0.7 * light.cutoff_deg,
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=list(light.position), target=list(light.target),
                    up=list(_orthogonal(np.subtract(light.target, light.position))))}
    if light.kind == "constant":
        return {"type": "constant", "radiance": _rgb(light.rgb)}
    if light.kind == "sun":
        return {"type": "directional", "direction": [-float(x) for x in _unit(light.direction)],
                "irradiance": _rgb(light.rgb)}
    raise ValueError(f"unknown light kind {light.kind!r}")


def _orthogonal(v: np.ndarray) -> np.ndarray:
    axis = np.array([0.0, 1.0, 0.0]) if abs(_unit(v)[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return _unit(np.cross(v, axis))


def to_mitsuba(scene: MitsubaScene, lighting: Sequence[Light] | None = None,
               size: tuple[int, int] = (128, 160), spp: int = 64, max_depth: int = 5,
               aovs: bool = True) -> dict[str, Any]:
    """The Mitsuba scene dictionary (for ``mi.load_dict``) of ``scene`` lit by ``lighting``
    (default: the scene's own lights), rendered at ``size`` = (H, W) with ``spp`` samples per
    pixel, ``max_depth`` path vertices (>= 4: interreflection) and, with ``aovs``, depth,
    shading-normal and albedo outputs beside the image."""
    mi = mitsuba_module()
    height, width = size
    camera = scene.camera
    integrator: dict[str, Any] = {"type": "path", "max_depth": int(max_depth)}
    if aovs:
        integrator = {"type": "aov", "aovs": "dd:depth,nn:sh_normal,alb:albedo",
                      "img": integrator}
    result: dict[str, Any] = {
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective", "fov": float(camera.fov_deg), "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(camera.origin),
                                                       target=list(camera.target),
                                                       up=list(camera.up)),
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgba"},
            "sampler": {"type": SAMPLER, "sample_count": int(spp)},
        },
    }
    bsdfs = [mi.load_dict(_bsdf(mi, scene, m)) for m in scene.materials]
    for index, shape in enumerate(scene.shapes):
        if shape.kind == "mesh":
            assert shape.mesh is not None
            vertices, faces = scene.meshes[shape.mesh]
            homogeneous = np.c_[vertices, np.ones(len(vertices))] @ np.asarray(shape.to_world).T
            result[f"shape{index}"] = _mesh(mi, f"shape{index}", homogeneous[:, :3], faces,
                                            bsdfs[shape.material])
        else:
            result[f"shape{index}"] = {"type": shape.kind, "bsdf": bsdfs[shape.material],
                                       "to_world": mi.ScalarTransform4f(shape.to_world)}
    black = {"type": "diffuse", "reflectance": _rgb((0.0, 0.0, 0.0))}
    for index, light in enumerate(scene.lights if lighting is None else lighting):
        if light.kind == "area":
            result[f"light{index}"] = {
                "type": "rectangle", "to_world": mi.ScalarTransform4f(
                    _rect(light.position, light.axis_u, light.axis_v)),
                "bsdf": black, "emitter": {"type": "area", "radiance": _rgb(light.rgb)}}
        else:
            result[f"light{index}"] = _emitter(mi, light)
    return result


def pixel_rays(K: Tensor, height: int, width: int) -> Tensor:
    """Camera-frame directions ``K^-1 (u, v, 1)`` through the pixel centres, ``(3,H,W)``
    (z component 1)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    K = K.double()
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)])


def render(scene: MitsubaScene, lighting: Sequence[Light] | None = None,
           size: tuple[int, int] = (128, 160), spp: int = 64, seed: int = 0,
           max_depth: int = 5, aovs: bool = True) -> dict[str, Tensor]:
    """Path-trace ``scene`` under ``lighting`` (default its own lights); see the module
    docstring for the returned maps (float32 tensors; ``mask`` bool). Without ``aovs`` only
    ``image`` and ``K`` are returned."""
    mi = mitsuba_module()
    height, width = size
    loaded = mi.load_dict(to_mitsuba(scene, lighting, size, spp, max_depth, aovs))
    mi.render(loaded, spp=spp, seed=seed)
    bitmap = loaded.sensors()[0].film().bitmap(raw=False)
    channels = {name: np.atleast_3d(np.array(part, dtype=np.float32))
                for name, part in bitmap.split()}
    root = channels.get("<root>", next(iter(channels.values())))
    K = intrinsics_from_fov(scene.camera.fov_deg, height, width, dtype=torch.float64)[0]
    image = torch.from_numpy(root[..., :3].copy()).permute(2, 0, 1).float()
    out = {"image": image, "K": K.float()}
    if not aovs:
        return out
    alpha = torch.from_numpy(root[..., 3].copy())
    distance = torch.from_numpy(channels["dd"][..., 0].copy()).double()
    rays = pixel_rays(K, height, width)
    norm = rays.norm(dim=0)
    depth = distance / norm  # z = t cos(angle to the axis) for the pixel centre's ray
    world_n = torch.from_numpy(channels["nn"].copy()).double().permute(2, 0, 1)
    rotation = torch.from_numpy(scene.camera.rotation())
    normals = torch.einsum("ij,jhw->ihw", rotation, world_n)
    normals = normals / normals.norm(dim=0, keepdim=True).clamp_min(1e-8)
    facing = (normals * rays).sum(dim=0, keepdim=True) > 0  # pointing away from the camera
    normals = torch.where(facing, -normals, normals)
    mask = (alpha > 0.999) & torch.isfinite(depth) & (depth > 0)
    normals = torch.where(mask[None], normals, torch.zeros_like(normals))
    depth = torch.where(mask, depth, torch.zeros_like(depth))
    albedo = torch.from_numpy(channels["alb"].copy()).permute(2, 0, 1).float()
    return {**out, "albedo": albedo, "normals": normals.float(), "depth": depth[None].float(),
            "mask": mask[None]}


def exposure_for(image: Tensor, target: float = 0.18) -> float:
    """Gain that brings the image's mean luminance to ``target`` (an averaging auto-exposure)."""
    weights = torch.tensor([0.2126, 0.7152, 0.0722], dtype=image.dtype)
    mean = float((image * weights[:, None, None]).sum(0).mean())
    return target / max(mean, 1e-8)


# --------------------------------------------------------------------------- target lightings


def added_lamp(scene: MitsubaScene, depth: Tensor, mask: Tensor, K: Tensor,
               rng: np.random.Generator, source_image: Tensor) -> tuple[Light, np.ndarray]:
    """A point lamp for the relight evaluation: on the camera ray to a visible surface point in
    the upper 70% of the view, at 35-75% of its distance (free space by construction), with an
    intensity that brings about the view's mean irradiance at the median scene distance.

    Returns the light (world frame) and its position in the camera frame."""
    height, width = depth.shape[-2:]
    valid = mask[0].clone()
    valid[int(0.7 * height):] = False
    rows, cols = torch.nonzero(valid, as_tuple=True)
    if len(rows) == 0:
        rows, cols = torch.nonzero(mask[0], as_tuple=True)
    pick = int(rng.integers(len(rows)))
    r, c = int(rows[pick]), int(cols[pick])
    ray = pixel_rays(K, height, width)[:, r, c]
    anchor = ray * float(depth[0, r, c])
    position_cam = (anchor * rng.uniform(0.35, 0.75)).numpy()
    median = float(depth[mask].median()) if mask.any() else 2.0
    weights = torch.tensor([0.2126, 0.7152, 0.0722])
    mean_radiance = float((source_image * weights[:, None, None]).sum(0).mean())
    # A diffuse surface of albedo 0.5 at the median distance facing the lamp gets
    # 0.5 * I / d^2 / pi radiance: size I to add 0.5-1.5x the view's mean radiance.
    share = rng.uniform(0.5, 1.5)
    intensity = share * mean_radiance * math.pi / 0.5 * median**2
    colour = _kelvin_rgb(rng.uniform(2700, 4500))
    colour = colour / float((colour * weights.numpy()).sum())
    world = scene.camera.to_world(position_cam)
    lamp = Light("point", tuple(float(x) for x in intensity * colour),
                 position=tuple(float(x) for x in world))
    return lamp, position_cam


def added_sun(scene: MitsubaScene, rng: np.random.Generator, source_image: Tensor
              ) -> tuple[Light, np.ndarray]:
    """A sun for the relight evaluation of an outdoor scene: 20-65 degrees above the horizon,
    irradiance about 1-3x the view's mean irradiance. Returns the light and its direction in the
    camera frame (unit, toward the sun)."""
    elevation, azimuth = math.radians(rng.uniform(20, 65)), rng.uniform(-math.pi, math.pi)
    direction = np.array([math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                          math.cos(elevation) * math.cos(azimuth)])
    weights = torch.tensor([0.2126, 0.7152, 0.0722])
    mean_radiance = float((source_image * weights[:, None, None]).sum(0).mean())
    colour = _kelvin_rgb(rng.uniform(4500, 6500))
    colour = colour / float((colour * weights.numpy()).sum())
    irradiance = rng.uniform(1.0, 3.0) * mean_radiance * math.pi * colour
    sun = Light("sun", tuple(float(x) for x in irradiance), direction=tuple(direction))
    return sun, scene.camera.rotation() @ direction


def render_example(scene: MitsubaScene, size: tuple[int, int] = (128, 160), spp: int = 64,
                   max_depth: int = 5, relight: bool = False) -> dict[str, Tensor]:
    """One shard row: the scene's maps (:func:`render`) with the image auto-exposed
    (:func:`exposure_for`; ``exposure`` is the gain), ``fov_deg``, ``seed`` and ``kind`` (index
    into :data:`KINDS`).

    With ``relight``, also the exact render of a known lighting change that
    :func:`physlit_aug.relight` can express: the scene's lights plus a point lamp
    (:func:`added_lamp`; outdoor scenes: plus a sun, :func:`added_sun`). ``target_image`` is
    that render at the same exposure (linear; the added light's image is rendered alone and
    added, light being additive); ``target_lamp_on``, ``target_lamp_position`` (camera frame,
    metres), ``target_lamp_intensity``, ``target_sun_on``, ``target_sun_direction`` (camera
    frame, unit, toward the sun) and ``target_sun_irradiance`` describe the added light in the
    exposed image's units (see ``benchmarks/transfer_eval.py`` for the relight parameters).
    """
    out = render(scene, size=size, spp=spp, seed=scene.seed % 2**31, max_depth=max_depth)
    gain = exposure_for(out["image"])
    example = {
        "image": out["image"] * gain, "albedo": out["albedo"], "normals": out["normals"],
        "depth": out["depth"], "mask": out["mask"],
        "fov_deg": torch.tensor(scene.camera.fov_deg, dtype=torch.float32),
        "seed": torch.tensor(scene.seed, dtype=torch.int64),
        "exposure": torch.tensor(gain, dtype=torch.float32),
        "kind": torch.tensor(KINDS.index(scene.kind), dtype=torch.int64),
    }
    if not relight:
        return example
    rng = np.random.default_rng([scene.seed, 7])
    zero3 = torch.zeros(3)
    lamp_on = scene.kind != "outdoor"
    if lamp_on:
        light, position = added_lamp(scene, out["depth"], out["mask"], out["K"].double(), rng,
                                     out["image"])
        example.update(target_lamp_position=torch.tensor(position, dtype=torch.float32),
                       target_lamp_intensity=torch.tensor(light.rgb) * gain,
                       target_sun_direction=torch.tensor([0.0, -1.0, 0.0]),
                       target_sun_irradiance=zero3)
    else:
        light, direction = added_sun(scene, rng, out["image"])
        example.update(target_lamp_position=torch.tensor([0.0, 0.0, 1.0]),
                       target_lamp_intensity=zero3,
                       target_sun_direction=torch.tensor(direction, dtype=torch.float32),
                       target_sun_irradiance=torch.tensor(light.rgb) * gain)
    example["target_lamp_on"] = torch.tensor(lamp_on)
    example["target_sun_on"] = torch.tensor(not lamp_on)
    # The area lights' rectangles stay as (dark) geometry: they occlude the added light.
    occluders = [replace(x, rgb=(0.0, 0.0, 0.0)) for x in scene.lights if x.kind == "area"]
    added = render(scene, [*occluders, light], size=size, spp=spp,
                   seed=(scene.seed + 1) % 2**31, max_depth=max_depth, aovs=False)["image"]
    example["target_image"] = (out["image"] + added) * gain
    return example


# --------------------------------------------------------------------------- shards


def read_shards(folder: str | Path) -> dict[str, Tensor]:
    """Every ``shard_*.safetensors`` of ``folder`` concatenated along the first dimension, in
    shard order (see ``training/render_mitsuba.py`` for the keys).

    Raises:
        FileNotFoundError: ``folder`` has no shard.
        ValueError: a shard lacks a key the first one has (names the shard).
    """
    from safetensors.torch import load_file

    paths = sorted(Path(folder).glob("shard_*.safetensors"))
    if not paths:
        raise FileNotFoundError(f"no shard_*.safetensors in {folder}")
    parts: dict[str, list[Tensor]] = {}
    for path in paths:
        tensors = load_file(str(path))
        if parts and set(tensors) != set(parts):
            raise ValueError(f"{path}: keys {sorted(tensors)} differ from the first shard's "
                             f"{sorted(parts)}")
        for key, value in tensors.items():
            parts.setdefault(key, []).append(value)
    return {key: torch.cat(values) for key, values in parts.items()}


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """The ``manifest.json`` of a shard folder."""
    return dict(json.loads((Path(folder) / "manifest.json").read_text()))
