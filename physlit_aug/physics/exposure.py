"""Auto-exposure metering: the view's mean luminance under a lighting, measured on a regular
subsample of its pixels, and the gain that brings a lighting to a target luminance.

A camera with auto-exposure meters the total light; the metered radiance is the diffuse one
(albedo times shading clamped at 0, unshadowed) with the reflectance the relit image is formed
with (the ratio form's effective albedo, :mod:`physlit_aug.physics.cached`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields

from torch import Tensor

from physlit_aug.physics.cached import (
    PreparedRelight,
    prepare_diffuse,
    prepare_relight,
    relight_prepared,
)
from physlit_aug.physics.color import luminance, srgb_to_linear
from physlit_aug.physics.fitting import ratio_scene
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate

METER_MAX_SIDE = 64
"""Auto-exposure meters the view on a grid whose longer side is at most this."""


@dataclass(frozen=True)
class MeterGrid:
    """A regular subsample of a scene's pixels, where auto-exposure meters the view:
    ``normals``, camera-frame ``points`` and ``albedo``, all ``(B,3,h,w)``; ``prepared`` their
    :func:`~physlit_aug.physics.cached.prepare_diffuse` buffers (built here when not given)."""

    normals: Tensor
    points: Tensor
    albedo: Tensor
    prepared: PreparedRelight | None = None

    def __post_init__(self) -> None:
        if self.prepared is None:
            object.__setattr__(self, "prepared",
                               prepare_diffuse(self.normals, self.points, self.albedo))


def meter_grid(scene: SceneEstimate, image: Tensor, base: Lighting, srgb: bool = False,
               max_side: int = METER_MAX_SIDE,
               effective_albedo: Tensor | None = None) -> MeterGrid:
    """Every ``s``-th pixel of ``scene`` in both directions, ``s`` the smallest stride that keeps
    the longer side at most ``max_side``, with the reflectance the relit image is formed with
    there: the ratio form's effective albedo of ``image`` (linear RGB, or sRGB with ``srgb``;
    converted after subsampling) under ``base`` (the floored fitted lighting,
    :func:`~physlit_aug.physics.fitting.ratio_scene` and
    :func:`~physlit_aug.physics.cached.prepare_relight`), so that the meter sees what the output
    will show. Per pixel, hence the same for a whole
    image and for its strips; ``effective_albedo`` ``(B,3,H,W)``, where the caller has it at full
    resolution (:class:`~physlit_aug.physics.cached.PreparedRelight`), is subsampled instead of
    computed again (``image`` and ``base`` are then not needed)."""
    stride = max(1, math.ceil(max(scene.size) / max_side))
    grid = copy.copy(scene)
    for item in fields(scene):
        value = getattr(scene, item.name)
        if value is not None and item.name != "K":
            object.__setattr__(grid, item.name, value[:, :, ::stride, ::stride])
    K = scene.K.clone()  # pixel (s u, s v) of the full image is pixel (u, v) of the grid
    K[:, :2, :] = K[:, :2, :] / stride
    object.__setattr__(grid, "K", K)
    if effective_albedo is not None:
        albedo = effective_albedo[:, :, ::stride, ::stride]
    else:
        image = image[:, :, ::stride, ::stride]
        image = srgb_to_linear(image) if srgb else image
        albedo = prepare_relight(image, ratio_scene(grid, base)).effective_albedo.view_as(
            grid.normals)
    return MeterGrid(normals=grid.normals, points=depth_to_points(grid.depth, K), albedo=albedo)


def meter_luminance(lighting: Lighting, grid: MeterGrid) -> Tensor:
    """Mean luminance ``(B,)`` of the view under ``lighting`` as auto-exposure
    (:func:`~physlit_aug.lighting.auto_expose`) meters it: the diffuse radiance (albedo times
    shading clamped at 0, unshadowed) on ``grid``."""
    assert grid.prepared is not None
    radiance = relight_prepared(grid.prepared, lighting)  # albedo * diffuse shading
    return luminance(radiance, dim=1).mean(dim=(1, 2, 3)).to(lighting.sh.dtype)


def scale_to_luminance(lighting: Lighting, target: Tensor, grid: MeterGrid) -> Lighting:
    """The whole ``lighting`` (environment, lamps and suns) scaled by one gain per image so that
    its :func:`meter_luminance` on ``grid`` is ``target`` ``(B,)``."""
    dtype = lighting.sh.dtype
    gain = (target.to(dtype) / meter_luminance(lighting, grid).clamp_min(1e-8))[:, None, None]
    point, sun = lighting.point_lights, lighting.directional_lights
    return Lighting.trusted(  # a positive gain keeps every property of the lighting
        lighting.sh * gain,
        None if point is None else PointLights.trusted(point.position, point.intensity * gain),
        None if sun is None else DirectionalLights.trusted(sun.direction, sun.irradiance * gain))
