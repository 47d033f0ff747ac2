"""Procedural curved shapes for the estimators' training data: ellipsoids in front of one or two
planes, procedural textures, sky-like SH + sun (screen-space shadows) + sometimes a lamp, with
exact buffers (:func:`shapes_batch`). The rooms are boxes only; the shapes teach curved surfaces.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from physlit_aug.physics.color import kelvin_to_rgb, srgb_to_linear
from physlit_aug.physics.geometry import intrinsics_from_fov
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.sh import sh_project_directional
from physlit_aug.physics.shading import diffuse_shading, specular_radiance
from physlit_aug.physics.shadows import screen_space_visibility
from physlit_aug.scenes import auto_exposure

EPS = 1e-6
SHAPES_MAX_OBJECTS = 6
SHAPES_MAX_DEPTH = 30.0
"""Planes met farther than this (grazing rays) count as missed: the far wall takes over."""
SHAPES_FAR_WALL = 12.0
SHAPES_FORMAT = 3
"""Version of :func:`shapes_batch` output in the shapes cache key (bump when it changes)."""


def uniform(generator: torch.Generator, low: float, high: float, *shape: int) -> Tensor:
    return low + (high - low) * torch.rand(*shape, generator=generator)


def _random_rotation(generator: torch.Generator, count: int) -> Tensor:
    """Uniform random rotations ``(count,3,3)`` (QR of a Gaussian matrix, sign-fixed)."""
    q, r = torch.linalg.qr(torch.randn(count, 3, 3, generator=generator))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    det = torch.det(q)
    q[:, :, 0] = q[:, :, 0] * det[:, None]
    return q


NOISE_LATTICE = 32
NOISE_OCTAVES = 3


def lattice_noise(u: Tensor, v: Tensor, table: Tensor, index: Tensor) -> Tensor:
    """Fractal value noise in [0, 1]: smoothstep-interpolated random lattices, 3 octaves.

    Args:
        u, v: ``(N,)`` coordinates in lattice cells.
        table: ``(T, L, L)`` random values, one lattice per texture (wraps around).
        index: ``(N,)`` long, the texture of each coordinate.
    """
    size = table.shape[-1]
    flat = table.reshape(-1)
    total = torch.zeros_like(u)
    norm = 0.0
    for octave in range(NOISE_OCTAVES):
        scale, amplitude = 2.0**octave, 0.5**octave
        x, y = u * scale + 17.0 * octave, v * scale + 31.0 * octave
        ix, iy = torch.floor(x), torch.floor(y)
        fx, fy = x - ix, y - iy
        sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        ix, iy = ix.long() % size, iy.long() % size
        jx, jy = (ix + 1) % size, (iy + 1) % size
        base = index * size * size

        def at(row: Tensor, col: Tensor, base: Tensor = base) -> Tensor:
            return flat[base + row * size + col]

        bottom = at(iy, ix) + (at(iy, jx) - at(iy, ix)) * sx
        top = at(jy, ix) + (at(jy, jx) - at(jy, ix)) * sx
        total = total + amplitude * (bottom + (top - bottom) * sy)
        norm += amplitude
    return total / norm


def _random_colors(generator: torch.Generator, *shape: int) -> Tensor:
    """Linear albedo colours: a random hue mixed with grey at random saturation and value."""
    base = torch.rand(*shape, 3, generator=generator)
    grey = base.mean(-1, keepdim=True)
    saturation = torch.rand(*shape, 1, generator=generator)
    value = uniform(generator, 0.08, 0.9, *shape, 1)
    rgb = grey + saturation * (base - grey)
    rgb = rgb / rgb.amax(-1, keepdim=True).clamp_min(EPS) * value
    return srgb_to_linear(rgb.clamp(0.0, 1.0))


def shapes_batch(count: int, size: int, generator: torch.Generator) -> dict[str, Tensor]:
    """Ellipsoids in front of one or two planes, textured and lit; exact buffers.

    Returns the fields of a pool sample at ``(size, size)``: depth, normals, albedo, object_id,
    radiance, shading (``(B,C,H,W)``), exposure ``(B,)`` and the intrinsics ``K`` ``(B,3,3)``.
    """
    height = width = size
    fov = uniform(generator, 35.0, 85.0, count)
    K = intrinsics_from_fov(fov, height, width)
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                          torch.arange(width, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None],
                        (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None],
                        torch.ones(count, height, width)], dim=1)  # z = 1: t is z-depth
    inf = torch.full((count, 1, height, width), float("inf"))
    depth, normals = inf.clone(), torch.zeros(count, 3, height, width)
    object_id = torch.zeros(count, 1, height, width, dtype=torch.long)
    local = torch.zeros(count, 3, height, width)

    # Background planes: a wall-like plane and, half of the time, a floor-like one.
    for plane in range(2):
        normal = torch.randn(count, 3, generator=generator) * 0.35
        normal[:, 2] = -1.0
        if plane == 1:
            normal = torch.stack([normal[:, 0] * 0.3, -torch.ones(count),
                                  normal[:, 2] * 0.6], 1)
        normal = normal / normal.norm(dim=1, keepdim=True)
        anchor = torch.stack([torch.zeros(count), uniform(generator, 0.6, 1.5, count),
                              uniform(generator, 2.5, 9.0, count)], 1)
        if plane == 0:
            anchor[:, 1] = 0.0
        denominator = (normal[:, :, None, None] * rays).sum(1, keepdim=True)
        t = (normal * anchor).sum(1)[:, None, None, None] / denominator.clamp(max=-EPS)
        keep = (t > 0) & (t < depth) & (t < SHAPES_MAX_DEPTH)
        if plane == 1:
            keep &= (torch.rand(count, generator=generator) < 0.5)[:, None, None, None]
        depth = torch.where(keep, t, depth)
        normals = torch.where(keep, normal[:, :, None, None].expand_as(normals), normals)
        object_id = torch.where(keep, torch.full_like(object_id, plane), object_id)
        local = torch.where(keep, rays * t, local)

    # Ellipsoids: |S^-1 R^T (p - c)| = 1, normal ~ R S^-2 R^T (p - c).
    objects = torch.randint(1, SHAPES_MAX_OBJECTS + 1, (count,), generator=generator)
    for index in range(SHAPES_MAX_OBJECTS):
        z = uniform(generator, 1.2, 6.0, count)
        half_w = z * (width / 2.0) / K[:, 0, 0]
        centre = torch.stack([uniform(generator, -1.0, 1.0, count) * half_w,
                              uniform(generator, -1.0, 1.0, count) * half_w, z], 1)
        radius = z * uniform(generator, 0.08, 0.35, count)
        axes = radius[:, None] * uniform(generator, 0.4, 1.0, count, 3)
        spheres = torch.rand(count, generator=generator) < 0.35
        axes = torch.where(spheres[:, None], radius[:, None].expand(-1, 3), axes)
        rotation = _random_rotation(generator, count)
        to_local = rotation.transpose(1, 2) / axes[:, :, None]  # S^-1 R^T
        origin = torch.einsum("bij,bj->bi", to_local, -centre)[:, :, None, None]
        direction = torch.einsum("bij,bjhw->bihw", to_local, rays)
        a = (direction * direction).sum(1, keepdim=True)
        b = (origin * direction).sum(1, keepdim=True)
        c = (origin * origin).sum(1, keepdim=True) - 1.0
        disc = b * b - a * c
        t = (-b - disc.clamp_min(0.0).sqrt()) / a
        keep = (disc > 0) & (t > 0.05) & (t < depth) & (index < objects)[:, None, None, None]
        local_point = origin + direction * t
        gradient = torch.einsum("bij,bjhw->bihw", to_local.transpose(1, 2), local_point)
        gradient = gradient / gradient.norm(dim=1, keepdim=True).clamp_min(EPS)
        depth = torch.where(keep, t, depth)
        normals = torch.where(keep, gradient, normals)
        object_id = torch.where(keep, torch.full_like(object_id, 2 + index), object_id)
        local = torch.where(keep, local_point * radius[:, None, None, None], local)

    # Rays that escaped both planes (or met them beyond SHAPES_MAX_DEPTH): a far wall.
    escaped = ~torch.isfinite(depth)
    depth = torch.where(escaped, torch.full_like(depth, SHAPES_FAR_WALL), depth)
    normals = torch.where(escaped, torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
                          .expand_as(normals), normals)
    points = rays * depth
    local = torch.where(escaped, points, local)
    # Facing the camera (the ellipsoid gradient can point away at silhouettes numerically).
    flip = (normals * points).sum(1, keepdim=True) > 0
    normals = torch.where(flip, -normals, normals)

    # Materials: two colours per object mixed by fbm noise, spots or stripes.
    slots = SHAPES_MAX_OBJECTS + 2
    color_a = _random_colors(generator, count, slots)
    color_b = _random_colors(generator, count, slots)
    kind = torch.randint(0, 4, (count, slots), generator=generator)
    frequency = uniform(generator, 1.0, 8.0, count, slots)
    table = torch.rand(count * slots, NOISE_LATTICE, NOISE_LATTICE, generator=generator)
    flat_id = object_id[:, 0]
    batch_index = torch.arange(count)[:, None, None].expand_as(flat_id)

    def per_pixel(values: Tensor) -> Tensor:
        return values[batch_index, flat_id]

    freq = per_pixel(frequency)
    uu = (local[:, 0] + 0.7 * local[:, 2]) * freq
    vv = (local[:, 1] - 0.4 * local[:, 2]) * freq
    texture = batch_index * slots + flat_id
    noise = lattice_noise(uu.reshape(-1), vv.reshape(-1), table,
                          texture.reshape(-1)).view_as(uu)
    kinds = per_pixel(kind)
    mix = torch.where(kinds == 0, noise, torch.zeros_like(noise))
    mix = torch.where(kinds == 1, (noise > 0.55).float(), mix)
    mix = torch.where(kinds == 2, (torch.sin(uu * 3.0) > 0.3).float(), mix)
    mix = torch.where(kinds == 3, 0.15 * noise, mix)  # nearly plain
    a_col = per_pixel(color_a).permute(0, 3, 1, 2)
    b_col = per_pixel(color_b).permute(0, 3, 1, 2)
    albedo = a_col + (b_col - a_col) * mix[:, None]
    roughness = per_pixel(uniform(generator, 0.15, 1.0, count, slots))[:, None]
    f0 = per_pixel(torch.where(torch.rand(count, slots, generator=generator) < 0.6,
                               torch.full((count, slots), 0.04),
                               torch.zeros(count, slots)))[:, None].expand(-1, 3, -1, -1)

    # Lighting: sky-like SH + a sun (screen-space shadows) + sometimes a point lamp.
    sky_direction = torch.randn(count, 3, generator=generator)
    sky_direction[:, 1] = -sky_direction[:, 1].abs() - 0.5  # mostly from above (-y is up)
    sky_direction = sky_direction / sky_direction.norm(dim=1, keepdim=True)
    sky_color = kelvin_to_rgb(uniform(generator, 4000.0, 11000.0, count)).float()
    ambient = uniform(generator, 0.05, 0.6, count)[:, None] * sky_color
    sh = sh_project_directional(sky_direction, ambient * math.pi * uniform(
        generator, 0.3, 1.0, count)[:, None])
    sh[:, 0] = sh[:, 0] + ambient * math.sqrt(4.0 * math.pi) * 0.5  # uniform part: L00
    sun_direction = torch.randn(count, 3, generator=generator)
    sun_direction[:, 2] = -sun_direction[:, 2].abs() - 0.2  # toward the camera side
    sun_direction = sun_direction / sun_direction.norm(dim=1, keepdim=True)
    sun_color = kelvin_to_rgb(uniform(generator, 2700.0, 6500.0, count)).float()
    sun_power = uniform(generator, 1.0, 6.0, count) * (torch.rand(count, generator=generator)
                                                        < 0.85).float()
    sun = DirectionalLights(direction=sun_direction[:, None],
                            irradiance=(sun_power[:, None] * sun_color)[:, None])
    lamp_position = torch.stack([uniform(generator, -2.0, 2.0, count),
                                 uniform(generator, -2.0, 0.5, count),
                                 uniform(generator, 0.0, 3.0, count)], 1)
    lamp_color = kelvin_to_rgb(uniform(generator, 2500.0, 4000.0, count)).float()
    lamp_power = uniform(generator, 0.5, 4.0, count) * (torch.rand(count, generator=generator)
                                                        < 0.4).float()
    lamp = PointLights(position=lamp_position[:, None],
                       intensity=(lamp_power[:, None] * lamp_color)[:, None])
    lighting = Lighting(sh=sh, point_lights=lamp, directional_lights=sun)
    sun_visible = screen_space_visibility(points, depth, K, sun_direction[:, :, None, None],
                                          torch.full((count, 1, 1, 1), 6.0), steps=16)
    visibility = torch.cat([torch.ones_like(sun_visible), sun_visible], dim=1)
    shading = diffuse_shading(normals, lighting, points, visibility)
    specular = specular_radiance(normals, points, lighting, roughness, f0, visibility)
    radiance = albedo * shading + specular
    return {"depth": depth, "normals": normals, "albedo": albedo,
            "object_id": object_id.to(torch.uint8), "radiance": radiance, "shading": shading,
            "exposure": auto_exposure(radiance), "K": K}


__all__ = ["SHAPES_FORMAT", "lattice_noise", "shapes_batch", "uniform"]
