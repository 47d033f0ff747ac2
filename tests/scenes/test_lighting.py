"""Room lighting: frames, fixed light counts, the interreflection estimate, presets."""

import math

import pytest
import torch

from physlit_aug.physics.sh import SH_C00
from physlit_aug.scenes.layout import sample_rooms
from physlit_aug.scenes.lighting import (
    PRESETS,
    RoomLightingParams,
    cat_lightings,
    lighting_preset,
    room_lighting,
    room_reflectance,
    sample_lighting_params,
    sample_room_lighting,
    scale_lighting,
    sun_direction,
    window_frame,
)


@pytest.fixture(scope="module")
def rooms():
    return sample_rooms(list(range(10)), size=(16, 16), dtype=torch.float64)


def _params(rooms, **values) -> RoomLightingParams:
    batch = rooms.batch_size
    base = {"sun_elevation_deg": 30.0, "sun_azimuth_deg": 0.0, "sun_irradiance": 0.0,
            "sun_kelvin": 5500.0, "sky_radiance": 0.0, "sky_kelvin": 6500.0,
            "indirect_scale": 1.0}
    base.update({k: v for k, v in values.items() if k not in ("lamp_intensity",)})
    fields = {k: torch.full((batch,), float(v), dtype=torch.float64) for k, v in base.items()}
    lamps = values.get("lamp_intensity", (0.0, 0.0, 0.0))
    return RoomLightingParams(lamp_intensity=torch.tensor([lamps] * batch, dtype=torch.float64),
                              lamp_kelvin=torch.full((batch, 3), 2700.0, dtype=torch.float64),
                              **fields)


def test_fixed_light_counts_and_camera_frame_positions(rooms) -> None:
    lighting = sample_room_lighting(rooms, torch.Generator().manual_seed(0))
    assert lighting.sh.shape == (10, 9, 3)
    assert lighting.num_point_lights == 3 and lighting.num_directional_lights == 1
    expected = torch.einsum("bij,bnj->bni", rooms.camera_rotation,
                            rooms.light_anchor - rooms.camera_position[:, None])
    assert torch.allclose(lighting.point_lights.position, expected)
    # Absent lamps are always off.
    absent = ~rooms.light_anchor_active
    assert bool((lighting.point_lights.intensity[absent] == 0).all())


def test_sun_points_up_and_out_of_the_window(rooms) -> None:
    outward, tangent, centre, area = window_frame(rooms)
    elevation = torch.full((10,), 35.0, dtype=torch.float64)
    azimuth = torch.linspace(-40, 40, 10, dtype=torch.float64)
    sun = sun_direction(rooms, elevation, azimuth)
    assert torch.allclose(sun.norm(dim=-1), torch.ones(10, dtype=torch.float64))
    assert torch.allclose(sun[:, 1], torch.full((10,), math.sin(math.radians(35.0)),
                                                dtype=torch.float64))
    cos_az = (sun * outward).sum(-1) / math.cos(math.radians(35.0))
    assert torch.allclose(cos_az, torch.cos(torch.deg2rad(azimuth)))
    assert bool((area > 0).all())
    # The window centre lies on its wall.
    wall_coordinate = (centre * outward.abs()).sum(-1)
    size_along = (rooms.room_size * outward.abs()).sum(-1)
    assert bool(((wall_coordinate.abs() < 1e-9) | ((wall_coordinate - size_along).abs()
                                                   < 1e-9)).all())
    assert torch.allclose((tangent * outward).sum(-1), torch.zeros(10, dtype=torch.float64))


def test_indirect_light_follows_the_split_flux_formula(rooms) -> None:
    lighting = room_lighting(rooms, _params(rooms, lamp_intensity=(2.0, 0.0, 0.0)))
    colour = lighting.point_lights.intensity[:, 0]  # (B,3), includes presence and colour
    width, height, depth = rooms.room_size.unbind(-1)
    area = 2 * (width * depth + width * height + height * depth)
    rho = room_reflectance(rooms)
    irradiance = rho / (1 - rho) * 4 * math.pi * colour / area[:, None]
    # A uniform radiance c = E / pi projects to L00 = 4 pi Y00 c; nothing else.
    assert torch.allclose(lighting.sh[:, 0], 4 * math.pi * SH_C00 * irradiance / math.pi)
    assert torch.allclose(lighting.sh[:, 1:], torch.zeros_like(lighting.sh[:, 1:]), atol=1e-12)


def test_dark_room_is_dark(rooms) -> None:
    lighting = room_lighting(rooms, _params(rooms))
    assert float(lighting.sh.abs().max()) == 0.0
    assert float(lighting.point_lights.intensity.abs().max()) == 0.0
    assert float(lighting.directional_lights.irradiance.abs().max()) == 0.0


def test_sampling_is_reproducible_and_scenarios_differ(rooms) -> None:
    a = sample_lighting_params(rooms, torch.Generator().manual_seed(1))
    b = sample_lighting_params(rooms, torch.Generator().manual_seed(1))
    c = sample_lighting_params(rooms, torch.Generator().manual_seed(2))
    assert torch.equal(a.lamp_intensity, b.lamp_intensity)
    assert not torch.equal(a.lamp_intensity, c.lamp_intensity)
    night = sample_lighting_params(rooms, torch.Generator().manual_seed(1), scenario="night")
    day = sample_lighting_params(rooms, torch.Generator().manual_seed(1), scenario="overcast")
    assert float(night.sky_radiance.max()) <= 0.03 and float(day.sky_radiance.min()) >= 1.0
    assert bool(((night.lamp_intensity > 0).any(1) | ~rooms.light_anchor_active.any(1)).all())
    with pytest.raises(ValueError, match="scenario"):
        sample_lighting_params(rooms, torch.Generator(), scenario="noon")


def test_scale_and_concatenate(rooms) -> None:
    lighting = sample_room_lighting(rooms, torch.Generator().manual_seed(0))
    factor = torch.linspace(0.5, 2.0, 10, dtype=torch.float64)
    scaled = scale_lighting(lighting, factor)
    assert torch.allclose(scaled.sh, lighting.sh * factor[:, None, None])
    assert torch.allclose(scaled.point_lights.intensity,
                          lighting.point_lights.intensity * factor[:, None, None])
    assert torch.equal(scaled.point_lights.position, lighting.point_lights.position)
    both = cat_lightings([lighting, scaled])
    assert both.batch_size == 20 and torch.equal(both.sh[10:], scaled.sh)


def test_presets_label_and_light_what_they_say(rooms) -> None:
    for name in PRESETS:
        lighting, labels = lighting_preset(rooms, name, torch.Generator().manual_seed(0))
        assert len(labels) == 10
        sun_on = lighting.directional_lights.irradiance.sum(-1) > 0
        lamps_on = lighting.point_lights.intensity.sum(-1) > 0
        if name.startswith("sun"):
            assert bool(sun_on.all()) and not bool(lamps_on.any())
            elevation = math.radians(float(name.split()[1].removesuffix("deg")))
            up = torch.einsum("bji,bj->bi", rooms.camera_rotation,
                              lighting.directional_lights.direction[:, 0])[:, 1]
            assert torch.allclose(up, torch.full_like(up, math.sin(elevation)))
        if name == "bedside lamp":
            assert bool((lamps_on.sum(1) <= 1).all())
            x = lighting.point_lights.position[..., 0]
            for b, label in enumerate(labels):
                if label in ("lamp left", "lamp right"):
                    lit = int(lamps_on[b].nonzero()[0])
                    assert (x[b, lit] < 0) == (label == "lamp left")
    with pytest.raises(ValueError, match="name"):
        lighting_preset(rooms, "disco", torch.Generator())
