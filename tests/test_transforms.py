"""PhysicsRelight: types in = types out, replay, seeds, per-sample p, workers, bad input."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.lighting import identity_params
from physlit_aug.transforms import PhysicsRelight, combined_seed

FAST = RetinexDecomposer(iterations=3, levels=1)


def _transform(**kwargs: object) -> PhysicsRelight:
    kwargs.setdefault("seed", 0)
    kwargs.setdefault("intrinsics", FAST)
    return PhysicsRelight(**kwargs)  # type: ignore[arg-type]


def _image(batch: int | None = None, size: int = 24, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    shape = (3, size, size) if batch is None else (batch, 3, size, size)
    return 0.1 + 0.8 * torch.rand(shape, generator=gen)


def _depth(batch: int = 1, size: int = 24) -> torch.Tensor:
    ramp = torch.linspace(2.0, 4.0, size)[:, None].expand(size, size)
    return ramp.expand(batch, 1, size, size).clone()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8])
@pytest.mark.parametrize("batched", [False, True])
def test_tensor_in_tensor_out(dtype: torch.dtype, batched: bool) -> None:
    image = _image(batch=2 if batched else None)
    if dtype == torch.uint8:
        image = (image * 255).round().to(torch.uint8)
    else:
        image = image.to(dtype)
    out = _transform(severity=4)(image, depth=_depth(2 if batched else 1))
    assert out.shape == image.shape and out.dtype == image.dtype
    assert not torch.equal(out, image)


def test_pil_and_numpy_round_trip_their_type_and_mode() -> None:
    t = _transform(severity=3)
    array = (np.random.default_rng(0).random((24, 24, 3)) * 255).astype(np.uint8)
    for mode in ("RGB", "L", "RGBA"):
        pil = Image.fromarray(array).convert(mode)
        out = t(pil, depth=_depth())
        assert isinstance(out, Image.Image) and out.mode == mode and out.size == pil.size
    rgba = Image.fromarray(array).convert("RGBA")
    assert np.array_equal(np.asarray(t(rgba, depth=_depth()))[..., 3], np.asarray(rgba)[..., 3])
    out = t(array, depth=_depth())
    assert isinstance(out, np.ndarray) and out.shape == array.shape and out.dtype == np.uint8
    grey = array[..., 0].astype(np.float32) / 255
    out = t(grey, depth=_depth())
    assert out.shape == grey.shape and out.dtype == np.float32


def test_replay_reproduces_exactly_and_seeds_repeat() -> None:
    image = _image(batch=3)
    t = _transform(severity=3)
    first = t(image, depth=_depth(3))
    params = t.last_params
    assert params is not None and params.batch_size == 3
    torch.testing.assert_close(t(image, params=params, depth=_depth(3)), first, atol=0, rtol=0)
    again = _transform(severity=3)(image, depth=_depth(3))
    torch.testing.assert_close(again, first, atol=0, rtol=0)
    other = _transform(severity=3, seed=1)(image, depth=_depth(3))
    assert not torch.equal(other, first)


def test_identity_params_return_the_input() -> None:
    image = _image()
    out = _transform()(image, params=identity_params(1), depth=_depth())
    assert float((out - image).abs().max()) < 1e-4


def test_p_is_decided_per_sample() -> None:
    image = _image(batch=16)
    out = _transform(p=0.5, severity=3)(image, depth=_depth(16))
    same = [(out[i] == image[i]).all().item() for i in range(16)]
    assert 0 < sum(same) < 16
    none = _transform(p=0.0)(image, depth=_depth(16))
    assert torch.equal(none, image)


def test_params_halves_are_separate() -> None:
    t = _transform(severity=2)
    image = _image(batch=2)
    scene = t.estimate_scene(image, _depth(2))
    params = t.make_params(scene)
    out = t.transform(image, scene, params)
    assert out.shape == image.shape
    off = replace(params, applied=torch.zeros(2, dtype=torch.bool))
    assert torch.equal(t.transform(image, scene, off), image)
    with pytest.raises(ValueError, match="params has batch size 2, image has 1"):
        t.transform(image[:1], scene.select(0), params)


class _Images(torch.utils.data.Dataset):
    def __init__(self, transform: PhysicsRelight) -> None:
        self.transform = transform

    def __len__(self) -> int:
        return 8

    def __getitem__(self, index: int) -> torch.Tensor:
        return self.transform(_image(size=16, seed=0), depth=_depth(size=16))


def _epoch(seed: int) -> torch.Tensor:
    loader = torch.utils.data.DataLoader(_Images(_transform(severity=3)), batch_size=1,
                                         num_workers=2,
                                         generator=torch.Generator().manual_seed(seed))
    return torch.cat(list(loader))


def test_dataloader_workers_draw_distinct_reproducible_streams() -> None:
    first, second = _epoch(0), _epoch(0)
    torch.testing.assert_close(first, second, atol=0, rtol=0)
    # items 0 and 1 go to different workers; with a shared stream they would be identical
    assert not torch.equal(first[0], first[1])
    assert combined_seed(5, None) == 5 and combined_seed(5, 1) != combined_seed(5, 2)


@pytest.mark.parametrize(
    ("image", "error", "message"),
    [
        (torch.full((3, 24, 24), float("nan")), ValueError, "NaN"),
        (torch.full((3, 24, 24), 2.0), ValueError, "<= 1.0"),
        (torch.rand(5, 24, 24), ValueError, "1, 3 or 4 channels"),
        (torch.rand(24, 24), ValueError, "shape"),
        (torch.randint(0, 9, (3, 24, 24)), TypeError, "uint8 or floating point"),
        ([[0.5]], TypeError, "torch.Tensor, PIL.Image or numpy.ndarray"),
        (torch.rand(3, 8, 8), ValueError, "at least 16"),
    ],
)
def test_bad_images_are_named(image: object, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        _transform()(image, depth=torch.full((1, 8, 8), 2.0))


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="severity"):
        PhysicsRelight(severity=7)
    with pytest.raises(ValueError, match="p must be"):
        PhysicsRelight(p=1.5)
    with pytest.raises(TypeError, match="seed"):
        PhysicsRelight(seed="0")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="params must be RelightParams"):
        _transform()(_image(), params={"stops": 1}, depth=_depth())  # type: ignore[arg-type]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(height=st.integers(16, 40), width=st.integers(16, 40), seed=st.integers(0, 2**31),
       severity=st.integers(1, 5), uint8=st.booleans())
def test_property_finite_in_range_same_type_deterministic(height: int, width: int, seed: int,
                                                          severity: int, uint8: bool) -> None:
    gen = torch.Generator().manual_seed(seed)
    image = torch.rand(3, height, width, generator=gen)
    if uint8:
        image = (image * 255).to(torch.uint8)
    depth = 1.0 + 4.0 * torch.rand(1, height, width, generator=gen)
    out = _transform(severity=severity, seed=seed)(image, depth=depth)
    assert out.shape == image.shape and out.dtype == image.dtype
    if not uint8:
        assert bool(torch.isfinite(out).all()) and 0.0 <= float(out.min()) <= float(out.max()) <= 1
    again = _transform(severity=severity, seed=seed)(image, depth=depth)
    assert torch.equal(out, again)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_in_cuda_out() -> None:
    image = _image(batch=2).cuda()
    out = _transform()(image, depth=_depth(2).cuda())
    assert out.device.type == "cuda" and out.shape == image.shape
