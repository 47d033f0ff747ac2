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
