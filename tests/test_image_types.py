"""to_batch / from_batch: every supported input comes back in its own type, dtype and layout."""

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug.image_types import from_batch, to_batch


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
    image = _inputs()[index]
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
