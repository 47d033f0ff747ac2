"""Lighting priors: physical meaning of each parameter, determinism, severity ordering."""

import math
from dataclasses import replace

import pytest
import torch

import physlit_aug as pa
from physlit_aug.lighting import (
    ambient_floor,
    auto_expose,
    identity_params,
    lit_lights_only,
    mean_sh_basis,
    meter_grid,
    meter_luminance,
    ratio_scene,
    reference_irradiance,
    relight_visibility,
    relit_lighting,
    rotation_matrix,
    sample_relight_params,
    scale_change,
    severity_level,
)
from physlit_aug.lighting.priors import LAMP_CLEARANCE
from physlit_aug.physics.cached import prepare_relight, relight_prepared
from physlit_aug.physics.color import luminance, srgb_to_linear
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.sh import sh_irradiance, sh_project_directional
from physlit_aug.physics.shading import diffuse_shading
from physlit_aug.scenes.dataset import SyntheticRooms
from physlit_aug.transforms import PhysicsRelight

from ..physics.test_shading import _lighting, _observed, _sphere_scene


def _scene_and_image(batch: int = 1) -> tuple[pa.SceneEstimate, torch.Tensor, pa.Lighting]:
    scene = _sphere_scene(size=24, dtype=torch.float32)
    seen, image = _observed(scene, pa.Lighting(sh=_lighting(dtype=torch.float32).sh))
    if batch > 1:
        seen = pa.SceneEstimate(**{k: v.expand(batch, *v.shape[1:]).clone()
                                   for k, v in seen.tensors().items()})
        image = image.expand(batch, -1, -1, -1).clone()
    return seen, image, pa.fit_lighting(image, seen)


def test_identity_params_leave_the_image_unchanged() -> None:
    scene, image, base = _scene_and_image()
    light = relit_lighting(base, identity_params(1))
    out = pa.relight(image, light, scene=ratio_scene(scene, base))
    assert float((out - image).abs().max()) < 1e-5


def test_sampling_is_deterministic_and_seed_dependent() -> None:
    scene, _, _ = _scene_and_image(batch=4)
    a = sample_relight_params(scene, 3, torch.Generator().manual_seed(1))
    b = sample_relight_params(scene, 3, torch.Generator().manual_seed(1))
    c = sample_relight_params(scene, 3, torch.Generator().manual_seed(2))
    assert a.as_dict() == b.as_dict()
    assert a.as_dict() != c.as_dict()
    assert a.batch_size == 4 and a.select(2).batch_size == 1
    picked = a.select(torch.tensor([3, 0, 3]))  # an index tensor: those samples, in order
    assert picked.batch_size == 3
    assert picked.as_dict() == {k: [v[3], v[0], v[3]] for k, v in a.as_dict().items()}


def test_rotation_moves_a_light_lobe_to_the_rotated_direction() -> None:
    direction = torch.tensor([[1.0, 0.0, 0.0]])
    base = pa.Lighting(sh=sh_project_directional(direction, torch.ones(1, 3)))
    params = identity_params(1)
    params = replace(params, azimuth_deg=torch.tensor([90.0]))
    rotated = relit_lighting(base, params)
    expected_direction = (rotation_matrix(torch.tensor([90.0]), torch.tensor([0.0]))
                          @ direction[0])[0]
    # R_y(90) maps +x to -z: the light now comes from the camera side.
    torch.testing.assert_close(expected_direction, torch.tensor([0.0, 0.0, -1.0]), atol=1e-6,
                               rtol=0)
    expected = sh_project_directional(expected_direction[None], torch.ones(1, 3))
    torch.testing.assert_close(rotated.sh, expected, atol=1e-5, rtol=1e-5)


def test_stops_scale_and_mireds_warm_the_light() -> None:
    base = pa.Lighting(sh=_lighting(dtype=torch.float32).sh)
    params = identity_params(1)
    brighter = relit_lighting(base, replace(params, stops=torch.tensor([1.0])))
    torch.testing.assert_close(brighter.sh, 2 * base.sh)
    warm = relit_lighting(base, replace(params, mired_shift=torch.tensor([100.0])))
    normal = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
    e_base = sh_irradiance(normal, base.sh)[0, :, 0, 0]
    e_warm = sh_irradiance(normal, warm.sh)[0, :, 0, 0]
    # +100 mired from D65 is ~3870 K: redder than blue relative to the original light
    assert float(e_warm[0] / e_warm[2]) > 1.3 * float(e_base[0] / e_base[2])
    # Past the blue end of the Planckian locus (a negative temperature) the light is the
    # locus' end, not bluer: a shift of -500 mired gives what -(NEUTRAL_MIRED - MIN_MIRED) does.
    from physlit_aug.lighting.parameters import MIN_MIRED, NEUTRAL_MIRED

    end = relit_lighting(base, replace(params, mired_shift=torch.tensor(
        [MIN_MIRED - NEUTRAL_MIRED])))
    beyond = relit_lighting(base, replace(params, mired_shift=torch.tensor([-500.0])))
    torch.testing.assert_close(beyond.sh, end.sh)
    assert bool(torch.isfinite(beyond.sh).all())


def test_lamp_sits_in_front_of_a_visible_surface_and_shadows_are_bounded() -> None:
    scene, _, _ = _scene_and_image(batch=8)
    params = sample_relight_params(scene, 5, torch.Generator().manual_seed(0))
    assert bool((params.lamp_position[:, 2] > 0).all())
    assert bool((params.lamp_position[:, 2] < scene.depth.flatten(1).max(dim=1).values).all())
    torch.testing.assert_close(params.sun_direction.norm(dim=-1), torch.ones(8))
    assert bool((params.sun_direction[:, 1] < 0).all())  # the sun is above the horizon
    visibility = relight_visibility(scene, params)
    assert visibility.shape == (8, 2, *scene.size)
    assert float(visibility.min()) >= 0.0 and float(visibility.max()) <= 1.0


def test_higher_severity_changes_the_image_more() -> None:
    scene, image, base = _scene_and_image(batch=32)
    prepared = prepare_relight(srgb_to_linear(image), ratio_scene(scene, base))
    change = []
    for severity in (1, 3, 5):
        params = sample_relight_params(scene, severity, torch.Generator().manual_seed(severity))
        light = relit_lighting(base, params)
        out = relight_prepared(prepared, light, relight_visibility(scene, params))
        change.append(float((out - srgb_to_linear(image)).abs().mean()))
    assert change[0] < change[1] < change[2]
    assert change[0] > 0.002


@pytest.mark.parametrize("bad", [0, 6, 2.5, True, "3"])
def test_bad_severity_is_named(bad: object) -> None:
    with pytest.raises(ValueError, match="severity must be an integer in 1..5"):
        severity_level(bad)  # type: ignore[arg-type]


def test_p_zero_applies_nothing_and_bad_p_is_refused() -> None:
    scene, _, _ = _scene_and_image(batch=4)
    params = sample_relight_params(scene, 3, torch.Generator().manual_seed(0), p=0.0)
    assert not bool(params.applied.any())
    with pytest.raises(ValueError, match="p must be in"):
        sample_relight_params(scene, 3, torch.Generator(), p=1.5)
    assert math.isclose(float(params.shadow_strength[0]), severity_level(3).shadow_strength,
                        rel_tol=1e-6)


def test_ambient_floor_lights_every_orientation_and_is_rotation_proof() -> None:
    from physlit_aug.lighting import ambient_floor, mean_sh_basis
    from physlit_aug.lighting.application import _mean_shading, _min_shading

    scene, _, _ = _scene_and_image()
    # a strongly one-sided environment: a directional lobe rings negative on the far side
    sh = sh_project_directional(torch.tensor([[0.0, -1.0, 0.0]]), torch.full((1, 3), 3.0))
    base = pa.Lighting(sh=sh)
    mean_basis = mean_sh_basis(scene)
    assert float(_min_shading(base.sh)[0]) < 0.0
    floored = ambient_floor(base, mean_basis, fraction=0.1)
    mean = float(_mean_shading(floored.sh, mean_basis).mean())
    assert float(_min_shading(floored.sh)[0]) >= 0.1 * mean * 0.98
    torch.testing.assert_close(ambient_floor(floored, mean_basis).sh, floored.sh)
    params = replace(identity_params(1), azimuth_deg=torch.tensor([120.0]),
                     elevation_deg=torch.tensor([35.0]))
    rotated = relit_lighting(floored, params)
    torch.testing.assert_close(_min_shading(rotated.sh), _min_shading(floored.sh), atol=2e-2,
                               rtol=2e-2)


def test_params_dict_round_trip() -> None:
    scene, _, _ = _scene_and_image(batch=3)
    params = sample_relight_params(scene, 4, torch.Generator().manual_seed(3))
    from physlit_aug.lighting import RelightParams

    again = RelightParams.from_dict(params.as_dict())
    assert again.as_dict() == params.as_dict()
    assert again.lamp_on.dtype == torch.bool
    with pytest.raises(ValueError, match="expected keys"):
        RelightParams.from_dict({"stops": [1.0]})


def test_fast_fit_and_metering_equal_the_reference_and_strips_equal_the_whole() -> None:
    from physlit_aug.lighting import mean_sh_basis
    from physlit_aug.physics.fitting import (
        ALBEDO_FIT_FLOOR,
        FIT_SMOOTHNESS,
        fit_linear_lighting,
        sh_basis_maps,
    )
    from physlit_aug.physics.sh import sh_basis, sh_fit

    seen, image = _observed(_sphere_scene(size=24, dtype=torch.float64),
                            _lighting(dtype=torch.float64))
    seen = replace(seen, mask=torch.rand(1, 1, 24, 24, generator=torch.Generator()
                                         .manual_seed(0)) > 0.2)
    basis = sh_basis_maps(seen.normals)
    reference_basis = sh_basis(seen.normals.flatten(2).transpose(1, 2)).transpose(1, 2)
    torch.testing.assert_close(basis, reference_basis, atol=1e-12, rtol=0)
    linear = srgb_to_linear(image)
    valid = (seen.albedo > ALBEDO_FIT_FLOOR).all(dim=1, keepdim=True) & seen.mask
    reference = sh_fit(seen.normals, linear / seen.albedo.clamp_min(ALBEDO_FIT_FLOOR), mask=valid,
                       smoothness=FIT_SMOOTHNESS)
    fitted = fit_linear_lighting(linear, seen)
    torch.testing.assert_close(fitted.sh, reference, atol=1e-9, rtol=0)
    strips = fit_linear_lighting(image, seen, max_pixels=5 * 24, srgb=True)  # 5 rows a strip
    torch.testing.assert_close(strips.sh, reference, atol=1e-9, rtol=0)
    weights = seen.mask.flatten(2).double()
    expected_mean = (reference_basis * weights).sum(dim=2) / weights.sum(dim=2)
    torch.testing.assert_close(mean_sh_basis(seen), expected_mean, atol=1e-12, rtol=0)
    torch.testing.assert_close(mean_sh_basis(seen, max_pixels=7 * 24), expected_mean,
                               atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="basis or max_pixels"):
        mean_sh_basis(seen, basis=basis, max_pixels=100)


def test_ratio_scene_from_the_basis_equals_the_render() -> None:
    from physlit_aug.physics.fitting import sh_basis_maps
    from physlit_aug.physics.shading import diffuse_shading

    scene = _sphere_scene(size=16, dtype=torch.float64)
    base = pa.Lighting(sh=_lighting(dtype=torch.float64).sh)
    fast = ratio_scene(scene, base, basis=sh_basis_maps(scene.normals))
    torch.testing.assert_close(fast.shading, diffuse_shading(scene.normals, base), atol=1e-12,
                               rtol=0)
    assert fast.depth is scene.depth and fast.albedo is scene.albedo


def test_visibility_traces_only_the_lights_that_are_on() -> None:
    from physlit_aug.lighting import shadow_geometry

    scene, _, _ = _scene_and_image(batch=3)
    params = sample_relight_params(scene, 5, torch.Generator().manual_seed(1))
    params = replace(params, lamp_on=torch.tensor([True, False, True]),
                     sun_on=torch.tensor([False, True, True]),
                     shadow_strength=torch.tensor([1.0, 0.6, 0.8]))
    visibility = relight_visibility(scene, params, geometry=shadow_geometry(scene))
    torch.testing.assert_close(visibility, relight_visibility(scene, params), atol=0, rtol=0)
    assert bool((visibility[0, 1] == 1).all()) and bool((visibility[1, 0] == 1).all())
    # Each traced map equals the one traced for that image alone.
    for index in range(3):
        alone = relight_visibility(scene.select(index), params.select(index))
        torch.testing.assert_close(visibility[index : index + 1], alone, atol=0, rtol=0)
    assert float(visibility.min()) < 1.0  # something is shadowed at severity 5 strength
    # Only the channels asked for, in the order asked (what the transform shades with).
    for lights in ([1], [0], [1, 0]):
        torch.testing.assert_close(relight_visibility(scene, params, lights=lights),
                                   visibility[:, lights], atol=0, rtol=0)
    both_on = replace(params, lamp_on=torch.ones(3, dtype=torch.bool),
                      sun_on=torch.ones(3, dtype=torch.bool))
    every = relight_visibility(scene, both_on)  # every pair traced: no 1s filled in
    for index in range(3):
        torch.testing.assert_close(every[index : index + 1],
                                   relight_visibility(scene.select(index), both_on.select(index)),
                                   atol=0, rtol=0)
    torch.testing.assert_close(every[2], visibility[2], atol=0, rtol=0)


def test_white_balanced_colours_equal_kelvin_to_rgb() -> None:
    from physlit_aug.lighting.priors import NEUTRAL_KELVIN, white_balanced_rgb
    from physlit_aug.physics.color import kelvin_to_rgb

    kelvin = torch.linspace(1500.0, 15000.0, 40, dtype=torch.float64)
    torch.testing.assert_close(white_balanced_rgb(kelvin),
                               kelvin_to_rgb(kelvin, white_balance_k=NEUTRAL_KELVIN),
                               atol=1e-12, rtol=0)


def test_scale_change_spans_identity_to_the_full_change() -> None:
    scene, image, base = _scene_and_image(batch=4)
    prepared = prepare_relight(srgb_to_linear(image), ratio_scene(scene, base))
    params = sample_relight_params(scene, 5, torch.Generator().manual_seed(3))
    params = replace(params, lamp_on=torch.ones(4, dtype=torch.bool))

    def relit(p: object) -> torch.Tensor:
        return relight_prepared(prepared, relit_lighting(base, p), relight_visibility(scene, p))

    # 0: nothing changes; 1: the draw itself; per-sample strengths pick per sample.
    torch.testing.assert_close(relit(scale_change(params, 0.0)), srgb_to_linear(image),
                               atol=1e-5, rtol=0)
    assert scale_change(params, 1.0).as_dict() == params.as_dict()
    mixed = relit(scale_change(params, torch.tensor([0.0, 1.0, 0.0, 1.0])))
    torch.testing.assert_close(mixed[1::2], relit(params)[1::2])
    half = scale_change(params, 0.5)
    torch.testing.assert_close(half.stops, 0.5 * params.stops)
    torch.testing.assert_close(half.lamp_intensity, 0.5 * params.lamp_intensity)
    torch.testing.assert_close(half.lamp_position, params.lamp_position)
    # The change grows with the strength.
    sizes = [float((relit(scale_change(params, s)) - srgb_to_linear(image)).abs().mean())
             for s in (0.25, 0.5, 1.0)]
    assert sizes[0] < sizes[1] < sizes[2]


def test_scale_change_refuses_what_it_cannot_scale() -> None:
    params = identity_params(2)
    with pytest.raises(ValueError, match=r"strength must be a float or have shape \(2,\)"):
        scale_change(params, torch.ones(3))
    with pytest.raises(ValueError, match="NaN or Inf"):
        scale_change(params, float("nan"))
    with pytest.raises(ValueError, match="absolute environment"):
        scale_change(replace(params, environment=torch.zeros(2, 9, 3)), 0.5)


@pytest.mark.parametrize("field, value, message", [
    ("stops", float("nan"), r"RelightParams.stops contains 1 NaN/Inf"),
    ("environment", float("inf"), r"RelightParams.environment contains 1 NaN/Inf"),
    ("lamp_intensity", -1.0, r"RelightParams.lamp_intensity must be >= 0"),
    ("sun_direction", 2.0, r"RelightParams.sun_direction must be unit vectors"),
    ("shadow_strength", 1.5, r"RelightParams.shadow_strength must be <= 1"),
])
def test_bad_params_are_refused_by_name_before_any_lighting_is_built(
        field: str, value: float, message: str) -> None:
    scene, image, _ = _scene_and_image(batch=2)
    params = replace(identity_params(2), environment=torch.zeros(2, 9, 3),
                     sun_direction=torch.tensor([[0.0, 0.0, -1.0]] * 2))
    params.check()  # the good draw passes
    bad = getattr(params, field).clone()
    bad.view(-1)[1] = value
    params = replace(params, **{field: bad})
    with pytest.raises(ValueError, match=message):
        params.check()
    with pytest.raises(ValueError, match=message):
        relit_lighting(pa.Lighting(sh=torch.zeros(2, 9, 3)), params)
    with pytest.raises(ValueError, match=message):  # a replay through the transform
        PhysicsRelight(seed=0)(image, params=params, scene=scene)


def _rooms(n: int = 12, size: int = 48) -> tuple[pa.SceneEstimate, torch.Tensor]:
    items = [SyntheticRooms(n, size=size, seed_offset=4321)[i] for i in range(n)]
    scene = pa.SceneEstimate(**{k: torch.stack([it[k] for it in items])
                                for k in ("depth", "normals", "albedo", "shading", "K")})
    return scene, torch.stack([it["image"] for it in items])


def test_auto_exposure_keeps_the_mean_luminance_at_the_exposure_change() -> None:
    scene, image = _rooms(size=96)  # metered on every second pixel
    params = sample_relight_params(scene, 5, torch.Generator().manual_seed(0))
    params = replace(params, lamp_on=torch.arange(12) % 2 == 0, sun_on=torch.arange(12) % 3 == 0)
    base = ambient_floor(pa.fit_lighting(image, scene), mean_sh_basis(scene))
    mean_basis = mean_sh_basis(scene)
    lighting = auto_expose(relit_lighting(base, params, mean_basis), base, params,
                           meter_grid(scene, image, base, srgb=True))
    # The full-resolution diffuse renders of both lightings (unshadowed) with the reflectance
    # the relit image is formed with; the meter's grid is coarser.
    albedo = prepare_relight(srgb_to_linear(image), ratio_scene(scene, base)).effective_albedo
    albedo = albedo.view_as(scene.normals)
    points = depth_to_points(scene.depth, scene.K)
    before = luminance(albedo * diffuse_shading(scene.normals, base, points), dim=1)
    after = luminance(albedo * diffuse_shading(scene.normals, lighting, points), dim=1)
    ratio = after.mean((1, 2, 3)) / before.mean((1, 2, 3))
    # The meter's stride-2 subsample of textured rooms: within 4% (0.06 stops; 12 rooms, the
    # largest 3.1%).
    torch.testing.assert_close(ratio, torch.exp2(params.stops), rtol=0.04, atol=0)


def test_added_lamps_and_suns_do_not_brighten_the_image_beyond_the_stops() -> None:
    # Measured on ground-truth rooms: without auto-exposure a severity-5 lamp or sun made the
    # image +0.6 stops brighter on average than its exposure change said.
    scene, image = _rooms()
    t = PhysicsRelight(severity=5, seed=1)
    t(image, scene=scene)
    params = replace(t.last_params, stops=torch.zeros(12), lamp_on=torch.ones(12, dtype=torch.bool))
    out = t(image, scene=scene, params=params)
    ratio = torch.log2(luminance(srgb_to_linear(out), dim=1).mean((1, 2, 3))
                       / luminance(srgb_to_linear(image), dim=1).mean((1, 2, 3)))
    assert abs(float(ratio.mean())) < 0.2, ratio


def test_lamps_keep_their_distance_from_every_surface() -> None:
    scene, _ = _rooms(n=16)
    params = sample_relight_params(scene, 5, torch.Generator().manual_seed(2))
    points = depth_to_points(scene.depth, scene.K).flatten(2)
    distance = (points - params.lamp_position[:, :, None]).norm(dim=1)
    nearest, median = distance.amin(dim=1), distance.median(dim=1).values
    assert bool((nearest >= 0.9 * LAMP_CLEARANCE * median).all()), nearest / median


def test_clear_lamp_keeps_a_clear_lamp_and_pulls_one_at_a_wall() -> None:
    # A wall z = 4 (a 21 x 21 patch of points): a lamp at z = 2 is clear; one at z = 3.99 is
    # pulled toward the camera to the first factor of LAMP_PULL that clears it. Both alone
    # (the first-candidate shortcut) and in one batch (every candidate measured).
    from physlit_aug.lighting.parameters import LAMP_PULL
    from physlit_aug.lighting.sampling import _clear_lamp

    u, v = torch.meshgrid(torch.linspace(-2, 2, 21), torch.linspace(-2, 2, 21), indexing="ij")
    wall = torch.stack([u, v, torch.full_like(u, 4.0)]).flatten(1)[None]  # (1,3,P)
    clear_lamp, near_wall = torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[0.0, 0.0, 3.99]])

    def expected(lamp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for factor in LAMP_PULL:
            distance = (wall[0] - factor * lamp[0, :, None]).norm(dim=0)
            if float(distance.min()) >= LAMP_CLEARANCE * float(distance.median()):
                break
        return factor * lamp[0], distance.median()

    for lamp in (clear_lamp, near_wall):
        position, median = _clear_lamp(lamp, wall)
        want_position, want_median = expected(lamp)
        torch.testing.assert_close(position[0], want_position)
        torch.testing.assert_close(median[0], want_median)
    assert float(_clear_lamp(near_wall, wall)[0][0, 2]) < 3.99  # it was pulled
    both, _ = _clear_lamp(torch.cat([clear_lamp, near_wall]), wall.expand(2, -1, -1))
    torch.testing.assert_close(both, torch.cat([_clear_lamp(clear_lamp, wall)[0],
                                                _clear_lamp(near_wall, wall)[0]]))


def test_lights_off_in_the_whole_batch_are_dropped_without_changing_a_pixel() -> None:
    scene, image = _rooms(size=48)
    base = ambient_floor(pa.fit_lighting(image, scene), mean_sh_basis(scene))
    prepared = prepare_relight(srgb_to_linear(image), ratio_scene(scene, base))
    params = sample_relight_params(scene, 5, torch.Generator().manual_seed(3))
    for lamp, sun, channels in ((True, False, [0]), (False, True, [1]), (False, False, []),
                                (True, True, [0, 1])):
        draw = replace(params, lamp_on=torch.full((12,), lamp), sun_on=torch.full((12,), sun))
        full = relit_lighting(base, draw)
        visibility = relight_visibility(scene, draw)
        kept, lit = lit_lights_only(full, draw)
        assert lit == channels
        assert kept.num_point_lights == int(lamp) and kept.num_directional_lights == int(sun)
        expected = relight_prepared(prepared, full, visibility)
        got = relight_prepared(prepared, kept, visibility[:, lit] if lit else None)
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-7)


def test_auto_exposure_with_the_base_luminance_given_equals_it_computed() -> None:
    scene, image = _rooms(size=48)
    base = ambient_floor(pa.fit_lighting(image, scene), mean_sh_basis(scene))
    params = sample_relight_params(scene, 4, torch.Generator().manual_seed(0))
    grid = meter_grid(scene, image, base, srgb=True)
    lighting = relit_lighting(base, params, mean_sh_basis(scene))
    computed = auto_expose(lighting, base, params, grid)
    given = auto_expose(lighting, base, params, grid, base_luminance=meter_luminance(base, grid))
    assert torch.equal(computed.sh, given.sh)
    # A wrong reference is used, not ignored: twice the base luminance, twice the gain.
    doubled = auto_expose(lighting, base, params, grid,
                          base_luminance=2.0 * meter_luminance(base, grid))
    torch.testing.assert_close(doubled.sh, 2.0 * computed.sh)


def test_a_draw_takes_a_fixed_count_of_numbers_from_the_generator() -> None:
    # Replays and the variants of RelitDataset rely on the generator advancing by exactly
    # _DRAWS numbers per sample, whatever the scene.
    from physlit_aug.lighting.sampling import _DRAWS

    scene, _ = _rooms(size=32)
    generator = torch.Generator().manual_seed(5)
    sample_relight_params(scene, 3, generator, reference=reference_irradiance(scene))
    reference = torch.Generator().manual_seed(5)
    torch.rand(_DRAWS, scene.batch_size, generator=reference)
    assert torch.equal(torch.rand(4, generator=generator), torch.rand(4, generator=reference))


def test_cached_constants_first_built_under_inference_mode_still_allow_autograd() -> None:
    # The trainer differentiates through ambient_floor and the white balance; a constant cached
    # as an inference tensor (first use inside torch.inference_mode) would break its backward.
    from physlit_aug.lighting import parameters
    from physlit_aug.lighting.parameters import white_balanced_rgb

    parameters._constant.cache_clear()
    sh = torch.randn(2, 9, 3, generator=torch.Generator().manual_seed(0))
    basis = torch.rand(2, 9)
    with torch.inference_mode():
        ambient_floor(pa.Lighting(sh=sh), basis)
        white_balanced_rgb(torch.tensor([3000.0]))
    sh = sh.clone().requires_grad_(True)
    kelvin = torch.tensor([3000.0], requires_grad=True)
    (ambient_floor(pa.Lighting(sh=sh), basis).sh.sum()
     + white_balanced_rgb(kelvin).sum()).backward()
    assert sh.grad is not None and kelvin.grad is not None


def test_the_default_fit_explains_a_room_without_ringing_into_unseen_orientations() -> None:
    # Rooms under an SH environment alone (overcast): the true lighting is known. A view shows a
    # few orientations (walls, floor, ceiling, furniture); without the smoothness prior the fit
    # rings into the unseen ones, the ambient floor then fills the view with uniform light, and a
    # rotation brings the ringing into view.
    from physlit_aug.lighting.priors import rotation_matrix
    from physlit_aug.physics.sh import sh_rotate
    from physlit_aug.relighting import FIT_SMOOTHNESS
    from physlit_aug.scenes import lighting_preset, render_room, sample_rooms

    rooms = sample_rooms(list(range(4_100_000, 4_100_006)), size=48)
    render = render_room(rooms, lighting_preset(rooms, "overcast",
                                                torch.Generator().manual_seed(0))[0])
    scene = render.image_scene
    truth = render.exposed_lighting().sh
    rotation = rotation_matrix(torch.full((6,), 60.0), torch.full((6,), 15.0))

    def error(sh: torch.Tensor, reference: torch.Tensor) -> float:
        fitted = diffuse_shading(scene.normals, pa.Lighting(sh=sh))
        true = diffuse_shading(scene.normals, pa.Lighting(sh=reference))
        return float(((fitted - true).abs().mean((1, 2, 3)) / true.mean((1, 2, 3))).mean())

    errors = {}
    for smoothness in (0.0, FIT_SMOOTHNESS):
        fit = pa.fit_lighting(render.image_srgb, scene, smoothness=smoothness)
        floored = ambient_floor(fit, mean_sh_basis(scene)).sh
        errors[smoothness] = (error(floored, truth),
                              error(sh_rotate(floored, rotation), sh_rotate(truth, rotation)))
    (plain_seen, plain_turned), (seen, turned) = errors[0.0], errors[FIT_SMOOTHNESS]
    # measured: seen 0.73 -> 0.16, turned by 60 deg 0.94 -> 0.46
    assert seen < 0.25 and seen < 0.4 * plain_seen
    assert turned < 0.6 * plain_turned


def test_every_severity_scale_draws_its_own_table_and_transforms_carry_theirs() -> None:
    """Version 2's 3 is version 1's 5 (the same draw for the same numbers); a transform or an
    adapter at severity_scale=1 draws version 1's levels; the configuration's default is the
    current version; an unknown version is refused by name."""
    from physlit_aug.config import RelightConfig
    from physlit_aug.latent.editing import BankPhysics
    from physlit_aug.lighting.severity import (
        SEVERITY_SCALE_VERSION,
        SEVERITY_SCALES,
        severity_level,
    )

    assert SEVERITY_SCALES[2][3] == SEVERITY_SCALES[1][5]
    assert SEVERITY_SCALES[2][1] == SEVERITY_SCALES[1][2]
    assert RelightConfig().severity_scale == SEVERITY_SCALE_VERSION
    assert BankPhysics().severity_scale == SEVERITY_SCALE_VERSION
    scene, _, _ = _scene_and_image(batch=4)
    new = sample_relight_params(scene, 3, torch.Generator().manual_seed(5))
    old = sample_relight_params(scene, 5, torch.Generator().manual_seed(5), scale=1)
    torch.testing.assert_close(new.azimuth_deg, old.azimuth_deg)
    torch.testing.assert_close(new.lamp_intensity, old.lamp_intensity)
    transform = PhysicsRelight(severity=5, seed=2, severity_scale=1)
    drawn = transform.make_params(scene, generator=torch.Generator().manual_seed(9))
    expected = sample_relight_params(scene, 5, torch.Generator().manual_seed(9), scale=1)
    torch.testing.assert_close(drawn.azimuth_deg, expected.azimuth_deg)
    torch.testing.assert_close(drawn.mired_shift, expected.mired_shift)
    assert float(drawn.azimuth_deg.abs().max()) <= severity_level(5, scale=1).rotation_deg
    assert "severity_scale=1" in repr(transform)
    from physlit_aug.adapters.albumentations import PhysicsRelight as AlbumentationsRelight
    from physlit_aug.adapters.kornia import PhysicsRelight as KorniaRelight
    from physlit_aug.adapters.torchvision import PhysicsRelight as TorchvisionRelight

    assert AlbumentationsRelight(severity_scale=1).config.severity_scale == 1
    assert KorniaRelight(severity_scale=1).flags["severity_scale"] == 1
    assert TorchvisionRelight(severity_scale=1).relight.severity_scale == 1
    with pytest.raises(ValueError, match="severity_scale must be one of"):
        severity_level(3, scale=7)
    with pytest.raises(Exception, match="severity_scale must be one of"):
        PhysicsRelight(severity_scale=0)
