"""Render procedural rooms: exact buffers from primary rays, shadows from shadow rays.

Image formation is the one of :mod:`physlit_aug.physics.shading` (no re-implementation here):

    radiance = albedo * diffuse_shading(n, lighting, p, V) + specular_radiance(n, p, ..., V)

with hard-shadow visibility ``V`` (:func:`~physlit_aug.scenes.raycast.light_visibility`) for the
point and directional lights; the SH environment (sky and interreflections) is unshadowed.
Scenes are shaded in groups by which of their lights are on (:func:`shade`): bit-identical to
shading every scene with every light, at the cost of the lights that shine. The
geometry and materials (:class:`RoomGeometry`) do not depend on the lighting, so a room relit by
:func:`render_room` with another lighting has bit-identical depth, normals and albedo.

Surface coordinates for the textures (metres): floor and ceiling use world ``(x, z)``; walls use
:func:`~physlit_aug.scenes.raycast.wall_coordinates`; the window uses its wall's coordinates
relative to its lower-left corner; a box face uses the box-frame coordinates of the two axes
other than its normal (vertical faces: horizontal axis and height).

Exposure: the sRGB image is ``linear_to_srgb(clamp(exposure * radiance, 0, 1))``. The automatic
exposure of a scene (:func:`auto_exposure`) maps the log-average luminance (Reinhard et al.,
"Photographic tone reproduction for digital images", SIGGRAPH 2002) to :data:`EXPOSURE_KEY`,
lowered where needed so that no more than ``1 - EXPOSURE_CLIP_QUANTILE`` of the pixels clip.
Pass ``exposure=`` (for example ``original.exposure``) to render another lighting at the same
exposure.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from physlit_aug.physics.color import linear_to_srgb, luminance
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.shading import diffuse_shading, specular_radiance
from physlit_aug.scenes.layout import CEILING, FIRST_BOX, WINDOW, RoomBatch
from physlit_aug.scenes.lighting import scale_lighting
from physlit_aug.scenes.raycast import (
    TileLayout,
    box_surface_frame,
    light_visibility,
    room_normals,
    trace_primary,
    wall_coordinates,
)
from physlit_aug.scenes.textures import material_table, surface_materials

EXPOSURE_KEY = 0.3
"""Linear value the log-average luminance of an auto-exposed image is mapped to."""
EXPOSURE_CLIP_QUANTILE = 0.99
"""Auto exposure keeps at least this fraction of the pixels at or below 1."""
LOG_LUMINANCE_FLOOR = 1e-4
MIN_FOOTPRINT_COSINE = 0.2
"""Grazing surfaces stretch a pixel's footprint by ``1 / cos``; capped at 1 / this."""


@dataclass(frozen=True)
class RoomGeometry:
    """The lighting-independent buffers of a render (camera frame; see :class:`RoomRender`).

    ``world_points`` and ``world_normals`` optionally cache the world-frame surface in the
    ray-casting tile layout (``(3,R,S)``, :class:`~physlit_aug.scenes.raycast.TileLayout`) for
    the shadow rays; they are recomputed from the camera-frame maps when absent.
    """

    depth: Tensor
    normals: Tensor
    points: Tensor
    albedo: Tensor
    roughness: Tensor
    f0: Tensor
    object_id: Tensor
    mask: Tensor
    K: Tensor
    world_points: Tensor | None = None
    world_normals: Tensor | None = None


@dataclass(frozen=True)
class RoomRender:
    """Everything a render knows, as ``(B,C,H,W)`` maps in the OpenCV camera frame.

    Args:
        image_srgb: ``(B,3,H,W)`` display image in [0, 1].
        radiance: ``(B,3,H,W)`` linear radiance, exactly ``albedo * shading + specular``.
        depth: ``(B,1,H,W)`` z-depth in metres.
        normals: ``(B,3,H,W)`` unit normals facing the camera.
        albedo: ``(B,3,H,W)`` linear diffuse albedo.
        shading: ``(B,3,H,W)`` diffuse shading ``E / pi`` (with shadows).
        specular: ``(B,3,H,W)`` specular radiance.
        roughness: ``(B,1,H,W)`` perceptual roughness.
        f0: ``(B,3,H,W)`` Fresnel reflectance at normal incidence.
        K: ``(B,3,3)`` intrinsics.
        lighting: the :class:`Lighting` rendered (camera frame, scene units).
        visibility: ``(B,N+M,H,W)`` per-light visibility used (ones without shadows).
        object_id: ``(B,1,H,W)`` long object ids (:mod:`physlit_aug.scenes.layout`).
        mask: ``(B,1,H,W)`` bool, pixels with geometry (all of them inside a closed room).
        exposure: ``(B,)`` linear scale applied before the sRGB encoding.
    """

    image_srgb: Tensor
    radiance: Tensor
    depth: Tensor
    normals: Tensor
    albedo: Tensor
    shading: Tensor
    specular: Tensor
    roughness: Tensor
    f0: Tensor
    K: Tensor
    lighting: Lighting
    visibility: Tensor
    object_id: Tensor
    mask: Tensor
    exposure: Tensor

    @property
    def points(self) -> Tensor:
        """``(B,3,H,W)`` camera-frame surface points."""
        return depth_to_points(self.depth, self.K)

    @property
    def scene(self) -> SceneEstimate:
        """The ground truth as a :class:`SceneEstimate`, in scene (unexposed) units.

        ``physics.shading.render(r.scene, r.lighting, r.visibility)`` reproduces ``r.radiance``.
        """
        return SceneEstimate(depth=self.depth, normals=self.normals, albedo=self.albedo,
                             shading=self.shading, K=self.K, specular=self.specular,
                             roughness=self.roughness, f0=self.f0, mask=self.mask)

    @property
    def image_scene(self) -> SceneEstimate:
        """The ground truth in the units of ``image_srgb``: shading and specular times exposure.

        This is what an estimator sees in the image; use it with
        ``physics.shading.relight(r.image_srgb, scale_lighting(new, exposure), r.image_scene)``.
        """
        scale = self.exposure[:, None, None, None]
        return SceneEstimate(depth=self.depth, normals=self.normals, albedo=self.albedo,
                             shading=self.shading * scale, K=self.K,
                             specular=self.specular * scale, roughness=self.roughness,
                             f0=self.f0, mask=self.mask)

    @property
    def geometry(self) -> RoomGeometry:
        """The lighting-independent buffers, to render other lightings without re-tracing."""
        return RoomGeometry(depth=self.depth, normals=self.normals, points=self.points,
                            albedo=self.albedo, roughness=self.roughness, f0=self.f0,
                            object_id=self.object_id, mask=self.mask, K=self.K)

    def exposed_lighting(self, lighting: Lighting | None = None) -> Lighting:
        """``lighting`` (default: the rendered one) in image units (times ``exposure``)."""
        return scale_lighting(self.lighting if lighting is None else lighting, self.exposure)


def camera_rays(rooms: RoomBatch, layout: TileLayout) -> Tensor:
    """Camera-frame ray directions ``K^-1 (u, v, 1)`` with unit z (so ``t`` is z-depth).

    Pixel centres are at integer coordinates (DESIGN).

    Shape:
        ``-> (3,R,S)`` in the tile layout.

    Example:
        >>> from physlit_aug.scenes.layout import sample_rooms
        >>> rooms = sample_rooms([0], size=(4, 6))
        >>> camera_rays(rooms, TileLayout(1, 4, 6)).shape
        torch.Size([3, 1, 64])
    """
    u, v = layout.pixel_grid(rooms.device, rooms.dtype)
    u, v = u.repeat(rooms.batch_size, 1), v.repeat(rooms.batch_size, 1)
    K = layout.per_row(rooms.K)
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy, skew = K[:, 0, 2, None], K[:, 1, 2, None], K[:, 0, 1, None]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return torch.stack([x, y, torch.ones_like(x)])


def _rotate(rotation: Tensor, vectors: Tensor) -> Tensor:
    """Per-row rotation ``(R,3,3)`` applied to ``(3,R,S)`` vectors."""
    m = rotation[:, :, :, None]
    return torch.stack([m[:, i, 0] * vectors[0] + m[:, i, 1] * vectors[1]
                        + m[:, i, 2] * vectors[2] for i in range(3)])


def _surface_coordinates(rooms: RoomBatch, layout: TileLayout, points: Tensor,
                         object_id: Tensor) -> tuple[Tensor, Tensor]:
    """Texture coordinates ``(u, v)`` of room-face and window hits, ``(R,S)`` each.

    Floor and ceiling: world ``(x, z)``; walls: :func:`wall_coordinates`; the window: its wall's
    coordinates relative to its lower-left corner. Box hits get theirs separately.
    """
    window_wall = layout.per_row(rooms.window_wall)[:, None]
    is_window = object_id == WINDOW
    wall = torch.where(is_window, window_wall, object_id)
    u, v = wall_coordinates(points, wall)
    horizontal = object_id <= CEILING  # FLOOR = 0, CEILING = 1
    v = torch.where(horizontal, points[2], v)
    rect = layout.per_row(rooms.window_rect)[:, :, None]
    window = is_window.to(points.dtype)
    return u - window * rect[:, 0], v - window * rect[:, 2]


def trace_rooms(rooms: RoomBatch) -> RoomGeometry:
    """Primary rays: depth, normals, points, materials and object ids of every pixel.

    Example:
        >>> from physlit_aug.scenes.layout import sample_rooms
        >>> geometry = trace_rooms(sample_rooms([0], size=(12, 16)))
        >>> geometry.depth.shape, geometry.albedo.shape, geometry.object_id.dtype
        (torch.Size([1, 1, 12, 16]), torch.Size([1, 3, 12, 16]), torch.int64)
    """
    height, width = rooms.size
    batch = rooms.batch_size
    layout = TileLayout(batch, height, width)
    rays_cam = camera_rays(rooms, layout)
    rotation = layout.per_row(rooms.camera_rotation)  # world -> camera, per row
    rays_world = _rotate(rotation.transpose(1, 2), rays_cam)
    t, object_id, axis = trace_primary(rooms, layout, rooms.camera_position, rays_world)
    origin = layout.per_row(rooms.camera_position).T[:, :, None]
    points_world = (origin + t * rays_world).contiguous()
    window_wall = layout.per_row(rooms.window_wall)[:, None]
    normals_world = room_normals(object_id, window_wall, rooms.dtype).contiguous()

    # Box hits: face normals and box-frame coordinates for the textures.
    size = layout.size
    box_rays = (object_id >= FIRST_BOX).reshape(-1).nonzero().squeeze(1)
    scene = layout.scene_of_row(torch.div(box_rays, size, rounding_mode="floor"))
    local, box_normals = box_surface_frame(
        rooms, points_world.reshape(3, -1).index_select(1, box_rays), scene,
        object_id.reshape(-1).index_select(0, box_rays) - FIRST_BOX,
        axis.reshape(-1).index_select(0, box_rays))
    normals_world.view(3, -1).index_copy_(1, box_rays, box_normals)
    normals_cam = _rotate(rotation, normals_world)
    points_cam = t * rays_cam

    # Materials, looked up per ray from the per-object tables. A box face uses the box-frame
    # coordinates of its two other axes (vertical faces: the horizontal one, then height).
    u, v = _surface_coordinates(rooms, layout, points_world, object_id)
    box_axis = axis.reshape(-1).index_select(0, box_rays)
    u.view(-1).index_copy_(0, box_rays, torch.where(box_axis == 0, local[2], local[0]))
    v.view(-1).index_copy_(0, box_rays, torch.where(box_axis == 1, local[2], local[1]))
    distance = (points_cam * points_cam).sum(0).sqrt_().clamp_min_(1e-9)
    view_cos = (normals_cam * points_cam).sum(0).abs_().div_(distance)
    fx = layout.per_row(rooms.K[:, 0, 0])[:, None]
    footprint = t / fx / view_cos.clamp_min(MIN_FOOTPRINT_COSINE)
    objects = rooms.material_kind.shape[1]
    row_scene = torch.arange(batch, device=rooms.device).repeat_interleave(layout.tiles)
    flat = (object_id + objects * row_scene[:, None]).reshape(-1)

    def flat_table(values: Tensor) -> Tensor:
        return values.reshape(batch * objects, *values.shape[2:])

    table = material_table(
        flat_table(rooms.material_color_a), flat_table(rooms.material_color_b),
        flat_table(rooms.material_scale), flat_table(rooms.material_roughness),
        flat_table(rooms.material_f0), flat_table(rooms.material_params),
        flat_table(rooms.material_seed))
    albedo, roughness, f0 = surface_materials(
        flat, u.reshape(-1), v.reshape(-1), footprint.reshape(-1),
        flat_table(rooms.material_kind), table, flat_table(rooms.material_seed))

    def image(values: Tensor) -> Tensor:  # (C, R*S) or (C, R, S) -> (B, C, H, W)
        return layout.from_tiles(values.reshape(values.shape[0], layout.rows, size))

    mask = torch.isfinite(t) & (t > 0)
    return RoomGeometry(depth=image(t[None]), normals=image(normals_cam),
                        points=image(points_cam), albedo=image(albedo),
                        roughness=image(roughness[None]), f0=image(f0),
                        object_id=image(object_id[None]), mask=image(mask[None]), K=rooms.K,
                        world_points=points_world, world_normals=normals_world)


def room_visibility(rooms: RoomBatch, geometry: RoomGeometry, lighting: Lighting,
                    casters: list[int] | None = None) -> Tensor:
    """Hard-shadow visibility of every discrete light at every pixel, ``(B,N+M,H,W)``.

    Lights are given in the camera frame (as in :class:`Lighting`) and moved to the world here.
    A light that is off (zero intensity) in a scene gets visibility 1 there (it contributes
    nothing either way); one that is off in every scene of the batch is not traced.
    """
    batch, _, height, width = geometry.depth.shape
    layout = TileLayout(batch, height, width)
    rotation_t = rooms.camera_rotation.transpose(1, 2)
    centre = rooms.camera_position
    if geometry.world_points is not None and geometry.world_normals is not None:
        points, normals = geometry.world_points, geometry.world_normals
    else:
        rows_t = layout.per_row(rotation_t)
        points = _rotate(rows_t, layout.to_tiles(geometry.points))
        points = points + layout.per_row(centre).T[:, :, None]
        normals = _rotate(rows_t, layout.to_tiles(geometry.normals))
    lights = lighting.num_point_lights + lighting.num_directional_lights
    visibility = points.new_ones(lights, layout.rows, layout.size)
    positions = directions = None
    lit_points: list[int] = []
    lit_distant: list[int] = []
    if lighting.point_lights is not None:
        point_lights: PointLights = lighting.point_lights
        lit_points = [k for k in range(point_lights.count)
                      if bool((point_lights.intensity[:, k] > 0).any())]
        world = torch.einsum("bij,bnj->bni", rotation_t, point_lights.position) + centre[:, None]
        positions = world[:, lit_points]
    if lighting.directional_lights is not None:
        distant: DirectionalLights = lighting.directional_lights
        lit_distant = [k for k in range(distant.count)
                       if bool((distant.irradiance[:, k] > 0).any())]
        directions = torch.einsum("bij,bnj->bni", rotation_t, distant.direction)[:, lit_distant]
    if lit_points or lit_distant:
        on = lights_on(lighting)[:, lit_points + [lighting.num_point_lights + k
                                                  for k in lit_distant]]
        traced = light_visibility(rooms, layout, points, normals,
                                  positions if lit_points else None,
                                  directions if lit_distant else None, casters, lights_on=on)
        columns = lit_points + [lighting.num_point_lights + k for k in lit_distant]
        visibility[columns] = traced
    visibility = layout.from_tiles(visibility)
    # A light that is off in a scene is reported visible there (whatever the batch).
    return visibility.masked_fill(~lights_on(lighting)[:, :, None, None], 1.0)


def lights_on(lighting: Lighting) -> Tensor:
    """``(B, N+M)`` bool: which discrete lights deliver any light in each scene."""
    powers = [lt.intensity for lt in (lighting.point_lights,) if lt is not None]
    powers += [lt.irradiance for lt in (lighting.directional_lights,) if lt is not None]
    if not powers:
        return torch.zeros(lighting.batch_size, 0, dtype=torch.bool, device=lighting.sh.device)
    return (torch.cat(powers, dim=1) > 0).any(dim=-1)


def _lighting_subset(lighting: Lighting, scenes: Tensor, lights: list[int]) -> Lighting:
    """The lighting of some scenes with only some of their discrete lights (indices N+M)."""
    count = lighting.num_point_lights
    points = [k for k in lights if k < count]
    distant = [k - count for k in lights if k >= count]
    point_lights = directional = None
    if points and lighting.point_lights is not None:
        point_lights = PointLights(position=lighting.point_lights.position[scenes][:, points],
                                   intensity=lighting.point_lights.intensity[scenes][:, points])
    if distant and lighting.directional_lights is not None:
        sun = lighting.directional_lights
        directional = DirectionalLights(direction=sun.direction[scenes][:, distant],
                                        irradiance=sun.irradiance[scenes][:, distant])
    return Lighting(sh=lighting.sh[scenes], point_lights=point_lights,
                    directional_lights=directional)


def shade(geometry: RoomGeometry, lighting: Lighting, visibility: Tensor
          ) -> tuple[Tensor, Tensor]:
    """Diffuse shading and specular radiance with :mod:`physlit_aug.physics.shading`.

    Scenes are grouped by which of their discrete lights are on, and each group is shaded with
    its lit lights only: a light that is off adds exactly zero to both sums, so the result is the
    one of shading every scene with every light, for the cost of the lights that shine.

    Shape:
        visibility ``(B,N+M,H,W)`` -> shading ``(B,3,H,W)``, specular ``(B,3,H,W)``.
    """
    on = lights_on(lighting)
    everyone = torch.arange(lighting.batch_size, device=on.device)
    parts: list[tuple[Tensor, list[int]]]
    if on.shape[1] == 0:  # an environment alone (torch.unique cannot group zero columns)
        parts = [(everyone, [])]
    else:
        patterns, group = torch.unique(on, dim=0, return_inverse=True)
        parts = [((group == g).nonzero().squeeze(1) if patterns.shape[0] > 1 else everyone,
                  [k for k, flag in enumerate(pattern.tolist()) if flag])
                 for g, pattern in enumerate(patterns)]
    shading = geometry.normals.new_empty(geometry.normals.shape)
    specular = geometry.normals.new_empty(geometry.normals.shape)
    for scenes, lit in parts:
        whole = scenes.numel() == lighting.batch_size

        def pick(x: Tensor, scenes: Tensor = scenes, whole: bool = whole) -> Tensor:
            return x if whole else x.index_select(0, scenes)

        sub = lighting if whole and len(lit) == visibility.shape[1] else _lighting_subset(
            lighting, scenes, lit)
        normals, points = pick(geometry.normals), pick(geometry.points)
        seen = pick(visibility)[:, lit]
        diffuse = diffuse_shading(normals, sub, points, seen)
        glossy = specular_radiance(normals, points, sub, pick(geometry.roughness),
                                   pick(geometry.f0), seen)
        if whole:
            shading, specular = diffuse, glossy
        else:
            shading.index_copy_(0, scenes, diffuse)
            specular.index_copy_(0, scenes, glossy)
    return shading, specular


def auto_exposure(radiance: Tensor, mask: Tensor | None = None) -> Tensor:
    """Per-image exposure: log-average luminance to :data:`EXPOSURE_KEY`, limited clipping.

    ``e = min(KEY / exp(mean(log(Y + floor))), 1 / quantile(Y, EXPOSURE_CLIP_QUANTILE))``.

    Shape:
        radiance ``(B,3,H,W)``, mask ``(B,1,H,W)`` -> ``(B,)``.

    Example:
        >>> round(float(auto_exposure(torch.full((1, 3, 4, 4), 0.5))[0]), 6)  # min(0.3/0.5, 1/0.5)
        0.6
    """
    batch = radiance.shape[0]
    lum = luminance(radiance.clamp_min(0.0)).reshape(batch, -1)
    if mask is not None:
        keep = mask.reshape(batch, -1).to(lum.dtype)
    else:
        keep = torch.ones_like(lum)
    count = keep.sum(1).clamp_min(1.0)
    log_mean = ((lum + LOG_LUMINANCE_FLOOR).log() * keep).sum(1) / count
    key = EXPOSURE_KEY / (log_mean.exp() - LOG_LUMINANCE_FLOOR).clamp_min(LOG_LUMINANCE_FLOOR)
    # Masked-out pixels rank first so the quantile is taken over the valid ones.
    ranked = torch.where(keep > 0, lum, torch.full_like(lum, -1.0))
    invalid = lum.shape[1] - count
    position = (invalid + EXPOSURE_CLIP_QUANTILE * (count - 1)).round().long()
    position = position.clamp(0, lum.shape[1] - 1)
    high = torch.stack([ranked[b].kthvalue(int(position[b]) + 1).values for b in range(batch)])
    return torch.minimum(key, 1.0 / high.clamp_min(LOG_LUMINANCE_FLOOR))


def render_room(rooms: RoomBatch, lighting: Lighting, shadows: bool = True,
                exposure: Tensor | None = None, geometry: RoomGeometry | None = None,
                casters: list[int] | None = None) -> RoomRender:
    """Render rooms under a lighting: the image and every ground-truth buffer.

    Args:
        rooms: the scenes (:func:`~physlit_aug.scenes.layout.sample_rooms`).
        lighting: camera-frame lighting with batch ``B`` (for example
            :func:`~physlit_aug.scenes.lighting.sample_room_lighting`).
        shadows: trace shadow rays (otherwise every light is visible everywhere).
        exposure: ``(B,)`` exposure; ``None`` chooses :func:`auto_exposure` per scene.
        geometry: the rooms' :class:`RoomGeometry` if already traced (``other.geometry``).
        casters: box slots that cast shadows (default: all active ones).

    Returns:
        A :class:`RoomRender`.

    Example:
        >>> from physlit_aug.scenes.layout import sample_rooms
        >>> from physlit_aug.scenes.lighting import sample_room_lighting
        >>> rooms = sample_rooms([0, 1], size=(12, 16))
        >>> out = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(0)))
        >>> out.image_srgb.shape, out.visibility.shape
        (torch.Size([2, 3, 12, 16]), torch.Size([2, 4, 12, 16]))
    """
    if lighting.batch_size != rooms.batch_size:
        raise ValueError(f"lighting has batch size {lighting.batch_size}, rooms have "
                         f"{rooms.batch_size}")
    geometry = trace_rooms(rooms) if geometry is None else geometry
    lighting = lighting.to(device=rooms.device, dtype=rooms.dtype)
    batch, _, height, width = geometry.depth.shape
    lights = lighting.num_point_lights + lighting.num_directional_lights
    if shadows:
        visibility = room_visibility(rooms, geometry, lighting, casters)
    else:
        visibility = geometry.depth.new_ones(batch, lights, height, width)
    shading, specular = shade(geometry, lighting, visibility)
    radiance = geometry.albedo * shading + specular
    if exposure is None:
        exposure = auto_exposure(radiance, geometry.mask)
    exposure = exposure.to(device=radiance.device, dtype=radiance.dtype)
    image = linear_to_srgb((exposure[:, None, None, None] * radiance).clamp(0.0, 1.0))
    return RoomRender(image_srgb=image, radiance=radiance, depth=geometry.depth,
                      normals=geometry.normals, albedo=geometry.albedo, shading=shading,
                      specular=specular, roughness=geometry.roughness, f0=geometry.f0,
                      K=geometry.K, lighting=lighting, visibility=visibility,
                      object_id=geometry.object_id, mask=geometry.mask, exposure=exposure)


def __getattr__(name: str) -> Any:
    """``render_relit``, which composes this renderer with the augmentation's prior, lives in
    :mod:`physlit_aug.ground_truth`; the old name warns."""
    if name != "render_relit":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn("physlit_aug.scenes.render.render_relit is deprecated; import it from "
                  "physlit_aug.ground_truth", DeprecationWarning, stacklevel=2)
    from physlit_aug.ground_truth import render_relit

    return render_relit
