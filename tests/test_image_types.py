"""to_batch / from_batch / read_image: every supported input comes back in its own type, dtype and
layout; what real pipelines feed (low-precision floats, resize overshoot, channels-last, grey,
16-bit, EXIF, broken files) is accepted or refused by name."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug.checks import IMAGE_RANGE_TOLERANCE
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.image_types import (
    UnreadableImageError,
    from_batch,
    read_image,
    to_batch,
    to_float,
)
from physlit_aug.transforms import PhysicsRelight


def _inputs() -> list[object]:
    gen = np.random.default_rng(0)
    rgb = gen.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    return [
        torch.from_numpy(rgb).permute(2, 0, 1).contiguous(),  # (3,H,W) uint8
        torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0,  # (1,3,H,W) float
        rgb, rgb.astype(np.float32) / 255.0, rgb[:, :, 0],  # HWC uint8, HWC float, HW
        np.concatenate([rgb, rgb[:, :, :1]], axis=2),  # HWC RGBA
        Image.fromarray(rgb), Image.fromarray(rgb[:, :, 0]),  # PIL RGB, L
    ]


@pytest.mark.parametrize("index", range(8))
def test_round_trip_is_exact_and_keeps_the_form(index: int) -> None:
    image: Any = _inputs()[index]
    rgb, alpha, fmt = to_batch("image", image)
    assert rgb.shape[:2] == (1, 3) and rgb.dtype == torch.float32
    back = from_batch(rgb, alpha, fmt)
    assert type(back) is type(image)
    if isinstance(image, Image.Image):
        assert back.mode == image.mode
        np.testing.assert_array_equal(np.array(back), np.array(image))
    elif isinstance(image, np.ndarray):
        assert back.dtype == image.dtype and back.shape == image.shape
        np.testing.assert_allclose(back, image, atol=1e-6)
    else:
        assert isinstance(image, torch.Tensor)
        assert back.dtype == image.dtype and back.shape == image.shape
        torch.testing.assert_close(back, image, atol=1e-6, rtol=0)


def test_from_batch_leaves_its_input_untouched() -> None:
    rgb, alpha, fmt = to_batch("image", _inputs()[0])
    rgb = rgb * 1.2 - 0.1  # out of range on both sides: clamped in the output only
    before = rgb.clone()
    out = from_batch(rgb, alpha, fmt)
    assert torch.equal(rgb, before)
    assert out.dtype == torch.uint8 and int(out.min()) == 0 and int(out.max()) == 255


# --- what real pipelines feed (issue 28) ----------------------------------------------------------

def _fast_transform(severity: int = 3) -> PhysicsRelight:
    return PhysicsRelight(severity=severity, seed=0,
                          intrinsics=RetinexDecomposer(iterations=3, levels=1))


def _ramp_depth(batch: int = 1, size: int = 24) -> torch.Tensor:
    return torch.linspace(2.0, 4.0, size)[:, None].expand(batch, 1, size, size).clone()


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision_floats_are_computed_in_float32_and_returned_in_their_dtype(
        dtype: torch.dtype) -> None:
    image = (0.1 + 0.8 * torch.rand(2, 3, 24, 24, generator=torch.Generator().manual_seed(0)))
    image = image.to(dtype)
    out = _fast_transform()(image, depth=_ramp_depth(2))
    assert out.dtype == dtype and out.shape == image.shape
    reference = _fast_transform()(image.float(), depth=_ramp_depth(2))
    # the same computation in float32: only the final rounding to the input dtype differs
    step = 2.0 ** -8 if dtype == torch.float16 else 2.0 ** -7
    assert float((out.float() - reference).abs().max()) <= step
    assert not torch.equal(out.float(), image.float())


def test_values_within_the_tolerance_are_clipped_and_beyond_it_name_the_items() -> None:
    base = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    # a real bicubic upsampling overshoots [0, 1]; within the tolerance it is accepted and clipped
    resized = torch.nn.functional.interpolate(base.round(), size=(48, 48), mode="bicubic",
                                              align_corners=False)
    resized = resized.clamp(-IMAGE_RANGE_TOLERANCE, 1 + IMAGE_RANGE_TOLERANCE)
    assert float(resized.min()) < 0.0 and float(resized.max()) > 1.0
    checked = to_float("image", resized)
    assert float(checked.min()) == 0.0 and float(checked.max()) == 1.0
    assert torch.equal(to_float("image", torch.full((1, 3, 4, 4), 1 + 1e-7)),
                       torch.ones(1, 3, 4, 4))
    batch = torch.full((4, 3, 8, 8), 0.5)
    batch[2, 1, 3, 3] = 1.0 + 2 * IMAGE_RANGE_TOLERANCE
    batch[0, 0, 0, 0] = -0.25
    with pytest.raises(ValueError, match=r"image items 0, 2: values must lie in \[0, 1\] "
                                         r"\(within 0.01.*got min -0.25, max 1.01999998"):
        to_float("image", batch)
    batch = torch.full((4, 3, 8, 8), 0.5)
    batch[3, 2, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="image item 3 contains 1 NaN/Inf"):
        to_float("image", batch)
    with pytest.raises(ValueError, match="image item 1 contains 1 NaN/Inf"):
        _fast_transform()(batch[2:], depth=_ramp_depth(2, 8))


@pytest.mark.parametrize("shape", [(24, 24, 3), (2, 24, 24, 3), (24, 32, 4), (2, 16, 16, 1)])
def test_channels_last_tensors_are_named_with_the_permute_to_use(shape: tuple[int, ...]) -> None:
    order = "2, 0, 1" if len(shape) == 3 else "0, 3, 1, 2"
    with pytest.raises(ValueError, match=rf"looks channels-last.*image.permute\({order}\)"):
        _fast_transform()(torch.rand(shape), depth=_ramp_depth())
    with pytest.raises(ValueError, match="1, 3 or 4 channels, got 5"):
        to_batch("image", torch.rand(5, 24, 24))


def test_grayscale_stays_grey_through_a_colour_temperature_draw() -> None:
    transform = _fast_transform(severity=5)
    grey = torch.rand(1, 24, 24, generator=torch.Generator().manual_seed(1)) * 0.8 + 0.1
    for image in (grey, grey.expand(3, -1, -1).clone()):
        out = transform(image, depth=_ramp_depth())
        assert out.shape == image.shape
        assert transform.last_params is not None
        assert float(transform.last_params.mired_shift.abs().max()) > 0  # a tint was drawn
        if out.shape[0] == 3:
            assert torch.equal(out[0], out[1]) and torch.equal(out[1], out[2])
        assert not torch.equal(out, image)
    colour = torch.rand(3, 24, 24, generator=torch.Generator().manual_seed(2))
    batch = torch.stack([grey.expand(3, -1, -1), colour])
    out = transform(batch, depth=_ramp_depth(2))
    assert torch.equal(out[0, 0], out[0, 2]) and not torch.equal(out[1, 0], out[1, 2])


@pytest.mark.parametrize("mode", ["LA", "I;16", "I", "F"])
def test_pil_modes_round_trip(mode: str) -> None:
    gen = np.random.default_rng(0)
    if mode == "LA":
        image = Image.fromarray(gen.integers(0, 256, (5, 7, 2), dtype=np.uint8), "LA")
    elif mode == "F":
        image = Image.fromarray(gen.random((5, 7)).astype(np.float32), "F")
    else:
        values = gen.integers(0, 65536, (5, 7))
        image = Image.fromarray(values.astype(np.uint16 if mode == "I;16" else np.int32))
        assert image.mode == mode
    rgb, alpha, fmt = to_batch("image", image)
    assert (alpha is not None) == (mode == "LA")
    back = from_batch(rgb, alpha, fmt)
    assert back.mode == mode
    np.testing.assert_allclose(np.asarray(back, dtype=np.float64),
                               np.asarray(image, dtype=np.float64), atol=1e-6)
    with pytest.raises(ValueError, match="PIL mode 'P' is not supported"):
        to_batch("image", image.convert("L").convert("P"))


def test_uint16_arrays_and_tensors_keep_their_16_bits() -> None:
    values = np.random.default_rng(0).integers(0, 65536, (6, 5, 3)).astype(np.uint16)
    rgb, alpha, fmt = to_batch("image", values)
    assert fmt.bit_depth == 16
    np.testing.assert_array_equal(from_batch(rgb, alpha, fmt), values)
    tensor = torch.from_numpy(values.astype(np.int32)).permute(2, 0, 1).to(torch.uint16)
    rgb, alpha, fmt = to_batch("image", tensor)
    assert torch.equal(from_batch(rgb, alpha, fmt), tensor)
    assert to_batch("image", values.astype(np.uint8))[2].bit_depth == 8


# --- reading files --------------------------------------------------------------------------------

def test_16bit_png_is_read_with_its_16_bits(tmp_path: Path) -> None:
    import cv2

    gen = np.random.default_rng(0)
    grey = (np.linspace(0, 65535, 40)[None, :].repeat(30, 0)).round().astype(np.uint16)
    Image.fromarray(grey).save(tmp_path / "grey16.png")
    rgb, alpha, fmt = read_image(tmp_path / "grey16.png")
    assert alpha is None and fmt.bit_depth == 16 and fmt.grayscale == (True,)
    np.testing.assert_allclose(rgb[0, 0].numpy() * 65535, grey, atol=0.02)  # not all white
    colour = gen.integers(0, 65536, (30, 40, 4)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "rgba16.png"), colour[:, :, [2, 1, 0, 3]])
    cv2.imwrite(str(tmp_path / "rgb16.tif"), colour[:, :, [2, 1, 0]])
    for name, channels in (("rgba16.png", 4), ("rgb16.tif", 3)):
        rgb, alpha, fmt = read_image(tmp_path / name)
        assert fmt.bit_depth == 16 and (alpha is not None) == (channels == 4)
        np.testing.assert_allclose(rgb[0].permute(1, 2, 0).numpy() * 65535, colour[:, :, :3],
                                   atol=0.02)  # all 16 bits (PIL alone keeps the top 8)
        if alpha is not None:
            np.testing.assert_allclose(alpha[0, 0].numpy() * 65535, colour[:, :, 3], atol=0.02)


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_exif_orientation_is_applied(tmp_path: Path, orientation: int) -> None:
    # a photo stored sideways: the left half bright; the EXIF tag says how to turn it upright
    stored = np.zeros((20, 32, 3), dtype=np.uint8)
    stored[:, :16] = 255
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(stored).save(tmp_path / "photo.jpg", exif=exif, quality=95)
    rgb, _, _ = read_image(tmp_path / "photo.jpg")
    upright = {1: stored, 3: stored[::-1, ::-1], 6: np.rot90(stored, -1),
               8: np.rot90(stored, 1)}[orientation]
    assert rgb.shape[-2:] == upright.shape[:2]
    np.testing.assert_allclose(rgb[0, 0].numpy() * 255, upright[:, :, 0], atol=40)


def test_unreadable_files_are_named_with_the_reason(tmp_path: Path) -> None:
    Image.fromarray(np.zeros((20, 20, 3), dtype=np.uint8)).save(tmp_path / "good.jpg")
    data = (tmp_path / "good.jpg").read_bytes()
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.jpg").write_text("not an image")
    (tmp_path / "loop.png").symlink_to("loop.png")
    cases = {"empty.png": "empty", "cut.jpg": "(?i)truncated", "text.jpg": "cannot identify",
             "loop.png": "symbolic links"}
    for name, reason in cases.items():
        with pytest.raises(UnreadableImageError, match=reason) as caught:
            read_image(tmp_path / name)
        assert caught.value.path == tmp_path / name and str(tmp_path / name) in str(caught.value)
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "missing.png")
