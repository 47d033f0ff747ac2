"""albumentations adapter inside the real ``A.Compose``/``A.ReplayCompose``: validation, seeding,
replay, the depth target, pass-through of masks/boxes/keypoints, serialisation."""

from __future__ import annotations

import copy
import json
import pickle
import random
from dataclasses import dataclass
from typing import Any

import albumentations as A
import numpy as np
import pytest
import torch

from physlit_aug.adapters.albumentations import PhysicsRelight, depth_tensor, params_from_dict
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.lighting import identity_params
from physlit_aug.transforms import PhysicsRelight as CorePhysicsRelight

FAST = RetinexDecomposer(iterations=3, levels=1)
H, W = 32, 40
DEPTH = {"depth": "mask"}


def _relight(**kwargs: Any) -> PhysicsRelight:
    kwargs.setdefault("intrinsics", FAST)
    kwargs.setdefault("severity", 4)
    kwargs.setdefault("p", 1.0)
    return PhysicsRelight(**kwargs)


def _image(seed: int = 0, dtype: Any = np.uint8) -> np.ndarray:
    image = np.random.default_rng(seed).integers(30, 220, (H, W, 3), dtype=np.uint8)
    return image if dtype == np.uint8 else (image / 255.0).astype(dtype)


def _ramp_depth() -> np.ndarray:
    """Near on the left, far on the right: a flip changes it (and the scene's geometry)."""
    return np.tile(np.linspace(1.5, 5.0, W, dtype=np.float32), (H, 1))


def _annotated() -> dict[str, Any]:
    mask = np.zeros((H, W), dtype=np.uint8)
    mask[5:20, 3:15] = 1
    return {"image": _image(), "mask": mask, "depth": _ramp_depth(),
            "bboxes": np.array([[3.0, 5.0, 15.0, 20.0], [25.0, 22.0, 38.0, 30.0]]),
            "labels": [1, 2], "keypoints": np.array([[4.0, 6.0], [30.0, 25.0]])}


def _compose(transforms: list[Any], seed: int | None = 0) -> A.Compose:
    return A.Compose(transforms, seed=seed, additional_targets=DEPTH,
                     bbox_params=A.BboxParams(format="pascal_voc", label_fields=["labels"]),
                     keypoint_params=A.KeypointParams(format="xy"))


@pytest.mark.parametrize("kwargs, message", [
    ({"severity": 0}, "severity"), ({"severity": 6}, "severity"), ({"severity": 2.5}, "severity"),
    ({"severity": True}, "severity"), ({"severity": "3"}, "severity"), ({"p": 1.5}, "p"),
    ({"p": -0.1}, "p"), ({"fov_deg": 0.0}, "fov_deg"), ({"max_side": 8}, "max_side"),
    ({"depth_holes": "zero"}, "depth_holes"), ({"shadows": "yes"}, "shadows"),
    ({"auto_exposure": "no"}, "auto_exposure"), ({"compiled": 1}, "compiled"),
    ({"fit_smoothness": -0.1}, "fit_smoothness"), ({"fit_smoothness": float("nan")},
                                                    "fit_smoothness"),
    ({"depth": np.ones((4, 4))}, "'depth' target"), ({"intrinsics": 3}, "estimator name"),
])
def test_init_schema_refuses_bad_arguments(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PhysicsRelight(**kwargs)


def test_init_keeps_valid_arguments_and_estimator_objects() -> None:
    @dataclass
    class Decomposer:  # a dataclass estimator must not be turned into a dict by pydantic
        iterations: int = 3

        def __call__(self, image: Any, normals: Any) -> Any:
            raise AssertionError("not called here")

    decomposer = Decomposer()
    t = PhysicsRelight(severity=2, intrinsics=decomposer, fov_deg=70.0, shadows=False, p=0.3)
    assert t.intrinsics is decomposer and t._relight.intrinsics is decomposer
    assert (t.severity, t.fov_deg, t.shadows, t.p, t.depth_holes) == (2, 70.0, False, 0.3, "fill")
    assert t._relight.auto_exposure
    assert not PhysicsRelight(auto_exposure=False)._relight.auto_exposure
    assert not t._relight.compiled and PhysicsRelight(compiled=True)._relight.compiled
    assert PhysicsRelight(fit_smoothness=0.0)._relight.fit_smoothness == 0.0
    assert PhysicsRelight().p == 0.5  # albumentations' default probability


def test_masks_boxes_keypoints_pass_untouched_in_compose() -> None:
    data = _annotated()
    out = _compose([A.HorizontalFlip(p=1.0), _relight()])(**data)
    ref = _compose([A.HorizontalFlip(p=1.0)])(**_annotated())
    for key in ("mask", "depth", "bboxes", "keypoints"):
        np.testing.assert_array_equal(out[key], ref[key])
    assert out["labels"] == ref["labels"] == [1, 2]
    np.testing.assert_allclose(out["bboxes"][0], [W - 15.0, 5.0, W - 3.0, 20.0], atol=1e-5)
    assert out["image"].dtype == np.uint8 and out["image"].shape == (H, W, 3)
    assert np.abs(out["image"].astype(int) - ref["image"].astype(int)).mean() > 2  # relit
    np.testing.assert_array_equal(data["image"], _image())  # the input is not modified


def test_random_transforms_after_it_draw_what_they_draw_without_it() -> None:
    def geometry() -> list[Any]:
        return [A.RandomCrop(24, 28), A.HorizontalFlip(p=0.5), A.VerticalFlip(p=0.5)]

    with_relight = _compose([*geometry()[:1], _relight(p=0.7), *geometry()[1:]], seed=11)
    without = _compose(geometry(), seed=11)
    for _ in range(4):
        out, ref = with_relight(**_annotated()), without(**_annotated())
        for key in ("mask", "depth", "bboxes", "keypoints"):
            np.testing.assert_array_equal(out[key], ref[key])


def test_float32_image_stays_float32_in_range() -> None:
    out = A.Compose([_relight()], additional_targets=DEPTH, seed=0)(
        image=_image(dtype=np.float32), depth=_ramp_depth())["image"]
    assert out.dtype == np.float32 and out.shape == (H, W, 3)
    assert 0.0 <= out.min() and out.max() <= 1.0
    assert np.abs(out - _image(dtype=np.float32)).mean() > 0.01


def test_compose_seed_reproduces_and_different_seeds_differ() -> None:
    def run(seed: int, calls: int = 2) -> list[np.ndarray]:
        pipeline = A.Compose([A.HorizontalFlip(p=0.5), _relight()], seed=seed,
                             additional_targets=DEPTH)
        return [pipeline(image=_image(), depth=_ramp_depth())["image"] for _ in range(calls)]

    torch_state, py_state = torch.get_rng_state(), random.getstate()
    first, again, other = run(7), run(7), run(8)
    assert torch.equal(torch.get_rng_state(), torch_state) and random.getstate() == py_state
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])
    assert not np.array_equal(first[0], first[1])  # the stream advances call after call


def test_replay_compose_is_bit_exact_and_json_able() -> None:
    pipeline = A.ReplayCompose([A.HorizontalFlip(p=0.5), _relight()], additional_targets=DEPTH)
    pipeline.set_random_seed(3)
    image, depth = _image(), _ramp_depth()
    first = pipeline(image=image, depth=depth)
    pipeline(image=_image(seed=1), depth=depth)  # move the generators on
    saved = first["replay"]
    params = saved["transforms"][1]["params"]
    assert set(params) >= {"relight_seed", "relight_params"}
    replayed = A.ReplayCompose.replay(saved, image=image, depth=depth)
    np.testing.assert_array_equal(replayed["image"], first["image"])
    # The recorded params are plain values: a JSON round trip replays just as exactly.
    saved_json = copy.deepcopy(saved)
    saved_json["transforms"][1]["params"] = json.loads(json.dumps(params))
    from_json = A.ReplayCompose.replay(saved_json, image=image, depth=depth)
    np.testing.assert_array_equal(from_json["image"], first["image"])
    # The recorded light applied to another image equals the core transform with those params.
    flip = saved["transforms"][0]["applied"]
    other = _image(seed=2)
    replayed_other = A.ReplayCompose.replay(saved, image=other, depth=depth)["image"]
    seen_image = other[:, ::-1] if flip else other
    seen_depth = depth[:, ::-1] if flip else depth
    expected = CorePhysicsRelight(severity=4, seed=0, intrinsics=FAST)(
        np.ascontiguousarray(seen_image), params=params_from_dict(params["relight_params"]),
        depth=depth_tensor(seen_depth))
    np.testing.assert_array_equal(replayed_other, expected)


def test_depth_target_stays_aligned_and_is_used() -> None:
    t = _relight()
    image, depth = _image(), _ramp_depth()
    out = A.Compose([A.HorizontalFlip(p=1.0), t], additional_targets=DEPTH, seed=0)(
        image=image, depth=depth)
    np.testing.assert_array_equal(out["depth"], depth[:, ::-1])
    params = params_from_dict(t.params["relight_params"])
    core = CorePhysicsRelight(severity=4, seed=0, intrinsics=FAST)
    flipped = np.ascontiguousarray(image[:, ::-1])
    expected = core(flipped, params=params, depth=depth_tensor(depth[:, ::-1]))
    np.testing.assert_array_equal(out["image"], expected)
    # With the unflipped depth the result would differ: the depth really matters here.
    wrong = core(flipped, params=params, depth=depth_tensor(depth))
    assert np.abs(wrong.astype(int) - expected.astype(int)).max() > 10


def test_rotation_holes_are_filled_or_refused() -> None:
    rotate = A.Rotate(limit=(30, 30), p=1.0, fill_mask=0)
    out = A.Compose([rotate, _relight()], additional_targets=DEPTH, seed=0)(
        image=_image(), depth=_ramp_depth())
    assert (out["depth"] == 0).any() and out["image"].shape == (H, W, 3)
    with pytest.raises(ValueError, match="holes"):
        A.Compose([rotate, _relight(depth_holes="error")], additional_targets=DEPTH, seed=0)(
            image=_image(), depth=_ramp_depth())


def test_bad_depth_is_refused_clearly() -> None:
    with pytest.raises(TypeError, match="floating point"):
        A.Compose([_relight()], additional_targets=DEPTH)(
            image=_image(), depth=np.ones((H, W), dtype=np.uint16))
    with pytest.raises(ValueError, match="shape"):
        depth_tensor(np.ones((H, W, 2), dtype=np.float32))


def test_p_zero_returns_the_image() -> None:
    image = _image()
    out = A.Compose([_relight(p=0.0)], seed=0)(image=image)["image"]
    np.testing.assert_array_equal(out, image)


def test_images_target_uses_one_light_for_all() -> None:
    images = np.stack([_image(), _image(seed=1)])
    depth = _ramp_depth()
    t = _relight()
    out = A.Compose([t], additional_targets=DEPTH, seed=0)(images=images, depth=depth)["images"]
    assert out.shape == images.shape and out.dtype == np.uint8
    params = params_from_dict(t.params["relight_params"])
    for i in range(2):
        core = CorePhysicsRelight(severity=4, seed=0, intrinsics=FAST)
        expected = core(images[i], params=params, depth=depth_tensor(depth))
        np.testing.assert_array_equal(out[i], expected)


def test_serialisation_round_trip() -> None:
    t = PhysicsRelight(severity=2, intrinsics="retinex", fov_deg=55.0, shadows=False, p=0.75)
    assert t.get_transform_init_args_names() == (
        "severity", "depth", "intrinsics", "fov_deg", "shadows", "max_side", "depth_holes",
        "auto_exposure", "compiled", "fit_smoothness", "severity_scale")
    saved = json.loads(json.dumps(A.to_dict(A.Compose([t]))))
    entry = saved["transform"]["transforms"][0]
    assert entry["__class_fullname__"] == "physlit_aug.adapters.albumentations.PhysicsRelight"
    assert entry["severity"] == 2 and entry["fov_deg"] == 55.0 and entry["p"] == 0.75
    restored = A.from_dict(saved)
    assert isinstance(restored, A.Compose)
    loaded = restored.transforms[0]
    assert isinstance(loaded, PhysicsRelight) and loaded.get_transform_init_args() == (
        t.get_transform_init_args())
    restored.set_random_seed(4)
    original = A.Compose([PhysicsRelight(severity=2, intrinsics="retinex", fov_deg=55.0,
                                         shadows=False, p=1.0)], seed=4)
    loaded.p = 1.0
    image, depth = _image()[:16, :20], _ramp_depth()[:16, :20]  # small: default Retinex
    a = original(image=image, depth=depth)["image"]
    b = restored(image=image, depth=depth)["image"]
    np.testing.assert_array_equal(a, b)
    unpickled = pickle.loads(pickle.dumps(t))  # DataLoader workers pickle the pipeline
    assert unpickled.get_transform_init_args() == t.get_transform_init_args()


def test_params_from_dict_round_trips_and_checks_keys() -> None:
    params = identity_params(2)
    rebuilt = params_from_dict(params.as_dict())
    assert params.environment is None and rebuilt.environment is None
    for name, value in vars(params).items():
        if value is None:
            continue
        assert getattr(rebuilt, name).dtype == value.dtype
        assert torch.equal(getattr(rebuilt, name), value)
    values = params.as_dict()
    del values["stops"]
    with pytest.raises(ValueError, match="missing \\['stops'\\]"):
        params_from_dict(values)


def test_robust_lighting_is_the_value_study_arm_and_behaves_like_a_compose() -> None:
    from benchmarks.value_study.arms import PHYSICS_P, albumentations_pipeline
    from benchmarks.value_study.data import PHYSICS_SEVERITY
    from physlit_aug.adapters.albumentations import robust_lighting

    fast = RetinexDecomposer(iterations=3, levels=1)
    preset = robust_lighting(intrinsics=fast)
    first, *rest = preset.transforms
    assert isinstance(first, PhysicsRelight) and first.p == PHYSICS_P
    assert first.severity == PHYSICS_SEVERITY
    study = albumentations_pipeline(seed=0).transforms
    assert [type(t) for t in rest] == [type(t) for t in study]
    assert [t.p for t in rest] == [t.p for t in study]
    image = np.random.default_rng(0).integers(0, 256, (32, 40, 3), dtype=np.uint8)
    mask = np.arange(32 * 40, dtype=np.uint8).reshape(32, 40)
    outputs = [A.Compose([robust_lighting(intrinsics=fast)], seed=3)(image=image, mask=mask)
               for _ in range(2)]
    assert np.array_equal(outputs[0]["image"], outputs[1]["image"])
    assert np.array_equal(outputs[0]["mask"], mask)
    with pytest.raises(ValueError, match="p_2d"):
        robust_lighting(p_2d=1.5)
    with pytest.raises(ValueError, match="severity"):
        robust_lighting(severity=9)
