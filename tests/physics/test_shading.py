"""Shading against closed forms: Lambert's cosine law, the inverse-square law, Cook-Torrance."""

import math

import pytest
import torch

import physlit_aug as pa
from physlit_aug.physics import shading
from physlit_aug.physics.color import linear_to_srgb
from physlit_aug.physics.geometry import depth_to_points, intrinsics_from_fov

Y00 = 0.282095


def _sphere_scene(size: int = 24, dtype: torch.dtype = torch.float64,
                  materials: bool = False) -> pa.SceneEstimate:
    """A unit sphere at z=3 in front of a wall at z=5, analytic depth and normals."""
    K = intrinsics_from_fov(60.0, size, size, dtype=dtype)
    v, u = torch.meshgrid(torch.arange(size, dtype=dtype), torch.arange(size, dtype=dtype),
                          indexing="ij")
    rays = torch.stack([(u - K[0, 0, 2]) / K[0, 0, 0], (v - K[0, 1, 2]) / K[0, 1, 1],
                        torch.ones_like(u)])
    center = torch.tensor([0.0, 0.0, 3.0], dtype=dtype)
    # |t r - c|^2 = 1 -> t^2 |r|^2 - 2 t r.c + |c|^2 - 1 = 0
    a = (rays * rays).sum(0)
    b = -2 * (rays * center[:, None, None]).sum(0)
    c = center.dot(center) - 1.0
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = (-b - disc.clamp_min(0).sqrt()) / (2 * a)
    depth = torch.where(hit, t, torch.full_like(t, 5.0))  # rays have z = 1, so t is z-depth
    points = rays * depth
    normals = torch.where(hit, points - center[:, None, None],
                          torch.tensor([0.0, 0.0, -1.0], dtype=dtype)[:, None, None])
    normals = normals / normals.norm(dim=0, keepdim=True)
    gen = torch.Generator().manual_seed(0)
    albedo = 0.2 + 0.7 * torch.rand(1, 3, size, size, generator=gen, dtype=dtype)
    extra = {}
    if materials:
        extra = dict(roughness=torch.full((1, 1, size, size), 0.4, dtype=dtype),
                     f0=torch.full((1, 3, size, size), 0.04, dtype=dtype))
    return pa.SceneEstimate(depth=depth[None, None], normals=normals[None], albedo=albedo,
                            shading=torch.ones(1, 1, size, size, dtype=dtype), K=K, **extra)


def _lighting(dtype: torch.dtype = torch.float64, seed: int = 0) -> pa.Lighting:
    gen = torch.Generator().manual_seed(seed)
    sh = torch.zeros(1, 9, 3, dtype=dtype)
    sh[:, 0] = 0.3 / Y00
    sh[:, 1:4] = 0.1 * torch.randn(1, 3, 3, generator=gen, dtype=dtype)
    lamp = pa.PointLights(position=torch.tensor([[[1.5, -1.5, 1.0]]], dtype=dtype),
                          intensity=torch.tensor([[[4.0, 3.5, 3.0]]], dtype=dtype))
    direction = torch.tensor([[[-0.5, -0.5, -0.7]]], dtype=dtype)
    sun = pa.DirectionalLights(direction=direction / direction.norm(dim=-1, keepdim=True),
                               irradiance=torch.tensor([[[1.0, 1.0, 1.2]]], dtype=dtype))
    return pa.Lighting(sh=sh, point_lights=lamp, directional_lights=sun)


def _facing(n: int = 1) -> torch.Tensor:
    normals = torch.zeros(1, 3, 1, n, dtype=torch.float64)
    normals[:, 2] = -1.0
    return normals


def test_lambert_at_45_degrees() -> None:
    d = torch.tensor([[[math.sin(math.pi / 4), 0.0, -math.cos(math.pi / 4)]]], dtype=torch.float64)
    sun = pa.DirectionalLights(direction=d, irradiance=torch.full((1, 1, 3), math.pi,
                                                                   dtype=torch.float64))
    light = pa.Lighting(sh=torch.zeros(1, 9, 3, dtype=torch.float64), directional_lights=sun)
    s = shading.diffuse_shading(_facing(), light)
    torch.testing.assert_close(s, torch.full_like(s, 1 / math.sqrt(2)))


def test_constant_environment_gives_its_radiance() -> None:
    sh = torch.zeros(1, 9, 3, dtype=torch.float64)
    sh[:, 0] = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64) / Y00
    normals = torch.nn.functional.normalize(torch.randn(1, 3, 4, 4, dtype=torch.float64), dim=1)
    s = shading.diffuse_shading(normals, pa.Lighting(sh=sh))
    expected = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)[None, :, None, None]
    torch.testing.assert_close(s, expected.expand_as(s), atol=1e-5, rtol=1e-5)


def test_point_light_on_a_plane_follows_inverse_square_and_cosine() -> None:
    """A lamp at height h over a plane: E(x) = I h / (h^2 + x^2)^(3/2) (closed form)."""
    h, intensity = 2.0, 5.0
    x = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64)
    points = torch.stack([x, torch.zeros_like(x), torch.full_like(x, 4.0)])[None, :, None, :]
    lamp = pa.PointLights(position=torch.tensor([[[0.0, 0.0, 4.0 - h]]], dtype=torch.float64),
                          intensity=torch.full((1, 1, 3), intensity, dtype=torch.float64))
    light = pa.Lighting(sh=torch.zeros(1, 9, 3, dtype=torch.float64), point_lights=lamp)
    s = shading.diffuse_shading(_facing(13), light, points=points)
    expected = intensity * h / (h * h + x * x) ** 1.5 / math.pi
    torch.testing.assert_close(s[0, 0, 0], expected)


def test_visibility_removes_only_the_discrete_lights() -> None:
    scene = _sphere_scene()
    light = _lighting()
    points = depth_to_points(scene.depth, scene.K)
    dark = torch.zeros(1, 2, *scene.size, dtype=torch.float64)
    only_sh = pa.Lighting(sh=light.sh)
    torch.testing.assert_close(shading.diffuse_shading(scene.normals, light, points, dark),
                               shading.diffuse_shading(scene.normals, only_sh, points))
    half = torch.full_like(dark, 0.5)
    full = shading.diffuse_shading(scene.normals, light, points)
    base = shading.diffuse_shading(scene.normals, only_sh, points)
    torch.testing.assert_close(shading.diffuse_shading(scene.normals, light, points, half),
                               base + 0.5 * (full - base))


def _cook_torrance_reference(n: torch.Tensor, light: torch.Tensor, v: torch.Tensor, rough: float,
                             f0: float) -> float:
    """Scalar Cook-Torrance with GGX, separable Smith-GGX and Schlick, written out by hand."""
    h = (light + v) / (light + v).norm()
    a2 = rough**4
    nh, nl, nv, vh = float(n @ h), float(n @ light), float(n @ v), float(v @ h)
    d = a2 / (math.pi * (nh * nh * (a2 - 1) + 1) ** 2)

    def g1(c: float) -> float:
        return 2 * c / (c + math.sqrt(a2 + (1 - a2) * c * c))

    f = f0 + (1 - f0) * (1 - vh) ** 5
    return d * g1(nl) * g1(nv) * f / (4 * nl * nv)


def test_specular_matches_hand_written_cook_torrance() -> None:
    scene = _sphere_scene(materials=True)
    light = _lighting()
    points = depth_to_points(scene.depth, scene.K)
    assert scene.roughness is not None and scene.f0 is not None
    spec = shading.specular_radiance(scene.normals, points, light, scene.roughness, scene.f0)
    for (row, col) in [(8, 9), (12, 12), (14, 10)]:
        n = scene.normals[0, :, row, col]
        p = points[0, :, row, col]
        v = -p / p.norm()
        expected = 0.0
        lamp_vec = light.point_lights.position[0, 0] - p  # type: ignore[union-attr]
        r2 = float(lamp_vec @ lamp_vec)
        lamp_dir = lamp_vec / math.sqrt(r2)
        if float(n @ lamp_dir) > 0:
            expected += (_cook_torrance_reference(n, lamp_dir, v, 0.4, 0.04) * 4.0 / r2
                         * float(n @ lamp_dir))
        sun_dir = light.directional_lights.direction[0, 0]  # type: ignore[union-attr]
        if float(n @ sun_dir) > 0:
            expected += _cook_torrance_reference(n, sun_dir, v, 0.4, 0.04) * float(n @ sun_dir)
        assert float(spec[0, 0, row, col]) == pytest.approx(expected, rel=1e-3, abs=1e-9)


def test_render_composes_albedo_shading_specular() -> None:
    scene = _sphere_scene(materials=True)
    light = _lighting()
    points = depth_to_points(scene.depth, scene.K)
    assert scene.roughness is not None and scene.f0 is not None
    expected = (scene.albedo * shading.diffuse_shading(scene.normals, light, points)
                + shading.specular_radiance(scene.normals, points, light, scene.roughness,
                                            scene.f0))
    torch.testing.assert_close(pa.render(scene, light), expected)
    diffuse_only = pa.SceneEstimate(depth=scene.depth, normals=scene.normals, albedo=scene.albedo,
                                    shading=scene.shading, K=scene.K)
    torch.testing.assert_close(pa.render(diffuse_only, light),
                               scene.albedo * shading.diffuse_shading(scene.normals, light, points))


def _observed(scene: pa.SceneEstimate, light: pa.Lighting) -> tuple[pa.SceneEstimate, torch.Tensor]:
    """The scene as an estimator would see it under ``light``, and its sRGB image."""
    points = depth_to_points(scene.depth, scene.K)
    s = shading.diffuse_shading(scene.normals, light, points)
    spec = None
    if scene.roughness is not None and scene.f0 is not None:
        spec = shading.specular_radiance(scene.normals, points, light, scene.roughness, scene.f0)
    seen = pa.SceneEstimate(depth=scene.depth, normals=scene.normals, albedo=scene.albedo,
                            shading=s, K=scene.K, specular=spec, roughness=scene.roughness,
                            f0=scene.f0)
    image = linear_to_srgb(pa.render(scene, light))
    assert float(image.max()) < 1.0  # nothing clipped: the ratio form is then exact
    return seen, image


@pytest.mark.parametrize("materials", [False, True])
def test_ratio_relight_equals_rendering_under_the_new_light(materials: bool) -> None:
    scene = _sphere_scene(materials=materials)
    old, new = _lighting(seed=0), _lighting(seed=1)
    new = pa.Lighting(sh=new.sh * 0.7, point_lights=pa.PointLights(
        position=torch.tensor([[[-1.0, -1.0, 1.5]]], dtype=torch.float64),
        intensity=torch.tensor([[[3.0, 3.0, 2.0]]], dtype=torch.float64)))
    seen, image = _observed(scene, old)
    relit = pa.relight(image, new, scene=seen)
    expected = linear_to_srgb(pa.render(scene, new).clamp(0, 1))
    torch.testing.assert_close(relit, expected, atol=1e-6, rtol=1e-6)


def test_relight_under_the_same_light_is_identity_for_uint8() -> None:
    scene = _sphere_scene(dtype=torch.float32)
    light = _lighting(dtype=torch.float32)
    seen, image = _observed(scene, light)
    image_u8 = (image[0] * 255).round().to(torch.uint8)
    out = pa.relight(image_u8, light, scene=seen)
    assert out.dtype == torch.uint8 and out.shape == image_u8.shape
    assert int((out.int() - image_u8.int()).abs().max()) <= 1


def test_fit_lighting_recovers_the_environment() -> None:
    scene = _sphere_scene(size=32)
    light = _lighting()
    env_only = pa.Lighting(sh=light.sh)
    image = linear_to_srgb(pa.render(scene, env_only))
    fitted = pa.fit_lighting(image, scene, ridge=1e-8, smoothness=0.0)
    reproduced = pa.render(scene, fitted)
    torch.testing.assert_close(reproduced, pa.render(scene, env_only), atol=1e-4, rtol=1e-3)


def test_relight_rejects_bad_input_with_named_errors() -> None:
    scene = _sphere_scene(dtype=torch.float32)
    light = _lighting(dtype=torch.float32)
    image = torch.rand(1, 3, *scene.size)
    with pytest.raises(ValueError, match="3 channels"):
        pa.relight(torch.rand(1, 4, *scene.size), light, scene=scene)
    with pytest.raises(ValueError, match=r"image item 0: values must lie in \[0, 1\]"):
        pa.relight(image * 3, light, scene=scene)
    with pytest.raises(ValueError, match="NaN"):
        pa.relight(torch.full_like(image, float("nan")), light, scene=scene)
    with pytest.raises(ValueError, match="scene has batch size 1, image has 2"):
        pa.relight(torch.rand(2, 3, *scene.size), light, scene=scene)
    with pytest.raises(ValueError, match="scene has size"):
        pa.relight(torch.rand(1, 3, 8, 8), light, scene=scene)
    with pytest.raises(TypeError, match="uint8, uint16 or floating point"):
        pa.relight(image.to(torch.int32), light, scene=scene)
    with pytest.raises(TypeError, match="lighting must be"):
        pa.relight(image, light.sh, scene=scene)  # type: ignore[arg-type]
    three = pa.Lighting(sh=light.sh.expand(3, -1, -1))
    with pytest.raises(ValueError, match="lighting has batch size 3"):
        pa.relight(image, three, scene=scene)
    with pytest.raises(ValueError, match="visibility"):
        pa.relight(image, light, scene=scene, visibility=torch.ones(1, 5, *scene.size))


def test_relight_without_scene_estimates_it(monkeypatch: pytest.MonkeyPatch) -> None:
    from physlit_aug.estimators import api
    from physlit_aug.estimators.base import DepthPrediction, register_depth_estimator

    class Wall:
        identity = "wall"

        def __call__(self, image: torch.Tensor) -> DepthPrediction:
            return DepthPrediction(depth=torch.full_like(image[:, :1], 3.0))

    register_depth_estimator("wall_shading_test", Wall)
    monkeypatch.setattr(api, "DEFAULT_DEPTH_ESTIMATOR", "wall_shading_test")
    image = torch.rand(1, 3, 24, 24, generator=torch.Generator().manual_seed(0))
    out = pa.relight(image, pa.Lighting(sh=_lighting(dtype=torch.float32).sh))
    assert out.shape == image.shape and bool(torch.isfinite(out).all())


def test_shared_lighting_applies_to_every_image_in_the_batch() -> None:
    one = _sphere_scene(dtype=torch.float32)
    scene = pa.SceneEstimate(**{k: torch.cat([v, v]) for k, v in one.tensors().items()})
    light = _lighting(dtype=torch.float32)
    out = pa.relight(torch.full((2, 3, *one.size), 0.5), light, scene=scene)
    torch.testing.assert_close(out[0], out[1])


def test_diffuse_shading_gradcheck() -> None:
    normals = torch.nn.functional.normalize(torch.randn(1, 3, 2, 2, dtype=torch.float64), dim=1)
    normals[:, 2] = -normals[:, 2].abs()
    points = torch.randn(1, 3, 2, 2, dtype=torch.float64) + torch.tensor([0, 0, 4.0])[:, None, None]
    sh = torch.randn(1, 9, 3, dtype=torch.float64, requires_grad=True)
    position = torch.tensor([[[0.3, -2.0, 1.0]]], dtype=torch.float64, requires_grad=True)
    normals.requires_grad_(True)

    def fn(n: torch.Tensor, s: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        lamp = pa.PointLights(position=pos, intensity=torch.ones(1, 1, 3, dtype=torch.float64))
        return shading.diffuse_shading(n, pa.Lighting(sh=s, point_lights=lamp), points)

    assert torch.autograd.gradcheck(fn, (normals, sh, position))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_relight_runs_on_cuda() -> None:
    scene = _sphere_scene(dtype=torch.float32).to(device="cuda")
    light = _lighting(dtype=torch.float32)
    image = torch.rand(1, 3, *scene.size, device="cuda")
    out = pa.relight(image, light, scene=scene)
    assert out.device.type == "cuda" and out.shape == image.shape


def test_clipped_pixels_are_relit_from_at_least_their_reconstruction() -> None:
    scene = _sphere_scene(size=12)
    light = pa.Lighting(sh=_lighting().sh)
    seen, image = _observed(scene, light)
    from physlit_aug.physics.color import srgb_to_linear

    original = srgb_to_linear(image)
    linear = original.clone()
    k = 2.0 / float((seen.albedo * seen.shading)[..., 3, 4].min())
    # The estimate says this pixel is k times brighter than recorded (> 1): the camera clipped it.
    bright = pa.SceneEstimate(**{**seen.tensors(), "shading": seen.shading * k})
    linear[..., 3, 4] = 1.0
    out = shading.relight_linear(linear, bright, pa.Lighting(sh=2 * k * light.sh))
    # relit from max(I, A kS) = A kS: the exact answer A S' = 2 k A S
    torch.testing.assert_close(out[..., 3, 4], 2 * k * (seen.albedo * seen.shading)[..., 3, 4])
    # every other pixel is relit exactly as if nothing had been clipped
    reference = shading.relight_linear(original, bright, pa.Lighting(sh=2 * k * light.sh))
    keep = torch.ones(12, 12, dtype=torch.bool)
    keep[3, 4] = False
    torch.testing.assert_close(out[..., keep], reference[..., keep])
