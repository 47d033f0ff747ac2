"""Fuzz tests (hypothesis) of the input checks: random shapes, dtypes, value ranges and NaN
positions through ``to_batch`` and ``PhysicsRelight``, random damage to image files through
``read_image``. Every input is either accepted (same shape and dtype out, values in range) or
refused with a ``ValueError``/``TypeError`` that says why and, in a batch, names the bad item;
nothing else ever escapes."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from physlit_aug.checks import IMAGE_RANGE_TOLERANCE
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.image_types import UnreadableImageError, from_batch, read_image, to_batch
from physlit_aug.transforms import PhysicsRelight

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
DTYPES = (torch.uint8, torch.uint16, *FLOAT_DTYPES)
RANGES = ("unit", "tolerated", "beyond")
"""Where the values of a float image lie: in [0, 1]; up to the tolerance outside it; past it."""

_TRANSFORM = PhysicsRelight(severity=4, seed=0, intrinsics=RetinexDecomposer(iterations=2,
                                                                              levels=1))


@st.composite
def images(draw: st.DrawFn) -> tuple[torch.Tensor, set[int], str]:
    """A channels-first tensor image, the batch items made bad, and its value range."""
    batch = draw(st.one_of(st.none(), st.integers(1, 3)))
    channels = draw(st.sampled_from((1, 3, 4)))
    height, width = draw(st.integers(16, 28)), draw(st.integers(16, 28))
    dtype = draw(st.sampled_from(DTYPES))
    seed = draw(st.integers(0, 2**31 - 1))
    shape = (channels, height, width) if batch is None else (batch, channels, height, width)
    gen = torch.Generator().manual_seed(seed)
    if not dtype.is_floating_point:
        top = 255 if dtype == torch.uint8 else 65535
        return torch.randint(0, top + 1, shape, generator=gen).to(dtype), set(), "unit"
    image = torch.rand(shape, generator=gen, dtype=torch.float64)
    value_range = draw(st.sampled_from(RANGES))
    items = range(batch or 1)
    bad = set(draw(st.lists(st.sampled_from(list(items)), max_size=2, unique=True)))
    if value_range != "unit":
        # stretch the chosen items just inside or clearly outside [0, 1]
        margin = (0.9 * IMAGE_RANGE_TOLERANCE if value_range == "tolerated"
                  else draw(st.floats(3 * IMAGE_RANGE_TOLERANCE, 5.0)))
        stretched = image * (1 + 2 * margin) - margin
        for item in (bad if value_range == "beyond" else items):
            if batch is None:
                image = stretched
            else:
                image[item] = stretched[item]
            if value_range == "beyond":  # at least one value surely past the tolerance
                (image if batch is None else image[item]).view(-1)[0] = 1.0 + margin
    if draw(st.booleans()) and bad:  # NaN / Inf at random positions of the bad items
        value = draw(st.sampled_from((float("nan"), float("inf"), -float("inf"))))
        for item in bad:
            flat = (image if batch is None else image[item]).view(-1)
            flat[draw(st.integers(0, flat.numel() - 1))] = value
        value_range = "nonfinite"
    elif value_range == "unit":
        bad = set()
    if value_range == "tolerated":
        bad = set()
    return image.to(dtype), bad, value_range


def _check_outcome(image: torch.Tensor, bad: set[int], value_range: str, run: object) -> None:
    batched = image.ndim == 4
    if value_range in ("beyond", "nonfinite") and bad:
        with pytest.raises(ValueError) as caught:
            run()  # type: ignore[operator]
        message = str(caught.value)
        if batched:
            named = re.search(r"items? ([\d, ]+)", message)
            assert named is not None, message
            assert {int(i) for i in named.group(1).replace(",", " ").split()} == bad, message
        if value_range == "beyond":
            assert "values must lie in [0, 1]" in message and "got min" in message
        else:
            assert "NaN/Inf" in message
        return
    out = run()  # type: ignore[operator]
    assert isinstance(out, torch.Tensor)
    assert out.shape == image.shape and out.dtype == image.dtype
    values = out.double()
    assert bool(torch.isfinite(values).all())
    top = {torch.uint8: 255.0, torch.uint16: 65535.0}.get(image.dtype, 1.0)
    assert 0.0 <= float(values.min()) and float(values.max()) <= top


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(images())
def test_to_batch_accepts_or_names_the_bad_items(case: tuple[torch.Tensor, set[int], str]) -> None:
    image, bad, value_range = case

    def round_trip() -> torch.Tensor:
        rgb, alpha, fmt = to_batch("image", image)
        # computed in float32 (float16, bfloat16 and integers included), float64 kept
        assert rgb.dtype == (torch.float64 if image.dtype == torch.float64 else torch.float32)
        assert rgb.shape[-3] == 3
        assert 0.0 <= float(rgb.min()) and float(rgb.max()) <= 1.0
        return from_batch(rgb, alpha, fmt)

    _check_outcome(image, bad, value_range, round_trip)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(images())
def test_physics_relight_accepts_or_names_the_bad_items(
        case: tuple[torch.Tensor, set[int], str]) -> None:
    image, bad, value_range = case
    batch = image.shape[0] if image.ndim == 4 else 1
    ramp = torch.linspace(2.0, 4.0, image.shape[-2])[:, None].expand(*image.shape[-2:])
    depth = ramp.expand(batch, 1, *image.shape[-2:]).clone()
    _check_outcome(image, bad, value_range, lambda: _TRANSFORM(image, depth=depth))


@settings(max_examples=50, deadline=None)
@given(channels=st.sampled_from((1, 3, 4)), height=st.integers(1, 40), width=st.integers(1, 40),
       batch=st.one_of(st.none(), st.integers(1, 3)))
def test_channels_last_is_never_taken_for_channels_first(channels: int, height: int, width: int,
                                                         batch: int | None) -> None:
    shape = (height, width, channels) if batch is None else (batch, height, width, channels)
    image = torch.rand(shape)
    try:
        rgb, _, _ = to_batch("image", image)
    except ValueError as error:
        assert "channels-last" in str(error) or "channels" in str(error)
        return
    # accepted only where the shape is also a valid channels-first image
    assert image.shape[-3] in (1, 3, 4) and rgb.shape[-2:] == image.shape[-2:]


def _png_bytes(seed: int, mode: str) -> bytes:
    gen = np.random.default_rng(seed)
    pixels = gen.integers(0, 256, (18, 21, 4), dtype=np.uint8)
    image = Image.fromarray(pixels, "RGBA").convert(mode)
    buffer = io.BytesIO()
    jpeg = seed % 2 == 0 and mode in ("RGB", "L")
    image.save(buffer, format="JPEG" if jpeg else "PNG")
    return buffer.getvalue()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 1000), mode=st.sampled_from(("RGB", "RGBA", "L", "LA", "P")),
       cut=st.floats(0.0, 1.0), flips=st.lists(st.integers(0, 10**6), max_size=4))
def test_damaged_files_are_read_or_refused_by_name(tmp_path: Path, seed: int, mode: str,
                                                   cut: float, flips: list[int]) -> None:
    data = bytearray(_png_bytes(seed, mode))
    data = data[: int(len(data) * cut)] if cut < 0.999 else data
    for position in flips:  # flip bits anywhere in what is left
        if data:
            data[position % len(data)] ^= 0x5A
    path = tmp_path / f"damaged_{seed}.png"
    path.write_bytes(bytes(data))
    try:
        rgb, _, _ = read_image(path)
    except UnreadableImageError as error:
        assert error.path == path and str(path) in str(error) and error.reason
        return
    assert rgb.shape[:2] == (1, 3) and rgb.shape[-2:] == (18, 21)
    assert bool(torch.isfinite(rgb).all()) and 0.0 <= float(rgb.min()) <= float(rgb.max()) <= 1.0
