"""The cached fast path equals the reference relight (fast path against reference path)."""

import pytest
import torch

import physlit_aug as pa
from physlit_aug.physics import shading
from physlit_aug.physics.cached import prepare_relight, relight_prepared
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.relighting import sh_basis_maps

from .test_shading import _lighting, _observed, _sphere_scene


@pytest.mark.parametrize("materials", [False, True])
@pytest.mark.parametrize("with_visibility", [False, True])
def test_cached_relight_equals_reference(materials: bool, with_visibility: bool) -> None:
    scene = _sphere_scene(size=20, dtype=torch.float64, materials=materials)
    seen, image = _observed(scene, _lighting(seed=0))
    target = _lighting(seed=3)
    visibility = None
    if with_visibility:
        gen = torch.Generator().manual_seed(5)
        visibility = torch.rand(1, 2, *scene.size, generator=gen, dtype=torch.float64)
    linear = srgb_to_linear(image)
    reference = shading.relight_linear(linear, seen, target, visibility)
    fast = relight_prepared(prepare_relight(linear, seen), target, visibility)
    torch.testing.assert_close(fast, reference, atol=1e-10, rtol=1e-9)
    # A basis computed beforehand (the transform's fit uses it too) is the buffer itself.
    basis = sh_basis_maps(seen.normals)
    prepared = prepare_relight(linear, seen, basis=basis)
    assert prepared.basis is basis
    assert torch.equal(relight_prepared(prepared, target, visibility), fast)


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
    fast = relight_prepared(prepare_relight(image, scene), both)
    torch.testing.assert_close(fast, reference, atol=1e-5, rtol=1e-5)
