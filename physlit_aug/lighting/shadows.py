"""Shadows of a draw's lamp and sun: screen-space rays through the depth map, traced at a
working resolution (:func:`relight_visibility`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.lighting.parameters import RelightParams
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.shadows import screen_space_visibility
from physlit_aug.physics.vectors import length

SHADOW_STEPS = 16
"""Ray-marching samples per shadow ray."""
SHADOW_MAX_SIDE = 128
"""Longer side of the resolution shadows are traced at."""


@dataclass(frozen=True)
class ShadowGeometry:
    """The depth buffer shadows are traced against, at the shadow working resolution.

    ``depth`` ``(B,1,h,w)``, ``K`` ``(B,3,3)`` and ``points`` ``(B,3,h,w)`` at that resolution;
    ``extent`` ``(B,1,1,1)`` the largest depth (how far rays toward the sun march); ``size`` the
    full ``(H, W)`` the visibility is returned at.
    """

    depth: Tensor
    K: Tensor
    points: Tensor
    extent: Tensor
    size: tuple[int, int]

    @property
    def scaled(self) -> bool:
        """Whether shadows are traced below the full resolution."""
        return tuple(self.depth.shape[-2:]) != self.size


def shadow_geometry(scene: SceneEstimate, max_side: int = SHADOW_MAX_SIDE) -> ShadowGeometry:
    """The draw-independent part of :func:`relight_visibility` (compute it once per scene).

    The depth map is resampled (nearest) so that its longer side is at most ``max_side``, with
    the intrinsics scaled to match (pixel centres at integer coordinates). Pixels outside the
    scene's ``mask`` cast no shadow.
    """
    height, width = scene.size
    depth, K = scene.depth, scene.K
    scale = min(1.0, max_side / max(height, width))
    if scale < 1.0:
        size = (max(2, round(height * scale)), max(2, round(width * scale)))
        depth = F.interpolate(depth, size=size, mode="nearest")
        K = K.clone()
        K[:, 0, :] = K[:, 0, :] * (size[1] / width)
        K[:, 1, :] = K[:, 1, :] * (size[0] / height)
        # pixel centres at integer coordinates: c' = (c + 0.5) s - 0.5
        K[:, 0, 2] = (scene.K[:, 0, 2] + 0.5) * (size[1] / width) - 0.5
        K[:, 1, 2] = (scene.K[:, 1, 2] + 0.5) * (size[0] / height) - 0.5
    points = depth_to_points(depth, K)
    if scene.mask is not None:
        # No surface (sky, void), no occluder: such pixels read as the frame's outside does
        # (depth 0 is never in front of a ray), and the sky's depth (whatever an estimator put
        # there) does not set how far rays toward the sun march.
        surface = scene.mask if scale >= 1.0 else F.interpolate(
            scene.mask.float(), size=depth.shape[-2:], mode="nearest") > 0.5
        depth = depth.masked_fill(~surface, 0.0)
    extent = depth.flatten(1).max(dim=1).values.view(-1, 1, 1, 1)
    return ShadowGeometry(depth=depth, K=K, points=points, extent=extent, size=(height, width))


def relight_visibility(scene: SceneEstimate, params: RelightParams,
                       steps: int = SHADOW_STEPS, max_side: int = SHADOW_MAX_SIDE,
                       geometry: ShadowGeometry | None = None,
                       lights: Sequence[int] = (0, 1),
                       trace: Callable[..., Tensor] = screen_space_visibility) -> Tensor:
    """Per-light visibility ``(B,L,H,W)`` with the draw's shadow strength, for the ``lights``
    (0 the lamp, 1 the sun; by default both, ``(B,2,H,W)``).

    Shadows come from :func:`physlit_aug.physics.shadows.screen_space_visibility`, traced at a
    working resolution whose longer side is at most ``max_side`` (shadow edges from a depth map
    are soft anyway) and upsampled bilinearly. A light that is off gets visibility 1 (it
    contributes nothing) and costs nothing: only the (image, light) pairs that are on are traced,
    all in one batch.

    Args:
        scene: the images' scene estimates.
        params: the draw (lamp position, sun direction, which lights are on, shadow strength).
        steps: ray-marching samples per ray.
        max_side: longer side of the shadow working resolution.
        geometry: :func:`shadow_geometry` of ``scene`` at ``max_side``, if already computed.
        lights: the channels wanted, in this order (e.g. :func:`lit_lights_only`'s).
        trace: ``screen_space_visibility`` or the same function under ``torch.compile`` (what
            ``PhysicsRelight(compiled=True)`` passes).
    """
    batch = scene.batch_size
    height, width = scene.size
    dtype, device = scene.depth.dtype, scene.device
    on = torch.stack([params.lamp_on, params.sun_on], dim=1)[:, list(lights)]  # (B,L)
    if not bool(on.any()):
        return torch.ones(batch, len(lights), height, width, dtype=dtype, device=device)
    if geometry is None:
        geometry = shadow_geometry(scene, max_side)
    pairs = on.nonzero()  # (P,2): image, channel, image-major
    image, light = pairs[:, 0], torch.tensor(list(lights), device=device)[pairs[:, 1]]
    points = geometry.points[image]
    to_sun = params.sun_direction[image][:, :, None, None]  # one direction per image
    lamps = int((light == 0).sum())
    if lamps == 0:  # suns only: no per-pixel directions
        to_light, reach = to_sun, geometry.extent[image]
    else:
        to_lamp = params.lamp_position[image][:, :, None, None] - points
        lamp_distance = length(to_lamp).clamp_min(1e-6)
        to_light, reach = to_lamp / lamp_distance, lamp_distance
        if lamps < len(light):
            is_lamp = (light == 0).view(-1, 1, 1, 1)
            to_light = torch.where(is_lamp, to_light, to_sun)
            reach = torch.where(is_lamp, reach, geometry.extent[image])
    traced = trace(points, geometry.depth[image], geometry.K[image], to_light, reach, steps=steps)
    # 1 - strength (1 - traced), in place and before upsampling (the blend is affine, bilinear
    # upsampling linear and exact on constants): (traced - 1) = -(1 - traced) exactly.
    strength = params.shadow_strength[image].view(-1, 1, 1, 1).to(dtype)
    traced = traced.sub_(1.0).mul_(strength).add_(1.0)
    if geometry.scaled:
        traced = F.interpolate(traced, size=(height, width), mode="bilinear",
                               align_corners=False)
    if len(pairs) == on.numel():  # every light wanted is on in every image: no 1s to fill in
        return traced.view(batch, len(lights), height, width)
    visibility = torch.ones(batch, len(lights), height, width, dtype=dtype, device=device)
    visibility[pairs[:, 0], pairs[:, 1]] = traced[:, 0]
    return visibility
