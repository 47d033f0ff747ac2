"""Graceful failure (physlit_aug.physics.fallback) and its wiring: estimate's mirror confidence,
the relight's fallback, the cache and SceneMaps carrying the confidence."""

import math

import pytest
import torch

import physlit_aug as pa
from physlit_aug.adapters.scene_maps import maps_to_scene, scene_maps
from physlit_aug.cache import SceneCache, compact_scene, expand_scene
from physlit_aug.estimators.base import DepthPrediction
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.physics.fallback import (
    CONFIDENCE_DEG,
    RATIO_EPS,
    low_pass,
    mirror_back,
    mirror_confidence,
    smooth_change,
)
from physlit_aug.physics.scene import SceneEstimate

FAST = RetinexDecomposer(iterations=20)


def tilted(x: float, height: int = 32, width: int = 48) -> torch.Tensor:
    n = torch.tensor([x, 0.0, -math.sqrt(1 - x * x)]).view(1, 3, 1, 1)
    return n.expand(1, 3, height, width).clone()


def test_mirror_confidence_is_one_for_agreement_and_falls_as_a_gaussian_in_angle() -> None:
    n = tilted(0.0)
    assert torch.allclose(mirror_confidence(n, n), torch.ones(1, 1, 32, 48))
    angle = math.radians(CONFIDENCE_DEG)
    other = tilted(math.sin(angle))
    assert torch.allclose(mirror_confidence(n, other), torch.full((1, 1, 32, 48), math.exp(-1)),
                          atol=1e-4)
    assert float(mirror_confidence(n, tilted(1.0)).max()) < 1e-30  # 90 deg apart


def test_mirror_back_undoes_a_mirror_and_negates_x() -> None:
    n = torch.nn.functional.normalize(torch.randn(2, 3, 5, 7), dim=1)
    assert torch.equal(mirror_back(mirror_back(n)), n)
    back = mirror_back(n)
    assert torch.equal(back[:, 0], -n[:, 0].flip(-1))
    assert torch.equal(back[:, 1:], n[:, 1:].flip(-1))


def test_smooth_change_keeps_trusted_pixels_and_a_uniform_gain() -> None:
    gen = torch.Generator().manual_seed(0)
    image = torch.rand(2, 3, 40, 60, generator=gen)
    relit = torch.rand(2, 3, 40, 60, generator=gen)
    assert torch.allclose(smooth_change(image, relit, torch.ones(2, 1, 40, 60)), relit, atol=1e-5)
    gain = (image + RATIO_EPS) * 0.6 - RATIO_EPS
    assert torch.allclose(smooth_change(image, gain, torch.zeros(2, 1, 40, 60)), gain.clamp(0, 1),
                          atol=1e-5)


def test_smooth_change_removes_a_blotchy_change_but_not_the_image_texture() -> None:
    gen = torch.Generator().manual_seed(1)
    texture = 0.2 + 0.6 * torch.rand(1, 3, 64, 64, generator=gen)  # the image's own detail
    smooth = torch.linspace(0.8, 1.2, 64).view(1, 1, 1, 64)  # a light falling off
    blotches = 1.0 + 0.3 * torch.randn(1, 1, 64, 64, generator=gen)  # the estimate's errors
    relit = (texture * smooth * blotches).clamp(0, 1)
    out = smooth_change(texture, relit, torch.zeros(1, 1, 64, 64))
    ratio = (out + RATIO_EPS) / (texture + RATIO_EPS)
    wanted = (texture * smooth + RATIO_EPS) / (texture + RATIO_EPS)
    before = (relit + RATIO_EPS) / (texture + RATIO_EPS)
    # The change's fine structure is (nearly: the cells' interpolation and clipping remain)
    # gone, its smooth part kept ...
    fine_after = float((ratio - low_pass(ratio)).square().mean())
    fine_before = float((before - low_pass(before)).square().mean())
    assert fine_after < 0.05 * fine_before
    assert float((ratio - wanted).abs().mean()) < 0.4 * float((before - wanted).abs().mean())
    # ... and the texture is still the image's (out / image is smooth, not out itself).
    assert float((out - low_pass(out)).abs().mean()) > 0.05


def test_scene_confidence_is_validated() -> None:
    n = tilted(0.0, 4, 5)
    kwargs = dict(depth=torch.ones(1, 1, 4, 5), normals=n, albedo=torch.full((1, 3, 4, 5), 0.5),
                  shading=torch.ones(1, 1, 4, 5), K=torch.eye(3)[None])
    SceneEstimate(**kwargs, confidence=torch.rand(1, 1, 4, 5))
    with pytest.raises(ValueError, match="confidence"):
        SceneEstimate(**kwargs, confidence=torch.full((1, 1, 4, 5), 1.5))
    with pytest.raises(ValueError, match="confidence"):
        SceneEstimate(**kwargs, confidence=torch.ones(1, 2, 4, 5))


class FixedNormals:
    """A depth estimator that ignores the image: the same tilted normals for an image and its
    mirror (so the two disagree by twice the tilt)."""

    identity = "fixed-normals"

    def __init__(self, x: float) -> None:
        self.x = x

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        b, _, h, w = image.shape
        return DepthPrediction(depth=torch.full((b, 1, h, w), 2.0), K=None,
                               normals=tilted(self.x, h, w).expand(b, 3, h, w))


def test_estimate_averages_the_mirrored_normals_and_scores_their_agreement() -> None:
    image = torch.rand(1, 3, 32, 48, generator=torch.Generator().manual_seed(2))
    # Upright normals mirror into themselves: full confidence, unchanged normals.
    scene = pa.estimate(image, depth=FixedNormals(0.0), intrinsics=FAST)
    assert torch.allclose(scene.confidence, torch.ones_like(scene.confidence), atol=1e-5)
    # Normals tilted by 30 deg whatever the image: the mirror says 60 deg, no confidence, and
    # the mean of the two is the upright normal.
    scene = pa.estimate(image, depth=FixedNormals(0.5), intrinsics=FAST)
    assert float(scene.confidence.max()) < 1e-6
    assert torch.allclose(scene.normals, tilted(0.0), atol=1e-5)
    plain = pa.estimate(image, depth=FixedNormals(0.5), intrinsics=FAST, mirror=False)
    assert plain.confidence is None and torch.allclose(plain.normals, tilted(0.5), atol=1e-5)
    given = pa.estimate(image, depth=torch.full((1, 32, 48), 2.0), intrinsics=FAST)
    assert given.confidence is None  # the user's depth is trusted


def test_relight_falls_back_only_where_the_confidence_is_low() -> None:
    image = torch.rand(1, 3, 32, 48, generator=torch.Generator().manual_seed(3))
    scene = pa.estimate(image, depth=FixedNormals(0.5), intrinsics=FAST, mirror=False)
    lighting = pa.fit_lighting(image, scene)
    lighting = pa.Lighting(sh=lighting.sh * 1.5, point_lights=pa.PointLights(
        torch.tensor([[[0.5, 0.0, 1.0]]]), torch.full((1, 1, 3), 2.0)))
    sharp = pa.relight(image, lighting, scene)
    trusted = pa.relight(image, lighting, SceneEstimate(**{**scene.tensors(),
                                                           "confidence": torch.ones(1, 1, 32, 48)}))
    assert torch.allclose(trusted, sharp, atol=1e-5)
    untrusted = pa.relight(image, lighting, SceneEstimate(
        **{**scene.tensors(), "confidence": torch.zeros(1, 1, 32, 48)}))
    assert torch.allclose(untrusted, smooth_change(image, sharp, torch.zeros(1, 1, 32, 48)),
                          atol=1e-6)
    assert not torch.allclose(untrusted, sharp, atol=1e-3)


def test_physics_relight_uses_the_confidence_eager_and_compiled_alike() -> None:
    image = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(4))
    scene = pa.estimate(image, depth=FixedNormals(0.3), intrinsics=FAST, mirror=False)
    half = SceneEstimate(**{**scene.tensors(), "confidence": torch.full((2, 1, 32, 48), 0.5)})
    transform = pa.PhysicsRelight(severity=5, seed=0, auto_exposure=False)
    params = transform.make_params(scene)
    plain = transform.transform(image, scene, params)
    blended = transform.transform(image, half, params)
    assert torch.allclose(blended, smooth_change(image, plain, half.confidence), atol=1e-5)


def test_cache_and_scene_maps_carry_the_confidence(tmp_path) -> None:
    image = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(5))
    scene = pa.estimate(image, depth=FixedNormals(0.2), intrinsics=FAST)
    assert scene.confidence is not None
    cache = SceneCache(tmp_path)
    path = cache.save("k", scene, pa.fit_lighting(image, scene))
    assert path.stat().st_size <= 64 * 1024  # the scale issue's budget per 256x256 image
    loaded, _ = cache.load("k", image)
    assert torch.allclose(loaded.confidence, scene.confidence, atol=1.0 / 255 + 1e-3)
    expanded = expand_scene(image, compact_scene(scene))
    maps = scene_maps(scene)
    assert maps.shape[1] == 6
    from_maps = maps_to_scene(image, maps)
    assert torch.allclose(from_maps.confidence, scene.confidence, atol=1e-5)
    assert torch.allclose(expanded.confidence, scene.confidence, atol=1e-2)


@pytest.mark.parametrize("size", [(40, 60), (37, 23), (256, 256), (5, 9)])
def test_low_pass_keeps_planes_and_averages_cells(size) -> None:
    height, width = size
    y = torch.linspace(-1, 1, height).view(1, 1, height, 1)
    x = torch.linspace(-1, 1, width).view(1, 1, 1, width)
    plane = (0.5 + 0.2 * x + 0.1 * y).expand(2, 3, height, width)
    smooth = low_pass(plane)
    assert smooth.shape == plane.shape
    # Linear between cell centres: a plane is kept inside the outer half-cells.
    cell = max(1, round(max(height, width) / 20))
    inner = (slice(None), slice(None), slice(cell, height - cell), slice(cell, width - cell))
    if height > 2 * cell and width > 2 * cell:
        assert torch.allclose(smooth[inner], plane[inner], atol=1e-5)
    noise = torch.randn(2, 3, height, width, generator=torch.Generator().manual_seed(0))
    assert float(low_pass(noise).std()) < 0.5 * float(noise.std()) or cell == 1
