"""SyntheticRooms: item layout, batch consistency, seeds and custom lighting samplers."""

import pytest
import torch

from physlit_aug.physics.lights import Lighting
from physlit_aug.scenes.dataset import IMAGE_FIELDS, SyntheticRooms, lighting_seed
from physlit_aug.scenes.lighting import lighting_preset


def test_item_shapes_and_dtypes() -> None:
    ds = SyntheticRooms(3, size=(20, 28), seed_offset=10)
    item = ds[1]
    channels = {"image": 3, "radiance": 3, "depth": 1, "normals": 3, "albedo": 3, "shading": 3,
                "specular": 3, "roughness": 1, "f0": 3, "visibility": 4, "mask": 1,
                "object_id": 1}
    assert set(IMAGE_FIELDS) == set(channels)
    for name, c in channels.items():
        assert item[name].shape == (c, 20, 28), name
    assert item["mask"].dtype == torch.bool and item["object_id"].dtype == torch.long
    assert item["image"].dtype == torch.float32
    assert item["K"].shape == (3, 3) and item["exposure"].shape == ()
    assert int(item["seed"]) == 11 and ds.seed(1) == 11
    assert item["lighting_sh"].shape == (9, 3)
    assert item["point_position"].shape == (3, 3) and item["directional_direction"].shape == (1, 3)
    assert len(ds) == 3
    with pytest.raises(IndexError):
        ds[3]


def test_batch_equals_stacked_items() -> None:
    ds = SyntheticRooms(5, size=(16, 16))
    batch = ds.render_batch([4, 0, 2])
    for row, index in enumerate([4, 0, 2]):
        item = ds[index]
        for key, value in item.items():
            assert torch.equal(batch[key][row], value), key


def test_custom_lighting_sampler_gets_each_room_and_its_own_generator() -> None:
    calls = []

    def sampler(rooms, generator) -> Lighting:
        calls.append((rooms.seeds, generator.initial_seed()))
        return lighting_preset(rooms, "overcast", generator)[0]

    ds = SyntheticRooms(4, size=(12, 12), seed_offset=100, lighting_sampler=sampler,
                        shadows=False)
    batch = ds.render_batch([0, 3])
    assert calls == [((100,), lighting_seed(100)), ((103,), lighting_seed(103))]
    assert float(batch["directional_irradiance"].abs().max()) == 0.0
    assert bool((batch["visibility"] == 1).all())


def test_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="size"):
        SyntheticRooms(2, size=(0, 4))
    with pytest.raises(ValueError, match="length"):
        SyntheticRooms(-1)
    with pytest.raises(TypeError, match="lighting_sampler"):
        SyntheticRooms(2, lighting_sampler=3)  # type: ignore[arg-type]
