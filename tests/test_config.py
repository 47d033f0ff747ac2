"""One validated configuration: the transform and every adapter refuse a bad argument alike."""

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

from physlit_aug.config import ConfigError, RelightConfig
from physlit_aug.transforms import PhysicsRelight


def _makers() -> dict[str, Callable[..., Any]]:
    from physlit_aug.adapters import albumentations, kornia, torchvision

    return {"core": PhysicsRelight, "torchvision": torchvision.PhysicsRelight,
            "albumentations": albumentations.PhysicsRelight, "kornia": kornia.PhysicsRelight}


BAD: list[tuple[dict[str, Any], str]] = [
    ({"severity": 0}, "severity must be an integer in 1..5, got 0"),
    ({"severity": 2.5}, "severity must be an integer in 1..5, got 2.5"),
    ({"severity": True}, "severity must be an integer in 1..5, got True"),
    ({"p": 1.5}, r"p must be a number in \[0, 1\], got 1.5"),
    ({"p": "0.5"}, r"p must be a number in \[0, 1\], got '0.5'"),
    ({"fov_deg": 0.0}, r"fov_deg must be in \[1, 179\] degrees, got 0.0"),
    ({"shadows": "yes"}, "shadows must be a bool, got 'yes'"),
    ({"max_side": 8}, "max_side must be an integer >= 16, got 8"),
    ({"auto_exposure": 1}, "auto_exposure must be a bool, got 1"),
    ({"fit_smoothness": float("nan")}, "fit_smoothness must be a finite number >= 0, got nan"),
    ({"compiled": "yes"}, "compiled must be a bool, got 'yes'"),
    ({"depth": np.ones((4, 4))}, "not an array: pass per-image depth with the image"),
    ({"intrinsics": 3}, "intrinsics: expected an estimator name"),
]


@pytest.mark.parametrize("kwargs, message", BAD)
def test_every_entry_point_refuses_a_bad_argument_with_the_same_message(
        kwargs: dict[str, Any], message: str) -> None:
    for name, make in _makers().items():
        with pytest.raises(ConfigError, match=message) as caught:
            make(**kwargs)
        # Both built-in kinds: code that caught either keeps working.
        assert isinstance(caught.value, ValueError) and isinstance(caught.value, TypeError), name


def test_depth_holes_is_refused_alike_by_the_adapters_that_take_it() -> None:
    makers = _makers()
    for name in ("torchvision", "albumentations"):  # the adapters with a depth input
        with pytest.raises(ConfigError, match="depth_holes must be one of"):
            makers[name](depth_holes="zero")


def test_valid_arguments_reach_the_core_transform_unchanged() -> None:
    config = RelightConfig(severity=4, p=1, seed=3, fov_deg=70, max_side=64, shadows=False,
                           fit_smoothness=0, compiled=False)
    assert isinstance(config.p, float) and isinstance(config.fit_smoothness, float)
    t = PhysicsRelight.from_config(config)
    assert (t.severity, t.p, t.seed, t.fov_deg, t.max_side, t.shadows, t.fit_smoothness) == (
        4, 1.0, 3, 70.0, 64, False, 0.0)
    assert t.config == config
    makers = _makers()
    tv = makers["torchvision"](severity=4, seed=3, max_side=64)
    assert tv.relight.config == RelightConfig(severity=4, seed=3, max_side=64)
    alb = makers["albumentations"](severity=4, max_side=64, p=0.25)
    assert alb.p == 0.25 and alb._relight.config.max_side == 64
    with pytest.raises(ConfigError, match="severity"):
        config.replace(severity=9)  # a copy is validated again


def test_a_seed_of_none_is_drawn_once() -> None:
    torch.manual_seed(0)
    t = PhysicsRelight(seed=None)
    assert isinstance(t.seed, int) and t.config.seed == t.seed
    flipped = not t.auto_exposure
    t.auto_exposure = flipped  # the config is read from the attributes, never a stale copy
    assert t.config.auto_exposure is flipped
