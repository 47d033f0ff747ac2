"""Scene descriptions for the path-traced scenes of :mod:`physlit_aug.scenes.mitsuba`: plain
dataclasses (materials, shapes, lights, camera; world frame y up, metres) and the geometry they are
built from (affine frames of Mitsuba's unit shapes, torus and blob meshes generated here).

Nothing here imports Mitsuba: a description can be built, inspected and tested without it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from torch import Tensor

Vec3 = tuple[float, ...]
"""A 3-vector stored in a description (a tuple of three floats)."""
Vector = Sequence[float] | np.ndarray
"""A 3-vector argument: a sequence or an array."""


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
        forward = unit(np.subtract(self.target, self.origin))
        right = unit(np.cross(forward, self.up))
        down = np.cross(forward, right)
        return np.stack([right, down, forward])

    def to_camera(self, point: Vector) -> np.ndarray:
        return self.rotation() @ (np.asarray(point, dtype=np.float64) - np.asarray(self.origin))

    def to_world(self, point: Vector) -> np.ndarray:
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


def unit(v: Any) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / max(float(np.linalg.norm(v)), 1e-12)


def affine(centre: Vector, u: Vector, v: Vector,
           w: Vector) -> list[list[float]]:
    """4x4 affine matrix with columns ``u, v, w`` (scaled axes) and translation ``centre``."""
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u, v, w, centre
    return m.tolist()


def box_frame(centre: Vector, half: Vector, yaw: float = 0.0
              ) -> list[list[float]]:
    """Box ``[-1,1]^3`` scaled to half-extents ``half`` and turned by ``yaw`` about world y."""
    c, s = math.cos(yaw), math.sin(yaw)
    return affine(centre, (half[0] * c, 0.0, -half[0] * s), (0.0, half[1], 0.0),
                  (half[2] * s, 0.0, half[2] * c))


def rect_frame(centre: Vector, u: Vector, v: Vector
               ) -> list[list[float]]:
    """Rectangle spanned by half-extent vectors ``u``, ``v`` (normal ``u x v``)."""
    return affine(centre, u, v, unit(np.cross(u, v)))


def sphere_frame(centre: Vector, radius: float) -> list[list[float]]:
    return affine(centre, (radius, 0, 0), (0, radius, 0), (0, 0, radius))


def upright_frame(base: Vector, radius: float, height: float) -> list[list[float]]:
    """Unit cylinder/disk frame standing on ``base`` along world +y."""
    return affine(base, (radius, 0, 0), (0, 0, -radius), (0, height, 0))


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
                v.append(unit(v[a] + v[b]))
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
        centre = unit(rng.normal(size=3))
        width = rng.uniform(0.3, 0.9)
        radius += rng.uniform(-1, 1) * amplitude * np.exp(-((points - centre) ** 2).sum(1)
                                                          / width**2)
    return (points * radius[:, None]).astype(np.float32), np.asarray(faces, dtype=np.uint32)


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Approximate black-body colour (linear RGB, max 1) for 1000-12000 K."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.7 * (t - 60) ** -0.1332
    g = 99.47 * math.log(t) - 161.1 if t <= 66 else 288.1 * (t - 60) ** -0.0755
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5 * math.log(t - 10) - 305.0)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    return linear / linear.max()
