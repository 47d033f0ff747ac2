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
# Steps are marched together while they hold at most this many samples: few and small maps are
# overhead-bound, large ones bandwidth-bound (one step at a time is fastest there).
CHUNK_SAMPLES = 1 << 14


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
    dtype, device = depth.dtype, depth.device

    # ~30 passes per step over small maps, so the overheads matter: steps are evaluated
    # together along dim 1 (up to CHUNK_SAMPLES samples at a time), constants are 0-d tensors of
    # the working dtype (a Python number is converted on every pass), coordinates are separate
    # contiguous maps, and tests that cannot change the result are skipped. The arithmetic of
    # each sample is that of marching one step at a time.
    def constant(value: float) -> Tensor:
        return torch.tensor(value, dtype=dtype, device=device)

    start = bias * points[:, 2:3]
    span = (max_distance - start).clamp_min(0.0)
    x0, y0, z0 = (points[:, i : i + 1].contiguous() for i in range(3))
    lx, ly, lz = (to_light[:, i : i + 1].contiguous() for i in range(3))
    fx, fy = K[:, 0, 0].view(-1, 1, 1, 1), K[:, 1, 1].view(-1, 1, 1, 1)
    cx, cy = K[:, 0, 2].view(-1, 1, 1, 1), K[:, 1, 2].view(-1, 1, 1, 1)
    skew = K[:, 0, 1].view(-1, 1, 1, 1)
    # A zero skew term adds exactly nothing.
    has_skew = bool((skew != 0).any())
    eps, zero = constant(EPS), constant(0.0)
    # Behind (or at) the camera a sample's z*(1 - margin) <= EPS < every buffer depth: the
    # in-front test already fails, so the explicit z > EPS test is needed only for depth <= EPS.
    near_camera = bool((depth <= eps).any())
    scale_u, scale_v = constant(2.0 / max(width - 1, 1)), constant(2.0 / max(height - 1, 1))
    last_u, last_v, one = constant(width - 1), constant(height - 1), constant(1.0)
    front, thick = constant(1.0 - DEPTH_MARGIN), constant(thickness)
    occluded = torch.zeros(batch, 1, height, width, dtype=torch.bool, device=device)
    chunk = max(1, min(steps, CHUNK_SAMPLES // max(1, batch * height * width)))
    for first in range(0, steps, chunk):
        count = min(chunk, steps - first)
        # Sample i sits at t = start + span (i + 1) / steps along the ray.
        fractions = torch.tensor([(i + 1) / steps for i in range(first, first + count)],
                                 dtype=dtype, device=device).view(1, count, 1, 1)
        t = start + span * fractions  # (B,S,H,W)
        x, y, z = x0 + t * lx, y0 + t * ly, z0 + t * lz
        near = z.clamp_min(eps)
        u = fx * x / near
        if has_skew:
            u = u + skew * y / near
        u = u + cx
        v = fy * y / near + cy
        grid = torch.empty(batch, count, height, width, 2, dtype=dtype, device=device)
        torch.sub(u * scale_u, one, out=grid[..., 0])
        torch.sub(v * scale_v, one, out=grid[..., 1])
        seen = F.grid_sample(depth, grid.view(batch, count * height, width, 2), mode="nearest",
                             padding_mode="border", align_corners=True)
        seen = seen.view(batch, count, height, width)
        # Comparisons are the slow passes on a CPU: the strict tests are folded into one
        # minimum (for finite floats a > b exactly when a - b > 0), the frame test into another.
        strict = torch.minimum(z * front - seen,  # the buffer is in front of the sample...
                               seen - (z - thick * seen))  # ...but close enough to block it
        if near_camera:
            strict = torch.minimum(strict, z - eps)
        frame = torch.minimum(torch.minimum(u, last_u - u), torch.minimum(v, last_v - v))
        hit = (strict > zero) & (frame >= zero)
        occluded |= hit.any(dim=1, keepdim=True) if count > 1 else hit
    return (~occluded).to(dtype)
