"""Protocols, registry and the camera helpers of physlit_aug.estimators.base."""

import pytest
import torch

from physlit_aug.estimators import base
from physlit_aug.estimators.base import (
    DepthPrediction,
    EstimatorNotAvailableError,
    check_depth_prediction,
    get_decomposer,
    get_depth_estimator,
)
from physlit_aug.estimators.depth import GivenDepth
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.physics.geometry import depth_to_points, intrinsics_from_fov, resize_intrinsics


class ConstantDepth:
    """A third-party estimator: any object with __call__ and identity will do."""

    identity = "constant@v1"

    def __call__(self, image: torch.Tensor) -> DepthPrediction:
        return DepthPrediction(depth=torch.ones_like(image[:, :1]))


class ExpensiveIdentity(ConstantDepth):
    evaluated = False

    @property
    def identity(self) -> str:  # type: ignore[override]
        type(self).evaluated = True
        return "expensive"


def test_objects_pass_through_and_names_resolve() -> None:
    custom = ConstantDepth()
    assert get_depth_estimator(custom) is custom
    retinex = RetinexDecomposer(iterations=3)
    assert get_decomposer(retinex) is retinex
    assert isinstance(get_decomposer("retinex", iterations=3), RetinexDecomposer)
    given = get_depth_estimator("given", depth=torch.ones(1, 1, 4, 4))
    assert isinstance(given, GivenDepth)
    assert {"bundled", "given", "hf", "midas"} <= set(base.available_depth_estimators())
    assert {"bundled", "retinex"} <= set(base.available_decomposers())


def test_checking_an_object_does_not_evaluate_a_lazy_identity() -> None:
    get_depth_estimator(ExpensiveIdentity())
    assert not ExpensiveIdentity.evaluated


def test_bad_specs_fail_loudly() -> None:
    with pytest.raises(ValueError, match="unknown depth estimator 'nope'; registered: "):
        get_depth_estimator("nope")
    with pytest.raises(ValueError, match="unknown intrinsic decomposer"):
        get_decomposer("nope")
    with pytest.raises(TypeError, match="identity"):
        get_depth_estimator(lambda image: image)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="only accepted with"):
        get_depth_estimator(ConstantDepth(), scale=2)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="lower-case identifiers"):
        base.register_depth_estimator("Bad Name", ConstantDepth)


def test_a_missing_implementation_says_what_to_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    registry = dict(base._DEPTH_ESTIMATORS)
    registry["future"] = "physlit_aug.estimators.not_yet_written:FutureDepth"
    monkeypatch.setattr(base, "_DEPTH_ESTIMATORS", registry)
    with pytest.raises(EstimatorNotAvailableError, match="'future' is not available") as info:
        get_depth_estimator("future")
    assert "GivenDepth" in str(info.value) and "midas:" in str(info.value)


def test_registering_a_factory_and_passing_an_argument(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(base, "_DEPTH_ESTIMATORS", dict(base._DEPTH_ESTIMATORS))
    seen = []

    def factory(argument: str, **kwargs: object) -> ConstantDepth:
        seen.append((argument, kwargs))
        return ConstantDepth()

    base.register_depth_estimator("mine", factory)
    get_depth_estimator("mine:/some/path:with:colons", flag=True)
    assert seen == [("/some/path:with:colons", {"flag": True})]


def test_resize_intrinsics_keeps_the_rays_of_pixel_corners() -> None:
    """Image edges sit at -0.5 and W - 0.5 in both grids, so a point at continuous coordinate x
    is at s (x + 0.5) - 0.5 after resizing; both must see it along the same ray."""
    K = torch.tensor([[[300.0, 2.0, 31.0], [0.0, 280.0, 22.5], [0.0, 0.0, 1.0]]])
    small = resize_intrinsics(K, (48, 64), (24, 16))
    sx, sy = 16 / 64, 24 / 48
    for x, y in [(-0.5, -0.5), (10.0, 7.25), (63.5, 47.5)]:
        old = torch.linalg.solve(K[0], torch.tensor([x, y, 1.0]))
        new = torch.linalg.solve(
            small[0], torch.tensor([sx * (x + 0.5) - 0.5, sy * (y + 0.5) - 0.5, 1.0]))
        torch.testing.assert_close(old, new)
    # Back-projection agrees: the plane z = 2 stays the plane z = 2 at the corner pixels.
    points = depth_to_points(torch.full((1, 1, 24, 16), 2.0), small)
    assert float(points[0, 2].max()) == 2.0
    torch.testing.assert_close(resize_intrinsics(intrinsics_from_fov(50.0, 10, 20), (10, 20),
                                                 (30, 60)), intrinsics_from_fov(50.0, 30, 60))


def test_check_depth_prediction_names_the_problem() -> None:
    good = DepthPrediction(depth=torch.ones(1, 1, 4, 4))
    assert check_depth_prediction("out", good, 1, 4, 4) is good
    with pytest.raises(TypeError, match="DepthPrediction"):
        check_depth_prediction("out", torch.ones(1, 1, 4, 4), 1, 4, 4)
    with pytest.raises(ValueError, match="shape"):
        check_depth_prediction("out", good, 1, 4, 5)
    bad = DepthPrediction(depth=torch.zeros(1, 1, 4, 4))
    with pytest.raises(ValueError, match="non-positive"):
        check_depth_prediction("out", bad, 1, 4, 4)
    masked = DepthPrediction(depth=torch.zeros(1, 1, 4, 4),
                             mask=torch.zeros(1, 1, 4, 4, dtype=torch.bool))
    check_depth_prediction("out", masked, 1, 4, 4)  # invalid pixels may hold anything
    skew = DepthPrediction(depth=torch.ones(1, 1, 4, 4), normals=torch.ones(1, 3, 4, 4))
    with pytest.raises(ValueError, match="unit vectors"):
        check_depth_prediction("out", skew, 1, 4, 4)
