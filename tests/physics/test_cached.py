"""The cached fast path equals the reference relight (fast path against reference path)."""

from collections.abc import Callable

import pytest
import torch

import physlit_aug as pa
from physlit_aug.physics import shading
from physlit_aug.physics.cached import (
    PreparedRelight,
    prepare_diffuse,
    prepare_relight,
    relight_prepared,
    relight_prepared_pixelwise,
)
from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.fitting import sh_basis_maps
from physlit_aug.physics.geometry import depth_to_points

from .test_shading import _lighting, _observed, _sphere_scene


@pytest.mark.parametrize("arrangement", [relight_prepared, relight_prepared_pixelwise])
@pytest.mark.parametrize("materials", [False, True])
@pytest.mark.parametrize("with_visibility", [False, True])
def test_cached_relight_equals_reference(arrangement: Callable[..., torch.Tensor],
                                         materials: bool, with_visibility: bool) -> None:
    scene = _sphere_scene(size=20, dtype=torch.float64, materials=materials)
    seen, image = _observed(scene, _lighting(seed=0))
    target = _lighting(seed=3)  # SH + a lamp + a sun
    visibility = None
    if with_visibility:
        gen = torch.Generator().manual_seed(5)
        visibility = torch.rand(1, 2, *scene.size, generator=gen, dtype=torch.float64)
    linear = srgb_to_linear(image)
    reference = shading.relight_linear(linear, seen, target, visibility)
    fast = arrangement(prepare_relight(linear, seen), target, visibility)
    torch.testing.assert_close(fast, reference, atol=1e-10, rtol=1e-9)
    no_lights = pa.Lighting(sh=target.sh)
    torch.testing.assert_close(arrangement(prepare_relight(linear, seen), no_lights),
                               shading.relight_linear(linear, seen, no_lights),
                               atol=1e-10, rtol=1e-9)
    if arrangement is not relight_prepared:
        return
    # A basis computed beforehand (the transform's fit uses it too) is the buffer itself.
    basis = sh_basis_maps(seen.normals)
    prepared = prepare_relight(linear, seen, basis=basis)
    assert prepared.basis is basis
    assert torch.equal(relight_prepared(prepared, target, visibility), fast)


def test_prepared_diffuse_radiance_equals_albedo_times_diffuse_shading() -> None:
    scene = _sphere_scene(size=20, dtype=torch.float64, materials=True)  # gloss is ignored
    points = depth_to_points(scene.depth, scene.K)
    for target in (_lighting(seed=3), pa.Lighting(sh=_lighting(seed=4).sh)):
        reference = scene.albedo * shading.diffuse_shading(scene.normals, target, points)
        fast = relight_prepared(prepare_diffuse(scene.normals, points, scene.albedo), target)
        torch.testing.assert_close(fast, reference, atol=1e-12, rtol=1e-10)


def test_cached_relight_float32_batch() -> None:
    one = _sphere_scene(size=16, dtype=torch.float32, materials=True)
    scene = pa.SceneEstimate(**{k: torch.cat([v, v.flip(-1)]) for k, v in one.tensors().items()})
    light = _lighting(dtype=torch.float32)
    both = pa.Lighting(sh=torch.cat([light.sh, 0.5 * light.sh]),
                       point_lights=pa.PointLights(
                           position=light.point_lights.position.expand(2, -1, -1),  # type: ignore[union-attr]
                           intensity=light.point_lights.intensity.expand(2, -1, -1)))  # type: ignore[union-attr]
    image = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    reference = shading.relight_linear(image, scene, both)
    prepared = prepare_relight(image, scene)
    torch.testing.assert_close(relight_prepared(prepared, both), reference, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(relight_prepared_pixelwise(prepared, both), reference, atol=1e-5,
                               rtol=1e-5)


def test_compiled_pixelwise_relight_and_encoding_equal_eager() -> None:
    # What benchmarks/bench_shading.py times: the pixelwise arrangement and the sRGB encoding
    # under torch.compile (linear_to_srgb_clipped then takes its polynomial branch) vs eager.
    scene = _sphere_scene(size=16, dtype=torch.float32, materials=True)
    seen, image = _observed(scene, _lighting(dtype=torch.float32, seed=0))
    target = _lighting(dtype=torch.float32, seed=3)
    prepared = prepare_relight(srgb_to_linear(image), seen)

    def encode(prep: PreparedRelight, lighting: pa.Lighting) -> torch.Tensor:
        return linear_to_srgb_clipped(relight_prepared_pixelwise(prep, lighting))

    compiled = torch.compile(encode, fullgraph=True)
    expected = linear_to_srgb_clipped(relight_prepared(prepared, target))
    torch.testing.assert_close(compiled(prepared, target), expected, atol=2e-6, rtol=0)


def test_compiled_stages_pad_lights_and_keep_one_graph_per_kind_of_scene() -> None:
    # compiled_shade_srgb pads missing lamps/suns with lights that are off and traces every
    # image's lamp and sun: the same values as the eager functions, one graph for every size,
    # batch and combination of lights (a glossy scene adds one shading graph). Graphs traced
    # with the "eager" backend (dynamo's graph count; inductor would generate code per graph).
    from torch._dynamo.utils import counters

    from physlit_aug.physics.cached import compiled_light_visibility, compiled_shade_srgb
    from physlit_aug.physics.shadows import screen_space_visibility

    torch._dynamo.reset()
    before = counters["stats"]["unique_graphs"]
    light = _lighting(dtype=torch.float32, seed=3)
    assert light.point_lights is not None and light.directional_lights is not None
    cases = [(16, 1, True, True, False), (20, 1, False, True, False), (24, 3, True, False, False),
             (18, 5, False, False, False), (17, 2, True, True, False), (16, 1, True, True, True),
             (20, 4, False, True, True)]
    for size, batch, lamp, sun, materials in cases:
        scene = _sphere_scene(size=size, dtype=torch.float32, materials=materials)
        seen, image = _observed(scene, _lighting(dtype=torch.float32, seed=0))
        seen = seen.select(torch.zeros(batch, dtype=torch.long))
        image = image.expand(batch, -1, -1, -1)
        lamps = pa.PointLights(position=light.point_lights.position.expand(batch, -1, -1),
                               intensity=light.point_lights.intensity.expand(batch, -1, -1))
        suns = pa.DirectionalLights(
            direction=light.directional_lights.direction.expand(batch, -1, -1),
            irradiance=light.directional_lights.irradiance.expand(batch, -1, -1))
        target = pa.Lighting(sh=light.sh.expand(batch, -1, -1),
                             point_lights=lamps if lamp else None,
                             directional_lights=suns if sun else None)
        prepared = prepare_relight(srgb_to_linear(image), seen)
        count = int(lamp) + int(sun)
        visibility = torch.rand(batch, count, size, size) if count else None
        torch.testing.assert_close(
            compiled_shade_srgb(prepared, target, visibility, range(count), backend="eager"),
            linear_to_srgb_clipped(relight_prepared(prepared, target, visibility)),
            atol=1e-6, rtol=0)
        points = depth_to_points(seen.depth, seen.K)
        extent = seen.depth.flatten(1).amax(dim=1).view(-1, 1, 1, 1)
        lamp_at, sun_to = lamps.position[:, 0], suns.direction[:, 0]
        traced = compiled_light_visibility(points, seen.depth, seen.K, extent, lamp_at, sun_to,
                                           steps=16, backend="eager")
        to_lamp = lamp_at[:, :, None, None] - points
        distance = to_lamp.norm(dim=1, keepdim=True)
        expected = torch.cat([
            screen_space_visibility(points, seen.depth, seen.K, to_lamp / distance, distance,
                                    steps=16),
            screen_space_visibility(points, seen.depth, seen.K, sun_to[:, :, None, None],
                                    extent, steps=16)], dim=1)
        assert torch.equal(traced, expected)
    # shading (diffuse), shading (glossy), trace
    assert counters["stats"]["unique_graphs"] - before == 3
