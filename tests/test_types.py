"""Validation of the public dataclasses: bad input fails loudly, naming the argument."""

import pytest
import torch

import physlit_aug as pa


def _scene(batch: int = 1, height: int = 4, width: int = 5,
           **overrides: object) -> pa.SceneEstimate:
    normals = torch.zeros(batch, 3, height, width)
    normals[:, 2] = -1.0
    fields = dict(
        depth=torch.ones(batch, 1, height, width),
        normals=normals,
        albedo=torch.full((batch, 3, height, width), 0.5),
        shading=torch.ones(batch, 1, height, width),
        K=torch.eye(3).expand(batch, 3, 3).clone(),
    )
    fields.update(overrides)
    return pa.SceneEstimate(**fields)  # type: ignore[arg-type]


def test_valid_scene_properties() -> None:
    scene = _scene(batch=2)
    assert scene.batch_size == 2 and scene.size == (4, 5) and not scene.has_materials
    half = scene.to(dtype=torch.float16)
    assert half.albedo.dtype == torch.float16 and half.depth.dtype == torch.float16
    assert scene.select(1).batch_size == 1
    assert set(scene.tensors()) == {"depth", "normals", "albedo", "shading", "K"}


def _one(value: torch.Tensor, bad: float) -> torch.Tensor:
    value.view(-1)[3] = bad
    return value


@pytest.mark.parametrize(
    ("field", "value", "error", "message"),
    [
        ("depth", torch.ones(1, 2, 4, 5), ValueError, "SceneEstimate.depth"),
        ("normals", torch.ones(1, 3, 4, 5), ValueError, "unit vectors"),
        ("albedo", torch.ones(1, 3, 4, 6), ValueError, "SceneEstimate.albedo"),
        ("shading", torch.ones(1, 2, 4, 5), ValueError, "1 or 3 channels"),
        ("K", torch.eye(3), ValueError, "SceneEstimate.K"),
        ("K", torch.eye(3, dtype=torch.int64)[None], TypeError, "floating-point"),
        ("depth", torch.full((1, 1, 4, 5), float("nan")), ValueError, "NaN"),
        ("depth", -torch.ones(1, 1, 4, 5), ValueError, ">= 0"),
        ("albedo", [[0.5]], TypeError, "torch.Tensor"),
        # single bad values: the checks are one min/max reduction when all is well
        ("depth", _one(torch.ones(1, 1, 4, 5), float("inf")), ValueError, "depth contains 1"),
        ("shading", _one(torch.ones(1, 1, 4, 5), float("inf")), ValueError, "contains 1 NaN"),
        ("albedo", _one(torch.full((1, 3, 4, 5), 0.5), float("-inf")), ValueError, "contains 1"),
        ("K", _one(torch.eye(3)[None], float("nan")), ValueError, "SceneEstimate.K contains 1"),
        ("shading", _one(torch.ones(1, 1, 4, 5), -0.5), ValueError, "got min -0.5"),
    ],
)
def test_bad_scene_fields_are_named(field: str, value: object, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        _scene(**{field: value})


def test_materials_must_come_together() -> None:
    with pytest.raises(ValueError, match="roughness and SceneEstimate.f0"):
        _scene(roughness=torch.full((1, 1, 4, 5), 0.5))
    with pytest.raises(ValueError, match="<= 1.0"):
        _scene(roughness=torch.full((1, 1, 4, 5), 2.0), f0=torch.full((1, 3, 4, 5), 0.04))
    with pytest.raises(ValueError, match="SceneEstimate.f0 contains 1 NaN"):
        _scene(roughness=torch.full((1, 1, 4, 5), 0.5),
               f0=_one(torch.full((1, 3, 4, 5), 0.04), float("nan")))
    with pytest.raises(ValueError, match="SceneEstimate.specular contains 1 NaN"):
        _scene(specular=_one(torch.zeros(1, 3, 4, 5), float("inf")))


def test_uniform_materials_fill_every_pixel() -> None:
    scene = _scene(batch=2).with_uniform_materials(0.4, 0.04)
    assert scene.has_materials and scene.roughness is not None and scene.f0 is not None
    assert scene.roughness.shape == (2, 1, 4, 5) and scene.f0.shape == (2, 3, 4, 5)
    assert torch.all(scene.roughness == 0.4) and torch.all(scene.f0 == 0.04)


def test_mask_exempts_invalid_normals() -> None:
    normals = torch.zeros(1, 3, 4, 5)
    normals[:, 2] = -1.0
    normals[..., 0, 0] = 0.0  # sky pixel: no geometry
    mask = torch.ones(1, 1, 4, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match="unit vectors"):
        _scene(normals=normals)
    mask[..., 0, 0] = False
    assert _scene(normals=normals, mask=mask).mask is not None


def test_lighting_validation() -> None:
    sh = torch.zeros(2, 9, 3)
    with pytest.raises(ValueError, match=r"Lighting.sh must have shape \(B, 9, 3\)"):
        pa.Lighting(sh=torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match="unit vectors"):
        pa.DirectionalLights(direction=torch.ones(2, 1, 3), irradiance=torch.ones(2, 1, 3))
    with pytest.raises(ValueError, match=">= 0.0"):
        pa.PointLights(position=torch.ones(2, 1, 3), intensity=-torch.ones(2, 1, 3))
    with pytest.raises(ValueError, match="agree on"):
        pa.PointLights(position=torch.ones(2, 2, 3), intensity=torch.ones(2, 1, 3))
    lamp = pa.PointLights(position=torch.ones(1, 1, 3), intensity=torch.ones(1, 1, 3))
    with pytest.raises(ValueError, match="batch size 1"):
        pa.Lighting(sh=sh, point_lights=lamp)
    with pytest.raises(TypeError, match="PointLights or None"):
        pa.Lighting(sh=sh, point_lights=torch.ones(2, 1, 3))  # type: ignore[arg-type]
    light = pa.Lighting(sh=sh.double(), point_lights=pa.PointLights(
        position=torch.ones(2, 1, 3), intensity=torch.ones(2, 1, 3)))
    moved = light.to(dtype=torch.float32)
    assert moved.sh.dtype == torch.float32 and moved.num_point_lights == 1
    assert moved.point_lights is not None and moved.point_lights.position.dtype == torch.float32
