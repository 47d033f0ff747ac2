"""Screen-space shadow rays: light visibility from a depth map alone.

A surface point ``x`` is in shadow for a light when the segment from ``x`` toward the light passes
behind the visible surface, i.e. some sample ``q = x + t l`` projects to a pixel whose depth is in
front of ``q`` (by more than a bias) yet not so far in front that the occluder could not reach the
ray (an assumed occluder thickness). This is the screen-space ray marching used in real-time
renderers (e.g. McGuire & Mara, "Efficient GPU Screen-Space Ray Tracing", JCGT 2014); what is not
visible in the image (outside the frame, behind objects) casts no shadow.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

EPS = 1e-6
DEFAULT_STEPS = 24
# Occluders are assumed to be at most this thick along the view ray, relative to their depth;
# beyond it a surface in front of the ray is taken to be a separate object the ray passes behind.
DEFAULT_THICKNESS = 0.2
# Samples start this far from the surface (relative to its depth) to avoid self-shadowing.
DEFAULT_BIAS = 0.02
# A sample counts as behind the depth buffer only beyond this relative depth margin.
DEPTH_MARGIN = 0.002


def _project(points: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Pixel coordinates ``(u, v)`` of camera points ``(B,3,...)``, each ``(B,...)``."""
    z = points[:, 2].clamp_min(EPS)
    shape = (-1,) + (1,) * (points.ndim - 2)
    fx, fy = K[:, 0, 0].view(shape), K[:, 1, 1].view(shape)
    cx, cy, skew = K[:, 0, 2].view(shape), K[:, 1, 2].view(shape), K[:, 0, 1].view(shape)
    u = fx * points[:, 0] / z + skew * points[:, 1] / z + cx
    v = fy * points[:, 1] / z + cy
    return u, v


def screen_space_visibility(points: Tensor, depth: Tensor, K: Tensor, to_light: Tensor,
                            max_distance: Tensor, steps: int = DEFAULT_STEPS,
                            thickness: float = DEFAULT_THICKNESS,
                            bias: float = DEFAULT_BIAS) -> Tensor:
    """Binary visibility of one light per batch element by marching the depth buffer.

    Args:
        points: camera-frame surface points ``(B,3,H,W)``.
        depth: z-depth ``(B,1,H,W)`` (the depth buffer rays are tested against).
        K: intrinsics ``(B,3,3)``.
        to_light: unit directions toward the light, ``(B,3,H,W)`` or ``(B,3,1,1)``.
        max_distance: how far to march, ``(B,1,H,W)`` or ``(B,1,1,1)`` (distance to a point light,
            or a scene-sized length for a directional light).
        steps: samples along each ray (uniform in distance after the bias offset).
        thickness: assumed occluder thickness relative to the occluder's depth.
        bias: start offset relative to the surface depth.

    Returns:
        ``(B,1,H,W)`` visibility in {0, 1}.

    Example:
        >>> depth = torch.full((1, 1, 8, 8), 2.0)
        >>> from physlit_aug.physics.geometry import depth_to_points, intrinsics_from_fov
        >>> K = intrinsics_from_fov(60.0, 8, 8)
        >>> light = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)  # behind the camera
        >>> vis = screen_space_visibility(depth_to_points(depth, K), depth, K, light,
        ...                               torch.ones(1, 1, 1, 1))
        >>> float(vis.min())  # a wall lit from the front is never shadowed
        1.0
    """
    batch, _, height, width = depth.shape
    start = bias * points[:, 2:3]
    occluded = torch.zeros(batch, 1, height, width, dtype=torch.bool, device=depth.device)
    span = (max_distance - start).clamp_min(0.0)
    scale_u = 2.0 / max(width - 1, 1)
    scale_v = 2.0 / max(height - 1, 1)
    for i in range(steps):
        t = start + span * ((i + 1) / steps)
        sample = points + t * to_light
        u, v = _project(sample, K)
        grid = torch.stack([u * scale_u - 1.0, v * scale_v - 1.0], dim=-1)
        seen = F.grid_sample(depth, grid, mode="nearest", padding_mode="border",
                             align_corners=True)
        inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        z = sample[:, 2:3]
        in_front = seen < z * (1.0 - DEPTH_MARGIN)
        reachable = seen > z - thickness * seen
        occluded |= in_front & reachable & inside[:, None] & (z > EPS)
    return (~occluded).to(depth.dtype)
