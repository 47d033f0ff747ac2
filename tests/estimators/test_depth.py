"""GivenDepth: validation at the door, hole filling, shapes, devices and dtypes."""

import pytest
import torch

from physlit_aug.estimators.depth import GivenDepth, fill_depth_holes
from physlit_aug.physics.geometry import fov_from_intrinsics, intrinsics_from_fov


def test_accepts_unbatched_and_batched_depth_with_fov_or_K() -> None:
    image = torch.rand(2, 3, 5, 7)
    pred = GivenDepth(torch.full((1, 5, 7), 3.0), fov_deg=70.0)(image)
    assert pred.depth.shape == (2, 1, 5, 7) and pred.is_metric and pred.mask is None
    assert fov_from_intrinsics(pred.K, 7).tolist() == pytest.approx([70.0, 70.0])
    K = intrinsics_from_fov(50.0, 5, 7)[0]
    pred = GivenDepth(torch.rand(2, 1, 5, 7) + 1.0, K=K, is_metric=False)(image.double())
    assert pred.K.shape == (2, 3, 3) and pred.depth.dtype == torch.float64
    assert not pred.is_metric
    assert GivenDepth(torch.ones(1, 1, 5, 7))(image).K is None
    per_image = GivenDepth(torch.ones(2, 1, 5, 7), fov_deg=torch.tensor([40.0, 80.0]))(image)
    assert fov_from_intrinsics(per_image.K, 7).tolist() == pytest.approx([40.0, 80.0])


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"depth": [[1.0]]}, TypeError, "torch.Tensor"),
        ({"depth": torch.ones(1, 2, 4, 4)}, ValueError, r"shape \(B, 1, H, W\)"),
        ({"depth": torch.ones(4, 4)}, ValueError, "shape"),
        ({"depth": torch.ones(1, 1, 4, 4, dtype=torch.int32)}, TypeError, "floating"),
        ({"depth": torch.ones(1, 1, 1, 4)}, ValueError, "at least 2x2"),
        ({"depth": torch.tensor([[[[1.0, 0.0], [1.0, 1.0]]]])}, ValueError, "holes='fill'"),
        ({"depth": torch.tensor([[[[1.0, float("nan")], [1.0, 1.0]]]])}, ValueError, "NaN"),
        ({"depth": torch.zeros(1, 1, 2, 2), "holes": "fill"}, ValueError, "without any valid"),
        ({"depth": torch.ones(1, 1, 4, 4), "holes": "ignore"}, ValueError, "holes must be"),
        ({"depth": torch.ones(1, 1, 4, 4), "fov_deg": 60.0, "K": torch.eye(3)}, ValueError,
         "not both"),
        ({"depth": torch.ones(1, 1, 4, 4), "fov_deg": 180.0}, ValueError, r"\(0, 180\)"),
        ({"depth": torch.ones(2, 1, 4, 4), "fov_deg": torch.ones(3) * 60}, ValueError,
         "3 values"),
        ({"depth": torch.ones(1, 1, 4, 4), "K": torch.eye(4)}, ValueError, r"\(B, 3, 3\)"),
        ({"depth": torch.ones(1, 1, 4, 4), "K": -torch.eye(3)}, ValueError, "positive focal"),
        ({"depth": torch.ones(1, 1, 4, 4), "K": torch.ones(3, 3)}, ValueError, "last row"),
        ({"depth": torch.ones(1, 1, 4, 4), "K": torch.eye(3).expand(2, 3, 3)}, ValueError,
         "batch size 2"),
    ],
)
def test_invalid_depth_is_refused_with_a_message(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        GivenDepth(**kwargs)


def test_call_refuses_a_mismatched_image() -> None:
    given = GivenDepth(torch.ones(2, 1, 4, 6))
    with pytest.raises(ValueError, match="resize the depth"):
        given(torch.rand(2, 3, 4, 5))
    with pytest.raises(ValueError, match="batch size"):
        given(torch.rand(3, 3, 4, 6))


def test_holes_are_filled_from_neighbours_and_masked() -> None:
    depth = torch.full((1, 1, 8, 8), 2.0)
    depth[..., 4:, :] = 4.0
    holey = depth.clone()
    holey[..., 1, 1] = 0.0
    holey[..., 6, 5] = float("nan")
    pred = GivenDepth(holey, holes="fill")(torch.rand(1, 3, 8, 8))
    assert pred.mask is not None and int((~pred.mask).sum()) == 2
    assert not bool(pred.mask[..., 1, 1]) and not bool(pred.mask[..., 6, 5])
    # A hole inside a constant region takes that region's value; valid pixels are untouched.
    torch.testing.assert_close(pred.depth, depth)


def test_fill_depth_holes_reaches_across_a_large_gap() -> None:
    depth = torch.zeros(1, 1, 9, 9)
    depth[..., 0, 0] = 5.0
    filled = fill_depth_holes(depth, depth > 0)
    torch.testing.assert_close(filled, torch.full_like(depth, 5.0))


def test_identity_follows_the_content() -> None:
    a = GivenDepth(torch.ones(1, 1, 4, 4), fov_deg=60.0)
    b = GivenDepth(torch.ones(1, 1, 4, 4), fov_deg=60.0)
    c = GivenDepth(torch.ones(1, 1, 4, 4), fov_deg=61.0)
    assert a.identity == b.identity != c.identity
    assert a.identity.startswith("given@v")
