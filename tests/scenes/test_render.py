"""Renders: buffer composition, exact relit ground truth, determinism, materials, exposure."""

import math

import pytest
import torch

from physlit_aug.physics import shading
from physlit_aug.physics.color import linear_to_srgb
from physlit_aug.physics.lights import Lighting, PointLights
from physlit_aug.scenes.layout import (
    FIRST_BOX,
    FLOOR,
    SLOT,
    WALL_X0,
    WALL_X1,
    WALL_Z0,
    WALL_Z1,
    WINDOW,
    box_room,
    sample_rooms,
)
from physlit_aug.scenes.lighting import lighting_preset, sample_room_lighting, scale_lighting
from physlit_aug.scenes.render import auto_exposure, render_room


@pytest.fixture(scope="module")
def rooms():
    return sample_rooms([0, 1, 2, 3], size=(40, 48))


@pytest.fixture(scope="module")
def render(rooms):
    return render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(0)))


def test_radiance_is_albedo_times_shading_plus_specular(render) -> None:
    composed = render.albedo * render.shading + render.specular
    assert torch.allclose(render.radiance, composed, atol=1e-4, rtol=0)
    assert float(render.specular.max()) > 0  # glossy surfaces do reflect the lights


def test_physics_render_of_the_scene_reproduces_the_radiance(render) -> None:
    again = shading.render(render.scene, render.lighting, render.visibility)
    assert torch.allclose(again, render.radiance, atol=1e-4, rtol=1e-4)


def test_image_is_exposed_and_encoded_radiance(render) -> None:
    expected = linear_to_srgb((render.exposure[:, None, None, None] * render.radiance)
                              .clamp(0, 1))
    assert torch.equal(render.image_srgb, expected)
    assert bool(((render.image_srgb >= 0) & (render.image_srgb <= 1)).all())


def test_relit_render_shares_geometry_and_materials_exactly(rooms, render) -> None:
    other, _ = lighting_preset(rooms, "sun 30deg", torch.Generator().manual_seed(9))
    relit = render_room(rooms, other)  # traced again from scratch
    for name in ("depth", "normals", "albedo", "roughness", "f0", "object_id", "mask", "K"):
        assert torch.equal(getattr(relit, name), getattr(render, name)), name
    assert not torch.allclose(relit.shading, render.shading)
    # Reusing the geometry gives the same relit render.
    reused = render_room(rooms, other, geometry=render.geometry)
    assert torch.equal(reused.radiance, relit.radiance)


def test_same_exposure_when_asked(rooms, render) -> None:
    other, _ = lighting_preset(rooms, "all lamps", torch.Generator().manual_seed(2))
    relit = render_room(rooms, other, exposure=render.exposure)
    assert torch.equal(relit.exposure, render.exposure)


def test_physics_relight_with_ground_truth_matches_the_exact_relit_render(rooms, render) -> None:
    other, _ = lighting_preset(rooms, "ceiling lamp", torch.Generator().manual_seed(4))
    exact = render_room(rooms, other, geometry=render.geometry)
    relit = shading.relight(render.image_srgb, scale_lighting(exact.lighting, exact.exposure),
                            render.image_scene, visibility=exact.visibility)
    # With the true albedo both branches of the ratio form are exact, wherever the images did
    # not clip.
    unclipped = ((render.exposure[:, None, None, None] * render.radiance) < 0.98).all(1)
    unclipped &= ((exact.exposure[:, None, None, None] * exact.radiance) < 0.98).all(1)
    error = (relit - exact.image_srgb).abs().amax(1)[unclipped]
    assert float(unclipped.float().mean()) > 0.8
    assert float(error.max()) < 2e-3


def test_rooms_are_a_deterministic_function_of_the_seed() -> None:
    a = sample_rooms([7, 8], size=(24, 24))
    b = sample_rooms([7, 8], size=(24, 24))
    c = sample_rooms([9], size=(24, 24))
    alone = sample_rooms([8], size=(24, 24))
    for name in ("room_size", "box_center", "box_half", "material_color_a", "camera_rotation"):
        assert torch.equal(getattr(a, name), getattr(b, name))
        assert torch.equal(getattr(a, name)[1:], getattr(alone, name))
        assert not torch.equal(getattr(a, name)[:1], getattr(c, name))
    light = sample_room_lighting(a, torch.Generator().manual_seed(5))
    first = render_room(a, light)
    second = render_room(b, sample_room_lighting(b, torch.Generator().manual_seed(5)))
    assert torch.equal(first.image_srgb, second.image_srgb)
    assert torch.equal(first.visibility, second.visibility)
    assert not torch.equal(first.image_srgb[0], first.image_srgb[1])


def test_float64_keeps_its_dtype() -> None:
    rooms = sample_rooms([3], size=(16, 20), dtype=torch.float64)
    out = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(0)))
    for name in ("image_srgb", "radiance", "depth", "normals", "albedo", "shading", "specular"):
        assert getattr(out, name).dtype == torch.float64, name
    assert out.object_id.dtype == torch.long and out.mask.dtype == torch.bool


def test_point_light_shading_matches_the_inverse_square_law_without_shadows() -> None:
    room = box_room((4.0, 2.5, 5.0), (2.0, 1.5, 1.0), pitch_deg=-30.0, size=(24, 24),
                    dtype=torch.float64)
    light_world = torch.tensor([1.0, 2.2, 3.5], dtype=torch.float64)
    position = room.camera_rotation[0] @ (light_world - room.camera_position[0])
    lighting = Lighting(sh=torch.zeros(1, 9, 3, dtype=torch.float64), point_lights=PointLights(
        position=position[None, None], intensity=torch.full((1, 1, 3), 2.0, dtype=torch.float64)))
    out = render_room(room, lighting, shadows=False)
    # World points from the camera-frame points, then Lambert + inverse square by hand.
    points = out.points[0].reshape(3, -1)
    normals = out.normals[0].reshape(3, -1)
    light_cam = position[:, None]
    to_light = light_cam - points
    r2 = (to_light * to_light).sum(0)
    cosine = ((normals * to_light).sum(0) / r2.sqrt()).clamp_min(0)
    expected = 2.0 * cosine / (math.pi * r2)
    assert torch.allclose(out.shading[0, 0].reshape(-1), expected, rtol=1e-9, atol=1e-12)
    # The albedo of the plain test room is exactly its grey.
    assert torch.allclose(out.albedo, torch.full_like(out.albedo, 0.5))


def test_auto_exposure_rule() -> None:
    flat = torch.full((1, 3, 8, 8), 0.2)
    assert math.isclose(float(auto_exposure(flat)[0]), 0.3 / 0.2, rel_tol=1e-4)
    # A few very bright pixels cap the exposure so that at most 1% of the pixels clip.
    spiky = flat.clone()
    spiky[..., :2, :] = 50.0  # 25% of the pixels
    assert math.isclose(float(auto_exposure(spiky)[0]), 1 / 50.0, rel_tol=1e-4)


def test_textures_put_albedo_edges_where_geometry_is_flat() -> None:
    rooms = sample_rooms(list(range(12)), size=(64, 64))
    render = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(0)),
                         shadows=False)
    ids = render.object_id[:, 0]
    textured = 0
    for face in (FLOOR, WALL_X0, WALL_X1, WALL_Z0, WALL_Z1):
        flat = ids == face
        for b in range(rooms.batch_size):
            values = render.albedo[b][:, flat[b]]
            normals = render.normals[b][:, flat[b]]
            if values.shape[1] < 200:
                continue
            # One plane: one normal, but the albedo varies (planks, stripes, tiles, mottling).
            assert float(normals.std(dim=1).max()) < 1e-5
            textured += int(float(values.std(dim=1).max()) > 0.01)
    assert textured > 20
    # Some surfaces are glossy (varnished floors, lacquer, ceramic) and some are rough.
    assert float(render.roughness.min()) < 0.3 and float(render.roughness.max()) > 0.8
    assert bool((render.albedo >= 0).all() and (render.albedo <= 1).all())
    assert bool((render.f0 >= 0).all() and (render.f0 <= 1).all())


def test_rooms_contain_the_bedroom_furniture_and_a_window() -> None:
    rooms = sample_rooms(list(range(16)), size=(48, 48))
    render = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(0)),
                         shadows=False)
    ids = render.object_id[:, 0]
    bed = torch.stack([(ids == FIRST_BOX + SLOT[name]) for name in ("duvet", "bed_base")]).any(0)
    assert int((bed.flatten(1).any(1)).sum()) >= 14  # the bed is usually in view
    assert bool(rooms.box_active[:, SLOT["bed_base"]].all())
    assert int((ids == WINDOW).flatten(1).any(1).sum()) >= 4
    width, height, depth = rooms.room_size.unbind(-1)
    assert bool(((width >= 3) & (width <= 6) & (depth >= 3) & (depth <= 6)).all())
    assert bool(((height >= 2.4) & (height <= 3.0)).all())
    assert bool(((rooms.fov_deg >= 50) & (rooms.fov_deg <= 75)).all())


def test_shading_by_lit_groups_equals_shading_with_every_light() -> None:
    rooms = sample_rooms(list(range(12)), size=(24, 24))
    out = render_room(rooms, sample_room_lighting(rooms, torch.Generator().manual_seed(0)))
    assert len(torch.unique((out.lighting.point_lights.intensity > 0).any(-1), dim=0)) > 1
    diffuse = shading.diffuse_shading(out.normals, out.lighting, out.points, out.visibility)
    specular = shading.specular_radiance(out.normals, out.points, out.lighting, out.roughness,
                                         out.f0, out.visibility)
    assert torch.equal(diffuse, out.shading)
    assert torch.equal(specular, out.specular)


def test_an_environment_without_discrete_lights_renders_like_lights_turned_off() -> None:
    rooms = sample_rooms([5, 6], size=(24, 32))
    overcast, _ = lighting_preset(rooms, "overcast", torch.Generator().manual_seed(0))
    assert overcast.num_point_lights > 0  # carried, at zero intensity
    with_lights = render_room(rooms, overcast)
    alone = render_room(rooms, Lighting(sh=overcast.sh), exposure=with_lights.exposure)
    assert alone.visibility.shape[1] == 0
    torch.testing.assert_close(alone.image_srgb, with_lights.image_srgb, atol=1e-6, rtol=0)
    torch.testing.assert_close(alone.shading, with_lights.shading, atol=1e-6, rtol=1e-6)


def test_render_relit_is_linear_in_the_exposure_change_and_needs_an_environment_alone() -> None:
    from dataclasses import replace

    from physlit_aug.ground_truth import render_relit
    from physlit_aug.lighting import sample_relight_params

    rooms = sample_rooms([5, 6], size=(24, 32))
    overcast, _ = lighting_preset(rooms, "overcast", torch.Generator().manual_seed(0))
    original = render_room(rooms, overcast)
    params = sample_relight_params(original.image_scene, 4, torch.Generator().manual_seed(1))
    stops = torch.tensor([0.7, -1.2])
    flat = render_relit(rooms, original, replace(params, stops=torch.zeros(2)))
    exposed = render_relit(rooms, original, replace(params, stops=stops))
    # Light transport is linear and the camera keeps its exposure: +s stops is 2^s the radiance.
    gain = torch.exp2(stops).view(2, 1, 1, 1)
    torch.testing.assert_close(exposed.radiance, flat.radiance * gain, rtol=1e-4, atol=1e-7)
    assert torch.equal(exposed.exposure, original.exposure)
    assert float((flat.radiance - original.radiance).abs().mean()) > 1e-3  # the draw changed it
    lamp, _ = lighting_preset(rooms, "bedside lamp", torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="environment alone"):
        render_relit(rooms, render_room(rooms, lamp), params)
