"""Property tests of PhysicsRelight on small images of every supported kind (hypothesis).

Each example builds a cheap scene (a tilted plane: depth, normals, albedo, shading in closed form)
so the transform runs without estimators, in about a millisecond at these sizes, from 1 x 1 up.
Estimation refuses images below 16 pixels a side; that is checked separately.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from physlit_aug.estimators.api import MIN_IMAGE_SIDE
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.transforms import PhysicsRelight

KINDS = ("float32 (3,H,W)", "float32 (B,3,H,W)", "uint8 (3,H,W)", "uint8 (B,3,H,W)",
         "numpy uint8 (H,W,3)", "PIL RGB", "PIL L", "PIL RGBA")
CONTENTS = ("noise", "smooth", "black", "white")
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
# One transform for the refusal test: its decomposer's weights load once, not per example.
_ESTIMATING = PhysicsRelight(seed=0)


def _plane_scene(batch: int, height: int, width: int, tilt: float) -> SceneEstimate:
    """A plane ``n . p = -3`` in front of a narrow camera (``f = 2 max(H, W)``, so it faces the
    camera at every pixel), with its depth and normals exact."""
    focal = 2.0 * max(height, width)
    K = torch.tensor([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2],
                      [0.0, 0.0, 1.0]]).expand(batch, 3, 3).clone()
    normal = torch.tensor([0.3 * tilt, -0.5 * tilt, -1.0])
    normal = normal / normal.norm()
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                          torch.arange(width, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(u - K[0, 0, 2]) / K[0, 0, 0], (v - K[0, 1, 2]) / K[0, 1, 1],
                        torch.ones_like(u)])
    depth = -3.0 / (normal @ rays.view(3, -1)).view(1, 1, height, width)  # n . (z r) = -3
    shading = (0.4 + 0.5 * (v / max(height - 1, 1)))[None, None]
    return SceneEstimate(depth=depth.expand(batch, 1, height, width).contiguous(),
                         normals=normal.view(1, 3, 1, 1).expand(batch, 3, height, width).clone(),
                         albedo=torch.full((batch, 3, height, width), 0.6),
                         shading=shading.expand(batch, 1, height, width).contiguous(), K=K)


def _pixels(content: str, shape: tuple[int, ...], seed: int) -> np.ndarray:
    """Float pixels in [0, 1] of ``shape`` (the last axis is the width)."""
    if content == "black":
        return np.zeros(shape, dtype=np.float32)
    if content == "white":
        return np.ones(shape, dtype=np.float32)
    rng = np.random.default_rng(seed)
    if content == "noise":
        return rng.random(shape, dtype=np.float32)
    ramp = np.linspace(0.1, 0.9, shape[-1], dtype=np.float32)
    return np.broadcast_to(ramp, shape) * rng.uniform(0.5, 1.0, (*shape[:-1], 1)).astype(np.float32)


def _image(kind: str, content: str, batch: int, height: int, width: int, seed: int) -> Any:
    if kind.startswith(("float32", "uint8")):
        shape = (batch, 3, height, width) if "(B" in kind else (3, height, width)
        pixels = torch.from_numpy(np.ascontiguousarray(_pixels(content, shape, seed)))
        return (pixels * 255).round().to(torch.uint8) if kind.startswith("uint8") else pixels
    hwc = (_pixels(content, (height, width, 3), seed) * 255).round().astype(np.uint8)
    if kind.startswith("numpy"):
        return hwc
    return Image.fromarray(hwc, mode="RGB").convert(kind.split()[1])


def _batch_of(kind: str, batch: int) -> int:
    return batch if "(B" in kind else 1


def _check_same_form(image: Any, out: Any) -> None:
    assert type(out) is type(image)
    if isinstance(image, torch.Tensor):
        assert out.shape == image.shape and out.dtype == image.dtype
        assert out.device == image.device
        values = out.double()
        if image.dtype == torch.uint8:
            values = values / 255
    elif isinstance(image, np.ndarray):
        assert out.shape == image.shape and out.dtype == image.dtype
        values = torch.from_numpy(out.astype(np.float64) / 255)
    else:
        assert out.mode == image.mode and out.size == image.size
        values = torch.from_numpy(np.asarray(out).astype(np.float64) / 255)
    assert bool(torch.isfinite(values).all())
    assert 0.0 <= float(values.min()) and float(values.max()) <= 1.0


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return np.array_equal(np.asarray(a), np.asarray(b))


def _sample(image: Any, index: int) -> np.ndarray:
    """Sample ``index`` of an image as a float array (channel layout as given)."""
    if isinstance(image, torch.Tensor):
        batch = image if image.ndim == 4 else image[None]
        return batch[index].double().numpy()
    return np.asarray(image).astype(np.float64)


CASES = dict(kind=st.sampled_from(KINDS), content=st.sampled_from(CONTENTS),
             height=st.integers(1, 40), width=st.integers(1, 40), batch=st.integers(2, 3),
             severity=st.integers(1, 5), p=st.floats(0.0, 1.0), seed=st.integers(0, 2**40),
             shadows=st.booleans(), tilt=st.floats(-1.0, 1.0))


@settings(FAST, max_examples=650)
@given(**CASES)
def test_output_is_valid_same_form_and_replays(kind: str, content: str, height: int, width: int,
                                               batch: int, severity: int, p: float, seed: int,
                                               shadows: bool, tilt: float) -> None:
    image = _image(kind, content, batch, height, width, seed)
    scene = _plane_scene(_batch_of(kind, batch), height, width, tilt)
    t = PhysicsRelight(severity=severity, p=p, seed=seed, shadows=shadows)
    out = t(image, scene=scene)
    _check_same_form(image, out)
    params = t.last_params
    assert params is not None and params.batch_size == _batch_of(kind, batch)
    # Samples the per-sample p left alone come back unchanged.
    for index in torch.nonzero(~params.applied).flatten().tolist():
        np.testing.assert_array_equal(_sample(out, index), _sample(image, index))
    # A replay (through the context kept for this scene) renders the same.
    assert _equal(t(image, params=params, scene=scene), out)


@settings(FAST, max_examples=150)
@given(**CASES)
def test_the_same_seed_gives_the_same_output(kind: str, content: str, height: int, width: int,
                                             batch: int, severity: int, p: float, seed: int,
                                             shadows: bool, tilt: float) -> None:
    image = _image(kind, content, batch, height, width, seed)
    scene = _plane_scene(_batch_of(kind, batch), height, width, tilt)
    outs = [PhysicsRelight(severity=severity, p=p, seed=seed, shadows=shadows)(image, scene=scene)
            for _ in range(2)]
    assert _equal(outs[0], outs[1])


@settings(FAST, max_examples=1000)
@given(height=st.integers(1, MIN_IMAGE_SIDE - 1), width=st.integers(1, 40),
       uint8=st.booleans(), transpose=st.booleans(), seed=st.integers(0, 2**31))
def test_estimation_refuses_images_below_16_pixels_clearly(height: int, width: int,
                                                          uint8: bool, transpose: bool,
                                                          seed: int) -> None:
    if transpose:
        height, width = width, height
    image = torch.rand(3, height, width, generator=torch.Generator().manual_seed(seed))
    if uint8:
        image = (image * 255).to(torch.uint8)
    depth = torch.full((1, height, width), 2.0)
    with pytest.raises(ValueError, match=f"{height}x{width} pixels.*at least {MIN_IMAGE_SIDE}"):
        _ESTIMATING(image, depth=depth)


def test_the_docs_state_the_small_image_rule() -> None:
    from physlit_aug.estimators import api

    assert "smaller than 16 pixels on a side are refused" in " ".join(
        (api.__doc__ or "").split())
    assert "Images smaller than 16 pixels on a side are refused when the scene is estimated" in \
        " ".join((PhysicsRelight.__doc__ or "").split())
    assert MIN_IMAGE_SIDE == 16


@settings(FAST, max_examples=80)
@given(height=st.integers(1, 40), width=st.integers(1, 40), batch=st.integers(1, 3),
       severity=st.integers(1, 5), seed=st.integers(0, 2**31), tilt=st.floats(-1.0, 1.0))
def test_float64_batches_stay_float64_and_match_float32(height: int, width: int, batch: int,
                                                       severity: int, seed: int,
                                                       tilt: float) -> None:
    image = torch.from_numpy(_pixels("noise", (batch, 3, height, width), seed))
    scene = _plane_scene(batch, height, width, tilt)
    out32 = PhysicsRelight(severity=severity, seed=seed)(image, scene=scene)
    out64 = PhysicsRelight(severity=severity, seed=seed)(image.double(), scene=scene)
    assert out64.dtype == torch.float64 and out64.shape == image.shape
    assert bool(torch.isfinite(out64).all())
    assert 0.0 <= float(out64.min()) and float(out64.max()) <= 1.0
    # Same draw, same physics: the two precisions agree to float32 rounding (amplified by
    # the least-squares lighting fit, hence the loose tolerance).
    assert float((out64 - out32.double()).abs().max()) < 2e-2
