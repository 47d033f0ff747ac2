"""Screen-space shadows against the analytic shadow of a floating slab on a wall."""

import math
from collections.abc import Callable

import pytest
import torch
import torch.nn.functional as F

from physlit_aug.physics.geometry import depth_to_points, intrinsics_from_fov
from physlit_aug.physics.shadows import screen_space_visibility

SIZE = 96
# The marching loop under torch.compile is a different arrangement (one fused loop, an indexed
# read instead of grid_sample): it must pass the same references.
_compiled = torch.compile(screen_space_visibility, fullgraph=True)
TRACES = pytest.mark.parametrize("trace", [screen_space_visibility, _compiled],
                                 ids=["eager", "compiled"])


def _dilate(mask: torch.Tensor) -> torch.Tensor:
    return F.max_pool2d(mask[None, None].double(), 3, stride=1, padding=1)[0, 0] > 0


def _slab_scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A 1 m square slab at z=4 in front of a wall at z=5; returns depth, K, rays' x', y'."""
    K = intrinsics_from_fov(60.0, SIZE, SIZE, dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(SIZE, dtype=torch.float64),
                          torch.arange(SIZE, dtype=torch.float64), indexing="ij")
    xr, yr = (u - K[0, 0, 2]) / K[0, 0, 0], (v - K[0, 1, 2]) / K[0, 1, 1]
    slab = ((4 * xr).abs() <= 0.5) & ((4 * yr).abs() <= 0.5)
    depth = torch.where(slab, 4.0, 5.0).to(torch.float64)[None, None]
    return depth, K, xr, yr


@TRACES
def test_directional_shadow_matches_the_analytic_region(trace: Callable[..., torch.Tensor]
                                                        ) -> None:
    depth, K, xr, yr = _slab_scene()
    theta = math.radians(30.0)
    light = torch.tensor([math.sin(theta), 0.0, -math.cos(theta)], dtype=torch.float64)
    points = depth_to_points(depth, K)
    # The slab is infinitely thin: tell the marcher (thicker occluders would also shadow rays
    # that pass just behind the slab's rim, which is the screen-space thickness assumption).
    vis = trace(points, depth, K, light.view(1, 3, 1, 1),
                torch.full((1, 1, 1, 1), 3.0, dtype=torch.float64), steps=48, thickness=0.02)
    # Wall point (xw, yw, 5) is shadowed when xw + tan(theta) lies on the slab (|x|, |y| <= 0.5).
    xw, yw = 5 * xr, 5 * yr
    on_wall = depth[0, 0] == 5.0
    expected = on_wall & ((xw + math.tan(theta)).abs() <= 0.5) & (yw.abs() <= 0.5)
    shadow = vis[0, 0] < 0.5
    assert int(expected.sum()) > 100
    # Equal up to one pixel of discretisation at the region's rim.
    assert not bool((shadow & ~_dilate(expected)).any())
    assert not bool((~shadow & ~_dilate(~expected)).any())
    assert float((shadow & expected).sum()) / float(expected.sum()) > 0.8
    assert not bool(shadow[depth[0, 0] == 4.0].any())  # the slab's lit face is not shadowed


@TRACES
def test_point_light_shadow_is_the_slab_projected_from_the_lamp(
        trace: Callable[..., torch.Tensor]) -> None:
    depth, K, xr, yr = _slab_scene()
    points = depth_to_points(depth, K)
    lamp = (-1.5, 0.0, 1.0)
    to_light = torch.tensor(lamp, dtype=torch.float64).view(1, 3, 1, 1) - points
    distance = to_light.norm(dim=1, keepdim=True)
    vis = trace(points, depth, K, to_light / distance, distance, steps=48, thickness=0.02)
    # Wall point w (z=5) is shadowed when the segment to the lamp L crosses the slab plane z=4
    # inside the slab: s = L + (w - L) * (4 - Lz) / (5 - Lz), |s_x|, |s_y| <= 0.5.
    xw, yw = 5 * xr, 5 * yr
    frac = (4.0 - lamp[2]) / (5.0 - lamp[2])
    sx, sy = lamp[0] + (xw - lamp[0]) * frac, lamp[1] + (yw - lamp[1]) * frac
    expected = (depth[0, 0] == 5.0) & (sx.abs() <= 0.5) & (sy.abs() <= 0.5)
    shadow = vis[0, 0] < 0.5
    assert int(expected.sum()) > 100
    assert not bool((shadow & ~_dilate(expected)).any())
    assert not bool((~shadow & ~_dilate(~expected)).any())
    assert not bool(shadow[depth[0, 0] == 4.0].any())


def _rough_scene(batch: int = 2, height: int = 33, width: int = 41, skew: float = 0.0
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth with bumps and 10% of pixels pulled forward (occluders), its K and points."""
    gen = torch.Generator().manual_seed(0)
    depth = 2.0 + F.avg_pool2d(3.0 * torch.rand(batch, 1, height + 4, width + 4, generator=gen),
                               5, 1)
    depth = torch.where(torch.rand(batch, 1, height, width, generator=gen) < 0.1, 0.6 * depth,
                        depth)
    K = intrinsics_from_fov(60.0, height, width, batch_size=batch)
    K[:, 0, 1] = skew
    return depth, K, depth_to_points(depth, K)


@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_marching_steps_together_equals_one_step_at_a_time(skew: float,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    from physlit_aug.physics import shadows

    depth, K, points = _rough_scene(skew=skew)
    lamp = torch.tensor([[0.5, -1.0, 1.0], [-0.8, -0.5, 2.0]]).view(2, 3, 1, 1)
    to_lamp = lamp - points
    distance = to_lamp.norm(dim=1, keepdim=True)
    runs = []
    for chunk in (1, 1 << 20):  # one step per pass; all steps in one pass
        monkeypatch.setattr(shadows, "CHUNK_SAMPLES", chunk)
        runs.append(screen_space_visibility(points, depth, K, to_lamp / distance, distance,
                                            steps=24))
    assert torch.equal(runs[0], runs[1])
    assert 0 < int((runs[0] == 0).sum()) < runs[0].numel()  # some shadow, not all


@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_compiled_trace_equals_eager_sample_for_sample(skew: float) -> None:
    depth, K, points = _rough_scene(skew=skew)
    lamp = torch.tensor([[0.5, -1.0, 1.0], [-0.8, -0.5, 2.0]]).view(2, 3, 1, 1)
    to_lamp = lamp - points
    distance = to_lamp.norm(dim=1, keepdim=True)
    sun = F.normalize(torch.tensor([[0.6, -0.5, -0.4], [-0.3, -0.9, 0.2]]), dim=1).view(2, 3, 1, 1)
    extent = depth.amax(dim=(1, 2, 3), keepdim=True)
    for to_light, reach in ((to_lamp / distance, distance), (sun, extent)):
        expected = screen_space_visibility(points, depth, K, to_light, reach, steps=16)
        assert 0 < int((expected == 0).sum()) < expected.numel()  # some shadow, not all
        assert torch.equal(_compiled(points, depth, K, to_light, reach, steps=16), expected)


def test_compiled_trace_handles_the_camera_plane_and_nan_like_eager() -> None:
    # Depths at the camera (the eager loop's explicit near-camera test) and NaN rays (read as
    # unblocked, and never an index outside the buffer).
    depth, K, points = _rough_scene()
    depth = depth.clone()
    depth[:, :, :4] = 0.0
    points = depth_to_points(depth, K)
    to_light = F.normalize(torch.tensor([0.2, -0.9, 0.3]), dim=0).view(1, 3, 1, 1)
    to_light = to_light.expand(2, 3, 33, 41).clone()
    to_light[:, :, 10:14, 5:9] = math.nan
    reach = torch.full((2, 1, 1, 1), 6.0)
    expected = screen_space_visibility(points, depth, K, to_light, reach, steps=16)
    assert bool((expected[:, :, 10:14, 5:9] == 1.0).all())
    assert torch.equal(_compiled(points, depth, K, to_light, reach, steps=16), expected)
