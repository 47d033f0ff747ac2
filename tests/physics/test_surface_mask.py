"""Pixels without a surface (sky, void): the bundled sky head marks them, relights keep them,
the cache and SceneMaps carry them."""

import dataclasses
from pathlib import Path

import pytest
import torch

import physlit_aug as pa
from physlit_aug.adapters.scene_maps import maps_to_scene, scene_maps
from physlit_aug.cache import SceneCache, pack_mask, unpack_mask
from physlit_aug.estimators.base import DepthPrediction
from physlit_aug.estimators.bundled import BundledDepth, save_net
from physlit_aug.estimators.nets import SKY_HEAD, UNet, depth_net_config
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.physics.fallback import smooth_change
from physlit_aug.physics.scene import SceneEstimate

FAST = RetinexDecomposer(iterations=20)


def _sky_rows(batch: int, height: int, width: int, rows: int) -> torch.Tensor:
    """A surface mask whose top ``rows`` rows are sky."""
    mask = torch.ones(batch, 1, height, width, dtype=torch.bool)
    mask[:, :, :rows] = False
    return mask


class WithSky:
    """A depth estimator whose prediction marks the top rows as sky."""

    identity = "with-sky"

    def __init__(self, rows: int) -> None:
        self.rows = rows

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        b, _, h, w = image.shape
        rows = torch.linspace(1.0, 3.0, h).view(1, 1, h, 1).expand(b, 1, h, w).clone()
        return DepthPrediction(depth=rows, mask=_sky_rows(b, h, w, self.rows))


def _sun_lighting(image: torch.Tensor, scene: SceneEstimate) -> pa.Lighting:
    base = pa.fit_lighting(image, scene)
    return pa.Lighting(sh=base.sh, directional_lights=pa.DirectionalLights(
        torch.nn.functional.normalize(torch.tensor([[[0.3, -0.8, -0.5]]]), dim=-1),
        torch.full((1, 1, 3), 3.0)))


def test_relight_keeps_the_sky_and_changes_nothing_else() -> None:
    image = torch.rand(1, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    scene = pa.estimate(image, depth=WithSky(10), intrinsics=FAST, mirror=False)
    assert scene.mask is not None and not bool(scene.mask[:, :, :10].any())
    lighting = _sun_lighting(image, scene)
    out = pa.relight(image, lighting, scene)
    assert torch.equal(out[:, :, :10], image[:, :, :10])  # exactly the input
    everywhere = pa.relight(image, lighting, SceneEstimate(**{**scene.tensors(), "mask": None}))
    assert torch.equal(out[:, :, 10:], everywhere[:, :, 10:])
    assert float((everywhere[:, :, :10] - image[:, :, :10]).abs().max()) > 0.05  # a real change


def test_physics_relight_keeps_the_sky_eager_and_compiled_with_the_fallback(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The fallback is the relight's step before the lights' bounce: here without the bounce
    (tests/physics/test_bounce.py covers it, and that it keeps the sky too)."""
    from physlit_aug import transforms

    monkeypatch.setattr(transforms, "add_bounce", lambda context, out, lighting, vis: out)
    image = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(1))
    scene = pa.estimate(image, depth=WithSky(8), intrinsics=FAST, mirror=False)
    half = SceneEstimate(**{**scene.tensors(), "confidence": torch.full((2, 1, 32, 48), 0.5)})
    for compiled in (False, True):
        transform = pa.PhysicsRelight(severity=5, seed=0, auto_exposure=False, compiled=compiled)
        params = transform.make_params(scene)
        out = transform.transform(image, half, params)
        applied = params.applied.view(-1, 1, 1, 1)
        assert torch.equal(out[:, :, :8], image[:, :, :8]), compiled
        # The same context (the fit and the averages leave the sky out), without the last step.
        context = transform.prepare(image, half)
        plain = transform.transform(image, half, params,
                                    context=dataclasses.replace(context, fallback=None))
        expected = torch.where(applied, smooth_change(image, plain, half.confidence,
                                                      half.mask), image)
        assert torch.allclose(out, expected, atol=1e-5), compiled


def test_the_sky_does_not_leak_into_the_smooth_part_of_the_change() -> None:
    image = torch.full((1, 3, 40, 40), 0.5)
    relit = image.clone()
    relit[:, :, :20] = 0.9  # the relight brightened the sky only
    surface = _sky_rows(1, 40, 40, 20)
    out = smooth_change(image, relit, torch.zeros(1, 1, 40, 40), surface)
    assert torch.equal(out, image)  # sky put back, and the ground got none of its change


def test_bundled_depth_with_a_sky_head_marks_the_sky(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = UNet(depth_net_config((4, 8, 8, 8, 8), sky=True)).eval()
    assert SKY_HEAD in net.config.heads
    image = torch.rand(1, 3, 64, 80, generator=torch.Generator().manual_seed(2))
    for bias, sky_everywhere in ((20.0, True), (-20.0, False)):
        with torch.no_grad():
            net.outputs[SKY_HEAD].weight.zero_()
            net.outputs[SKY_HEAD].bias.fill_(bias)
        save_net(net, tmp_path / "depth.safetensors")
        prediction = BundledDepth(tmp_path / "depth.safetensors")(image)
        assert prediction.mask is not None and prediction.mask.shape == (1, 1, 64, 80)
        assert bool((~prediction.mask).all()) == sky_everywhere
        assert bool(prediction.mask.all()) == (not sky_everywhere)
    plain = UNet(depth_net_config((4, 8, 8, 8, 8))).eval()
    save_net(plain, tmp_path / "plain.safetensors")
    assert BundledDepth(tmp_path / "plain.safetensors")(image).mask is None


def test_mask_packs_eight_pixels_to_a_byte() -> None:
    mask = torch.rand(2, 1, 13, 37, generator=torch.Generator().manual_seed(3)) > 0.4
    packed = pack_mask(mask)
    assert packed.shape == (2, 1, 13, 5) and packed.dtype == torch.uint8
    assert torch.equal(unpack_mask(packed, 37), mask)


def test_cache_and_scene_maps_carry_the_sky(tmp_path: Path) -> None:
    image = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(4))
    scene = pa.estimate(image, depth=WithSky(96), intrinsics=FAST)
    cache = SceneCache(tmp_path)
    path = cache.save("k", scene, pa.fit_lighting(image, scene))
    assert path.stat().st_size <= 64 * 1024  # with the confidence and the mask
    loaded, _ = cache.load("k", image)
    assert loaded.mask is not None
    assert float((loaded.mask != scene.mask).float().mean()) < 0.01  # only at the boundary
    assert bool(loaded.mask[:, :, 100:].all()) and not bool(loaded.mask[:, :, :92].any())
    from_maps = maps_to_scene(image, scene_maps(scene))
    assert torch.equal(from_maps.mask, scene.mask)


class SkyOnTheLeft:
    """Marks the left quarter of whatever image it sees as sky (a mirror moves it)."""

    identity = "sky-left"

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        b, _, h, w = image.shape
        mask = torch.ones(b, 1, h, w, dtype=torch.bool)
        mask[..., : w // 4] = False
        return DepthPrediction(depth=torch.full((b, 1, h, w), 2.0), mask=mask)


def test_the_sky_is_where_the_image_and_its_mirror_agree() -> None:
    image = torch.rand(1, 3, 32, 48, generator=torch.Generator().manual_seed(5))
    # The two views disagree everywhere: no pixel is sky.
    assert bool(pa.estimate(image, depth=SkyOnTheLeft(), intrinsics=FAST).mask.all())
    plain = pa.estimate(image, depth=SkyOnTheLeft(), intrinsics=FAST, mirror=False)
    assert not bool(plain.mask[..., :12].any()) and bool(plain.mask[..., 12:].all())
    agreed = pa.estimate(image, depth=WithSky(10), intrinsics=FAST)
    assert not bool(agreed.mask[:, :, :10].any()) and bool(agreed.mask[:, :, 10:].all())


def test_filled_sensor_holes_are_left_as_they_are() -> None:
    from physlit_aug.estimators.depth import GivenDepth

    image = torch.rand(1, 3, 24, 32, generator=torch.Generator().manual_seed(6))
    depth = torch.full((1, 1, 24, 32), 2.0)
    depth[..., 5:9, 10:16] = 0.0  # a sensor hole
    scene = pa.estimate(image, depth=GivenDepth(depth, holes="fill"), intrinsics=FAST)
    out = pa.relight(image, _sun_lighting(image, scene), scene)
    assert torch.equal(out[..., 5:9, 10:16], image[..., 5:9, 10:16])
    assert not torch.equal(out, image)


def test_pixels_without_a_surface_cast_no_shadow() -> None:
    """A wall at 3 m under a grazing sun from above; the top rows (sky) hold a depth just in
    front of it, as an estimator may put anywhere in the sky. Marked as sky they shadow
    nothing; unmarked they shadow the wall below them."""
    from physlit_aug.lighting import shadow_geometry
    from physlit_aug.physics.geometry import intrinsics_from_fov
    from physlit_aug.physics.shadows import screen_space_visibility

    height, width = 32, 32
    depth = torch.full((1, 1, height, width), 3.0)
    depth[:, :, :8] = 2.8
    scene = SceneEstimate(depth=depth, normals=torch.tensor([0.0, 0.0, -1.0]).view(
        1, 3, 1, 1).expand(1, 3, height, width).clone(), albedo=torch.full((1, 3, height, width),
        0.5), shading=torch.ones(1, 1, height, width), K=intrinsics_from_fov(60.0, height, width),
        mask=_sky_rows(1, height, width, 8))
    to_sun = torch.nn.functional.normalize(torch.tensor([0.0, -1.0, -0.05]), dim=0).view(
        1, 3, 1, 1)

    def visibility(of: SceneEstimate) -> torch.Tensor:
        geometry = shadow_geometry(of)
        return screen_space_visibility(geometry.points, geometry.depth, geometry.K, to_sun,
                                       geometry.extent)[:, :, 8:]

    assert float(visibility(scene).min()) == 1.0
    assert float(visibility(dataclasses.replace(scene, mask=None)).min()) == 0.0
