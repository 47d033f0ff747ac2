"""Screen-space shadow rays: light visibility from a depth map alone.

A surface point ``x`` is in shadow for a light when the segment from ``x`` toward the light passes
behind the visible surface, i.e. some sample ``q = x + t l`` projects to a pixel whose depth is in
front of ``q`` (by more than a bias) yet not so far in front that the occluder could not reach the
ray (an assumed occluder thickness). This is the screen-space ray marching used in real-time
renderers (e.g. McGuire & Mara, "Efficient GPU Screen-Space Ray Tracing", JCGT 2014); what is not
visible in the image (outside the frame, behind objects) casts no shadow. A sample reads the pixel
whose footprint it falls in (nearest pixel centre), so the frame ends half a pixel beyond the
outermost pixel centres.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.physics.compiling import is_compiling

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
# overhead-bound, large ones bandwidth-bound (one step at a time is fastest there). At 1 << 18
# the 16 steps of one ray set at the 128 x 128 shadow resolution go in one pass (the shadow line
# of benchmarks/bench_relight.py: one sun 1.3-1.5 ms, 2.5 ms at the earlier 1 << 14); much larger
# budgets slowed batches of ray sets down again.
CHUNK_SAMPLES = 1 << 18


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
    # The projection is linear in homogeneous coordinates, so along a ray every sample's
    # (grid-u numerator, grid-v numerator, z) is h0 + f dh with per-pixel h0, dh and the step's
    # fraction f: three fused passes per step, one division per coordinate, one gather, and the
    # depth test as one interval test on seen / z. Steps are marched together along dim 1 (up to
    # CHUNK_SAMPLES samples at a time): few and small maps are overhead-bound.
    start = bias * points[:, 2:3]
    span = (max_distance - start).clamp_min(0.0)
    # Rows of grid = M K p / z (grid_sample's [-1, 1] coordinates, align_corners=True): M maps
    # pixel (u, v, 1) to (2u/(W-1) - 1, 2v/(H-1) - 1, 1).
    scale_u, scale_v = 2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)
    M = torch.tensor([[scale_u, 0.0, -1.0], [0.0, scale_v, -1.0], [0.0, 0.0, 1.0]],
                     dtype=dtype, device=device)
    P = M @ K  # (B,3,3)

    def project(vectors: Tensor) -> Tensor:
        return torch.einsum("bij,bjhw->bihw", P, vectors)

    direction = project(to_light)
    h0 = project(points) + start * direction  # at t = start
    dh = span * direction  # from t = start to t = max_distance
    h0u, h0v, h0z = (h0[:, i : i + 1].contiguous() for i in range(3))
    dhu, dhv, dhz = (dh[:, i : i + 1].expand(batch, 1, height, width).contiguous()
                     for i in range(3))
    # A sample is blocked when the buffer depth `seen` there is in front of it by more than the
    # margin yet within the occluder thickness behind the buffer:
    # z / (1 + thickness) < seen < z (1 - margin), i.e. |seen / z - centre| < half. The smallest
    # |seen / z - centre| over the steps is kept (a float minimum is cheaper than a comparison).
    low, high = 1.0 / (1.0 + thickness), 1.0 - DEPTH_MARGIN
    half = (high - low) / 2
    if is_compiling():
        return _march_fused(h0u, h0v, h0z, dhu, dhv, dhz, depth, steps, (low + high) / 2, half)
    centre = torch.tensor((low + high) / 2, dtype=dtype, device=device)
    eps = torch.tensor(EPS, dtype=dtype, device=device)
    # Behind (or at) the camera z is clamped to EPS: seen / EPS is far above the interval unless
    # the buffer itself holds depths near EPS, which only then needs the explicit test.
    near_camera = bool((depth <= 2.0 * EPS).any())
    closest = torch.full((batch, 1, height, width), math.inf, dtype=dtype, device=device)
    chunk = max(1, min(steps, CHUNK_SAMPLES // max(1, batch * height * width)))
    for first in range(0, steps, chunk):
        count = min(chunk, steps - first)
        # Sample i sits at t = start + span (i + 1) / steps along the ray.
        fractions = torch.tensor([(i + 1) / steps for i in range(first, first + count)],
                                 dtype=dtype, device=device).view(1, count, 1, 1)
        z = torch.addcmul(h0z, fractions, dhz)  # (B,S,H,W)
        near = z.clamp_min(eps) if near_camera else z.clamp_min_(eps)
        grid = torch.empty(batch, count, height, width, 2, dtype=dtype, device=device)
        torch.div(torch.addcmul(h0u, fractions, dhu), near, out=grid[..., 0])
        torch.div(torch.addcmul(h0v, fractions, dhv), near, out=grid[..., 1])
        # Outside the frame the buffer reads 0 (zeros padding): never in front of a sample.
        seen = F.grid_sample(depth, grid.view(batch, count * height, width, 2), mode="nearest",
                             padding_mode="zeros", align_corners=True)
        offset = seen.view(batch, count, height, width).div_(near).sub_(centre).abs_()
        if near_camera:
            offset = torch.where(z > eps, offset, math.inf)
        if count > 1:
            offset = offset.amin(dim=1, keepdim=True)
        torch.minimum(closest, offset, out=closest)
    # NaN offsets (none from finite inputs) would count as unblocked, as a failed test does.
    return (~(closest < half)).to(dtype)


def _march_fused(h0u: Tensor, h0v: Tensor, h0z: Tensor, dhu: Tensor, dhv: Tensor, dhz: Tensor,
                 depth: Tensor, steps: int, centre: float, half: float) -> Tensor:
    """The marching loop of :func:`screen_space_visibility` arranged for ``torch.compile``.

    The same samples and the same arithmetic (what ``grid_sample`` does with ``mode="nearest"``
    and ``align_corners=True``: unnormalise, round half to even, read 0 outside the frame),
    written as an indexed read so that inductor emits one loop over pixels that marches all
    steps and keeps only the closest offset; eager, the chunked ``grid_sample`` form is faster.
    Inputs are the ``(B,1,H,W)`` ray terms of the caller; returns its ``(B,1,H,W)`` visibility.
    """
    batch, _, height, width = depth.shape
    fractions = torch.tensor([(i + 1) / steps for i in range(steps)], dtype=depth.dtype,
                             device=depth.device).view(1, steps, 1, 1)
    z = torch.addcmul(h0z, fractions, dhz)  # (B,S,H,W)
    near = z.clamp_min(EPS)
    # grid_sample's unnormalisation with align_corners=True: (g + 1) (size - 1) / 2.
    u = ((torch.addcmul(h0u, fractions, dhu) / near + 1.0) * ((width - 1) / 2)).round()
    v = ((torch.addcmul(h0v, fractions, dhv) / near + 1.0) * ((height - 1) / 2)).round()
    inside = (u >= 0.0) & (u <= width - 1) & (v >= 0.0) & (v <= height - 1)  # False for NaN
    # Outside the frame (or NaN) the index is 0 and the read is replaced by 0: no stray access.
    # Integer arithmetic for the flat index (float32 holds integers exactly only up to 2^24).
    column = torch.where(inside, u, 0.0).to(torch.int64)
    row = torch.where(inside, v, 0.0).to(torch.int64)
    first = (torch.arange(batch, device=depth.device) * (height * width)).view(-1, 1, 1, 1)
    index = row * width + column + first
    seen = torch.where(inside, depth.reshape(-1)[index], 0.0)
    offset = torch.where(z > EPS, (seen / near - centre).abs(), math.inf)
    closest = offset.amin(dim=1, keepdim=True)
    return (~(closest < half)).to(depth.dtype)
