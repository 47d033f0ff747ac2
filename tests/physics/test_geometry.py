"""Known-answer tests for physlit_aug.physics.geometry.

References used as answers: the pinhole closed forms, projection with ``K`` as a matrix
(``torch.linalg.inv`` for rays), planes and spheres intersected analytically with camera rays,
normals of smooth analytic surfaces from autograd tangents, and kornia's ``depth_to_normals``
(negated) as an independent implementation.
"""

from __future__ import annotations

import math

import kornia
import pytest
import torch
from torch import Tensor

from physlit_aug.physics.geometry import (
    DEFAULT_FOV_DEG,
    depth_to_normals,
    depth_to_points,
    fov_from_intrinsics,
    intrinsics_from_fov,
    inverse_depth_to_depth,
    points_to_normals,
    sobel_normals,
)

F64 = torch.float64


def _angle_deg(a: Tensor, b: Tensor) -> Tensor:
    """Angle between unit vectors along dim 1, in degrees (robust near 0)."""
    cross = torch.linalg.cross(a, b, dim=1).norm(dim=1)
    dot = (a * b).sum(dim=1)
    return torch.rad2deg(torch.atan2(cross, dot))


def _pixel_rays(K: Tensor, height: int, width: int) -> Tensor:
    """K^-1 (u, v, 1) for every pixel, (B,3,H,W), from the matrix inverse."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=K.dtype), torch.arange(width, dtype=K.dtype), indexing="ij"
    )
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=0).reshape(3, -1)
    return (torch.linalg.inv(K) @ pixels).reshape(K.shape[0], 3, height, width)


def _camera(height: int = 48, width: int = 64, fov_deg: float = 60.0) -> Tensor:
    return intrinsics_from_fov(fov_deg, height, width, dtype=F64)


# ----------------------------------------------------------------------------- intrinsics


def test_intrinsics_from_fov_closed_form() -> None:
    K = intrinsics_from_fov(90.0, height=480, width=640, dtype=F64)
    expected = torch.tensor([[320.0, 0.0, 319.5], [0.0, 320.0, 239.5], [0.0, 0.0, 1.0]], dtype=F64)
    torch.testing.assert_close(K[0], expected)
    K = intrinsics_from_fov(60.0, height=100, width=200, dtype=F64)
    assert float(K[0, 0, 0]) == pytest.approx(100.0 * math.sqrt(3.0), rel=1e-12)
    assert float(K[0, 1, 1]) == float(K[0, 0, 0])
    # the outer edges of the first and last pixel columns (u = -0.5, W - 0.5) span the fov
    edge = (-0.5 - float(K[0, 0, 2])) / float(K[0, 0, 0])
    assert math.degrees(2 * math.atan(-edge)) == pytest.approx(60.0, rel=1e-12)


def test_fov_round_trip_batched() -> None:
    fov = torch.tensor([20.0, DEFAULT_FOV_DEG, 90.0, 150.0], dtype=F64)
    K = intrinsics_from_fov(fov, height=31, width=57)
    assert K.shape == (4, 3, 3) and K.dtype == F64
    torch.testing.assert_close(fov_from_intrinsics(K, width=57), fov, rtol=1e-12, atol=1e-10)
    # from focal lengths: fx = (W / 2) / tan(fov / 2) inverted by hand
    fx = torch.tensor([50.0, 80.0], dtype=F64)
    K = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    K[:, 0, 0] = fx
    K[:, 1, 1] = fx
    expected = torch.rad2deg(2 * torch.atan(32.0 / fx))
    torch.testing.assert_close(fov_from_intrinsics(K, width=64), expected)


def test_intrinsics_batch_device_dtype() -> None:
    K = intrinsics_from_fov(45.0, 10, 20, batch_size=3)
    assert K.shape == (3, 3, 3) and K.dtype == torch.get_default_dtype()
    assert K.device.type == "cpu"
    K = intrinsics_from_fov(torch.tensor(45.0, dtype=F64), 10, 20, batch_size=2)
    assert K.shape == (2, 3, 3) and K.dtype == F64
    with pytest.raises(ValueError, match="batch_size"):
        intrinsics_from_fov(torch.tensor([40.0, 50.0]), 10, 20, batch_size=3)


# ----------------------------------------------------------------------------- back-projection


def test_depth_to_points_projects_back_to_pixel_grid() -> None:
    gen = torch.Generator().manual_seed(0)
    height, width = 7, 9
    K = torch.tensor(
        [
            [[40.0, 0.0, 4.2], [0.0, 38.0, 2.9], [0.0, 0.0, 1.0]],
            [[25.0, 1.5, 3.0], [0.0, 27.0, 3.5], [0.0, 0.0, 1.0]],
        ],  # with skew
        dtype=F64,
    )
    depth = 0.5 + 5 * torch.rand(2, 1, height, width, generator=gen, dtype=F64)
    points = depth_to_points(depth, K)
    assert points.shape == (2, 3, height, width)
    torch.testing.assert_close(points[:, 2:3], depth)
    projected = torch.einsum("bij,bjhw->bihw", K, points)
    pixels = projected[:, :2] / projected[:, 2:3]
    v, u = torch.meshgrid(
        torch.arange(height, dtype=F64), torch.arange(width, dtype=F64), indexing="ij"
    )
    grid = torch.stack([u, v]).expand(2, 2, height, width)
    torch.testing.assert_close(pixels, grid, rtol=0.0, atol=1e-12)


def test_depth_to_points_shared_intrinsics() -> None:
    K = _camera(5, 6)
    depth = torch.rand(3, 1, 5, 6, generator=torch.Generator().manual_seed(9), dtype=F64) + 1
    shared = depth_to_points(depth, K)
    per_image = depth_to_points(depth, K.expand(3, 3, 3))
    assert shared.shape == (3, 3, 5, 6)
    torch.testing.assert_close(shared, per_image)
    torch.testing.assert_close(shared, _pixel_rays(K, 5, 6) * depth)


def test_depth_to_points_float32() -> None:
    K = intrinsics_from_fov(60.0, 6, 8)
    points = depth_to_points(torch.full((1, 1, 6, 8), 2.0), K)
    assert points.dtype == torch.float32
    projected = torch.einsum("bij,bjhw->bihw", K, points)
    pixels = projected[:, :2] / projected[:, 2:3]
    torch.testing.assert_close(
        pixels[0, 0, 0], torch.arange(8, dtype=torch.float32), atol=1e-4, rtol=0.0
    )


# ----------------------------------------------------------------------------- normals


def _plane_depth(K: Tensor, normal: Tensor, offset: float, height: int, width: int) -> Tensor:
    """Z-depth of the plane n.p = offset seen through K: z = offset / (n . K^-1 (u, v, 1))."""
    rays = _pixel_rays(K, height, width)
    return offset / (normal.view(1, 3, 1, 1) * rays).sum(dim=1, keepdim=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("threshold", [None, 0.05])
def test_tilted_plane_normals_everywhere(dtype: torch.dtype, threshold: float | None) -> None:
    height, width = 24, 32
    K = _camera(height, width)
    normal = torch.tensor([0.3, -0.25, -1.0], dtype=F64)
    normal = normal / normal.norm()
    offset = float(normal @ torch.tensor([0.0, 0.0, 3.0], dtype=F64))  # passes through (0,0,3)
    depth = _plane_depth(K, normal, offset, height, width)
    assert bool((depth > 0).all())
    normals = depth_to_normals(depth.to(dtype), K.to(dtype), discontinuity_threshold=threshold)
    assert normals.dtype == dtype
    error = _angle_deg(normals.double(), normal.view(1, 3, 1, 1).expand_as(normals))
    limit = 1e-6 if dtype == F64 else 0.5
    assert float(error.max()) < limit  # borders included


def _sphere_scene(height: int, width: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A unit sphere at (0.1, -0.05, 3) in front of a wall at z = 8: depth, normals, hit mask, K."""
    K = _camera(height, width)
    rays = _pixel_rays(K, height, width)  # z component 1, so ray parameter = z-depth
    centre = torch.tensor([0.1, -0.05, 3.0], dtype=F64).view(1, 3, 1, 1)
    a = (rays * rays).sum(1, keepdim=True)
    b = -2 * (rays * centre).sum(1, keepdim=True)
    c = (centre * centre).sum() - 1.0
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = (-b - disc.clamp_min(0).sqrt()) / (2 * a)
    depth = torch.where(hit, t, torch.full_like(t, 8.0))
    points = rays * depth
    wall = torch.tensor([0.0, 0.0, -1.0], dtype=F64).view(1, 3, 1, 1)
    normals = torch.where(hit, points - centre, wall)  # unit radius: p - c is the unit normal
    return depth, normals, hit, K


def _four_neighbours_on(mask: Tensor) -> Tensor:
    """Number of 4-neighbours (and the pixel itself) inside ``mask`` (B,1,H,W) -> counts."""
    cross = torch.tensor([[0.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.0]], dtype=F64)
    return torch.nn.functional.conv2d(mask.double(), cross.view(1, 1, 3, 3), padding=1)


def test_sphere_normals() -> None:
    depth, expected, hit, K = _sphere_scene(96, 96)
    interior = hit & (_four_neighbours_on(hit) > 4.5)  # every difference stays on the sphere
    ring = hit & ~interior  # sphere pixels next to the wall
    wall_ring = ~hit & (_four_neighbours_on(hit) > 0.5)  # wall pixels next to the sphere
    assert int(interior.sum()) > 2000 and int(ring.sum()) > 100 and int(wall_ring.sum()) > 100
    error = _angle_deg(depth_to_normals(depth, K), expected)[:, None]
    assert float(error[interior].median()) < 0.1  # measured 0.047
    assert float(torch.quantile(error[interior], 0.9)) < 1.0  # measured 0.43 (grazing near limb)
    # across the silhouette central differences mix sphere and wall: the wall next to the sphere
    # gets a normal ~70 degrees off; with the option both sides keep to their own surface
    error_option = _angle_deg(depth_to_normals(depth, K, discontinuity_threshold=0.1), expected)
    error_option = error_option[:, None]
    assert float(error[wall_ring].min()) > 30.0
    assert float(error_option[wall_ring].max()) < 1e-6
    assert float(error[ring].median()) > 12.0  # measured 15.6
    assert float(error_option[ring].median()) < 6.0  # measured 5.0 (one-sided at grazing)
    assert float(error_option[interior].median()) < 0.1
    assert float(error_option[~hit].max()) < 1e-6  # the whole wall is exact


def _smooth_surface(height: int, width: int, seed: int) -> tuple[Tensor, Tensor, Tensor]:
    """Random smooth depth and its analytic camera-facing normals (autograd tangents); K too."""
    gen = torch.Generator().manual_seed(seed)
    K = _camera(height, width)
    phases = 2 * math.pi * torch.rand(4, generator=gen, dtype=F64)
    amps = 0.05 + 0.05 * torch.rand(2, generator=gen, dtype=F64)  # slopes up to ~30 degrees
    v, u = torch.meshgrid(
        torch.arange(height, dtype=F64), torch.arange(width, dtype=F64), indexing="ij"
    )
    u.requires_grad_()
    v.requires_grad_()
    wave_u = torch.sin(2 * math.pi * u / 37 + phases[0])
    wave_v = torch.cos(2 * math.pi * v / 29 + phases[1])
    wave_uv = torch.sin(2 * math.pi * (u + v) / 53 + phases[2])
    z = 3.0 + amps[0] * wave_u * wave_v + amps[1] * wave_uv
    k_inv = torch.linalg.inv(K[0])
    rays = [k_inv[i, 0] * u + k_inv[i, 1] * v + k_inv[i, 2] for i in range(3)]
    point = [z * r for r in rays]
    d_du = torch.stack([torch.autograd.grad(p.sum(), u, retain_graph=True)[0] for p in point])
    d_dv = torch.stack([torch.autograd.grad(p.sum(), v, retain_graph=True)[0] for p in point])
    normal = torch.linalg.cross(d_du, d_dv, dim=0)
    normal = normal / normal.norm(dim=0, keepdim=True)
    p = torch.stack(point).detach()
    normal = torch.where((normal * p).sum(0, keepdim=True) > 0, -normal, normal)
    return z.detach()[None, None], normal[None], K


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smooth_depth_normals_face_camera_and_match_analytic(seed: int) -> None:
    depth, expected, K = _smooth_surface(40, 48, seed)
    normals = depth_to_normals(depth, K)
    points = depth_to_points(depth, K)
    assert bool(((normals * points).sum(1) < 0).all())
    torch.testing.assert_close(normals.norm(dim=1), torch.ones(1, 40, 48, dtype=F64))
    error = _angle_deg(normals, expected)
    assert float(error[:, 1:-1, 1:-1].max()) < 0.3  # central differences, O(h^2); measured 0.16
    assert float(error.max()) < 3.0  # one-sided on the border, O(h); measured 2.3


def test_orientation_flip_for_mirrored_point_cloud() -> None:
    # mirroring x reverses the handedness of the pixel tangents; normals must still face the camera
    depth, _, K = _smooth_surface(20, 24, 3)
    points = depth_to_points(depth, K)
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=F64).view(1, 3, 1, 1)
    normals = points_to_normals(points)
    mirrored = points_to_normals(points * mirror)
    assert bool(((mirrored * points * mirror).sum(1) < 0).all())
    torch.testing.assert_close(mirrored, normals * mirror)


@pytest.mark.parametrize("axis", ["columns", "rows"])
def test_discontinuity_option_on_depth_step(axis: str) -> None:
    height, width = 16, 20
    K = _camera(height, width)
    depth = torch.full((1, 1, height, width), 2.0, dtype=F64)
    if axis == "columns":
        depth[..., width // 2 :] = 4.0
        boundary = torch.zeros(1, height, width, dtype=torch.bool)
        boundary[..., width // 2 - 1 : width // 2 + 1] = True
    else:
        depth[..., height // 2 :, :] = 4.0
        boundary = torch.zeros(1, height, width, dtype=torch.bool)
        boundary[:, height // 2 - 1 : height // 2 + 1] = True
    wall = torch.tensor([0.0, 0.0, -1.0], dtype=F64).view(1, 3, 1, 1).expand(1, 3, height, width)
    with_option = depth_to_normals(depth, K, discontinuity_threshold=0.1)
    torch.testing.assert_close(with_option, wall, rtol=0.0, atol=1e-4)
    without = depth_to_normals(depth, K)
    error = _angle_deg(without, wall)
    assert float(error[boundary].min()) > 10.0
    assert float(error[~boundary].max()) < 1e-6


def test_degenerate_points_give_camera_facing_normal() -> None:
    normals = points_to_normals(torch.zeros(1, 3, 3, 4, dtype=F64))
    expected = torch.tensor([0.0, 0.0, -1.0], dtype=F64).view(1, 3, 1, 1).expand(1, 3, 3, 4)
    torch.testing.assert_close(normals, expected)


@pytest.mark.parametrize("seed", [0, 1])
def test_points_to_normals_matches_kornia_in_interior(seed: int) -> None:
    depth, _, K = _smooth_surface(40, 48, seed)
    ours = depth_to_normals(depth, K)
    reference = -kornia.geometry.depth.depth_to_normals(depth, K)  # kornia's point away
    error = _angle_deg(ours, reference)[:, 2:-2, 2:-2]
    assert float(error.max()) < 0.3  # measured 0.19 (Sobel smooths across the other axis)


# ----------------------------------------------------------------------------- inverse depth


def test_inverse_depth_known_scale_and_shift_is_exact() -> None:
    gen = torch.Generator().manual_seed(0)
    depth = 1.0 + 9.0 * torch.rand(2, 1, 5, 6, generator=gen, dtype=F64)
    scale = torch.tensor([0.5, 2.0], dtype=F64).view(2, 1, 1, 1)
    shift = torch.tensor([0.1, -0.05], dtype=F64).view(2, 1, 1, 1)
    prediction = (1.0 / depth - shift) / scale  # what an affine-invariant model outputs
    recovered = inverse_depth_to_depth(prediction, scale=scale, shift=shift)
    torch.testing.assert_close(recovered, depth, rtol=1e-12, atol=0.0)
    with pytest.raises(ValueError, match="scale and shift"):
        inverse_depth_to_depth(prediction, scale=scale)


def test_inverse_depth_percentile_normalisation() -> None:
    gen = torch.Generator().manual_seed(1)
    prediction = torch.randn(3, 1, 12, 10, generator=gen, dtype=F64) * 5 + 7
    near, far = 0.5, 20.0
    depth = inverse_depth_to_depth(prediction, near=near, far=far)
    assert depth.shape == prediction.shape and depth.dtype == F64
    assert float(depth.min()) >= near - 1e-12 and float(depth.max()) <= far + 1e-12
    assert float(depth.min()) == pytest.approx(near) and float(depth.max()) == pytest.approx(far)
    for b in range(3):
        order = prediction[b].flatten().argsort()
        ordered = depth[b].flatten()[order]
        assert bool((ordered.diff() <= 1e-12).all())  # larger inverse depth is never farther
        strictly_inside = (ordered > near + 1e-9) & (ordered < far - 1e-9)
        assert bool((ordered[strictly_inside].diff() < 0).all())


def test_inverse_depth_percentiles_map_to_near_and_far() -> None:
    # 101 values 0..1: the 2nd and 98th percentiles are exactly 0.02 and 0.98
    prediction = torch.linspace(0.0, 1.0, 101, dtype=F64)
    prediction = prediction[torch.randperm(101, generator=torch.Generator().manual_seed(2))]
    prediction = prediction.view(1, 1, 1, 101)
    near, far = 1.0, 10.0
    depth = inverse_depth_to_depth(prediction, near=near, far=far)
    t = ((prediction - 0.02) / 0.96).clamp(0, 1)
    expected = 1.0 / (1.0 / far + t * (1.0 / near - 1.0 / far))
    torch.testing.assert_close(depth, expected, rtol=1e-12, atol=0.0)
    # with a mask, outliers outside it do not move the range
    with_outliers = prediction.clone()
    with_outliers[..., :3] = 1e6
    with_outliers[..., 3:5] = -1e6
    mask = torch.ones_like(prediction, dtype=torch.bool)
    mask[..., :5] = False
    masked = inverse_depth_to_depth(
        with_outliers, near=near, far=far, mask=mask, percentiles=(0.0, 100.0)
    )
    kept = prediction[..., 5:]
    lo, hi = float(kept.min()), float(kept.max())
    t = ((kept - lo) / (hi - lo)).clamp(0, 1)
    torch.testing.assert_close(masked[..., 5:], 1.0 / (1.0 / far + t * (1.0 / near - 1.0 / far)))
    torch.testing.assert_close(masked[..., :3], torch.full((1, 1, 1, 3), near, dtype=F64))
    torch.testing.assert_close(masked[..., 3:5], torch.full((1, 1, 1, 2), far, dtype=F64))


def test_inverse_depth_percentiles_interpolate_like_numpy_linear() -> None:
    # torch.quantile (linear interpolation) as the independent reference, non-integer ranks
    gen = torch.Generator().manual_seed(3)
    prediction = torch.rand(2, 1, 7, 9, generator=gen, dtype=F64)
    near, far, percentiles = 2.0, 30.0, (5.0, 90.0)
    depth = inverse_depth_to_depth(prediction, near=near, far=far, percentiles=percentiles)
    flat = prediction.reshape(2, -1)
    q = torch.tensor(percentiles, dtype=F64) / 100
    lo, hi = torch.quantile(flat, q, dim=1).view(2, 2, 1, 1, 1).unbind(0)  # (q, B)
    t = ((prediction - lo) / (hi - lo)).clamp(0, 1)
    torch.testing.assert_close(depth, 1.0 / (1.0 / far + t * (1.0 / near - 1.0 / far)))


# ----------------------------------------------------------------------------- Sobel baseline


def test_sobel_normals_constant_image() -> None:
    normals = sobel_normals(torch.full((2, 3, 8, 9), 0.4, dtype=F64))
    expected = torch.tensor([0.0, 0.0, -1.0], dtype=F64).view(1, 3, 1, 1).expand(2, 3, 8, 9)
    torch.testing.assert_close(normals, expected, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("strength", [1.0, 20.0])
def test_sobel_normals_ramps(strength: float) -> None:
    height, width, slope = 8, 10, 0.01
    u = torch.arange(width, dtype=F64).view(1, 1, 1, width).expand(1, 3, height, width)
    normals = sobel_normals(slope * u, strength=strength)
    torch.testing.assert_close(normals.norm(dim=1), torch.ones(1, height, width, dtype=F64))
    # brighter to the right = raised on the right: the normal tilts toward -x, stays facing camera
    tilt = strength * slope
    expected = torch.tensor([-tilt, 0.0, -1.0], dtype=F64) / math.sqrt(1 + tilt**2)
    inner = normals[0, :, 1:-1, 1:-1].reshape(3, -1)
    torch.testing.assert_close(inner, expected.view(3, 1).expand_as(inner), rtol=0.0, atol=1e-12)
    # a vertical ramp (brighter downward) tilts the normal toward -y; 1-channel input
    v = torch.arange(height, dtype=F64).view(1, 1, height, 1).expand(1, 1, height, width)
    normals = sobel_normals(slope * v, strength=strength)
    expected = torch.tensor([0.0, -tilt, -1.0], dtype=F64) / math.sqrt(1 + tilt**2)
    inner = normals[0, :, 1:-1, 1:-1].reshape(3, -1)
    torch.testing.assert_close(inner, expected.view(3, 1).expand_as(inner), rtol=0.0, atol=1e-12)


def test_sobel_normals_use_luminance() -> None:
    width = 10
    ramp = 0.01 * torch.arange(width, dtype=F64).view(1, 1, 1, width).expand(1, 1, 6, width)
    green_only = torch.cat([torch.zeros_like(ramp), ramp, torch.zeros_like(ramp)], dim=1)
    normals = sobel_normals(green_only)
    tilt = 0.7152 * 0.01
    assert float(normals[0, 0, 3, 4]) == pytest.approx(-tilt / math.sqrt(1 + tilt**2), rel=1e-9)


# ----------------------------------------------------------------------------- gradients


def test_gradcheck_depth_to_points() -> None:
    gen = torch.Generator().manual_seed(4)
    depth = (1.0 + torch.rand(1, 1, 3, 4, generator=gen, dtype=F64)).requires_grad_()
    K = torch.tensor([[[5.0, 0.3, 1.4], [0.0, 6.0, 1.1], [0.0, 0.0, 1.0]]], dtype=F64)
    K.requires_grad_()
    assert torch.autograd.gradcheck(depth_to_points, (depth, K))


@pytest.mark.parametrize("threshold", [None, 0.02])
def test_gradcheck_points_to_normals(threshold: float | None) -> None:
    gen = torch.Generator().manual_seed(6)
    K = _camera(3, 4)
    depth = 2.0 + 0.1 * torch.rand(1, 1, 3, 4, generator=gen, dtype=F64)
    points = depth_to_points(depth, K).requires_grad_()

    def fn(p: Tensor) -> Tensor:
        return points_to_normals(p, discontinuity_threshold=threshold)

    assert torch.autograd.gradcheck(fn, (points,))
