"""The kornia adapter inside kornia's real containers: pass-through of masks, boxes and
keypoints, kornia's gate and flags, replay, and the same image as the core transform."""

import pytest
import torch

kornia = pytest.importorskip("kornia")
import kornia.augmentation as K  # noqa: E402

from physlit_aug.adapters.kornia import PhysicsRelight  # noqa: E402
from physlit_aug.estimators.retinex import RetinexDecomposer  # noqa: E402
from physlit_aug.lighting.sampling import DRAWS  # noqa: E402

FAST = RetinexDecomposer(iterations=3, levels=1)


def _images(batch: int = 3, size: int = 32, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return 0.1 + 0.8 * torch.rand(batch, 3, size, size, generator=gen)


def _aug(**kwargs: object) -> PhysicsRelight:
    kwargs.setdefault("intrinsics", FAST)
    kwargs.setdefault("severity", 4)
    kwargs.setdefault("p", 1.0)
    return PhysicsRelight(**kwargs)  # type: ignore[arg-type]


def test_in_augmentation_sequential_masks_boxes_keypoints_pass_untouched() -> None:
    torch.manual_seed(0)
    aug = _aug()
    pipeline = K.AugmentationSequential(aug, data_keys=["input", "mask", "bbox_xyxy",
                                                        "keypoints"])
    images = _images()
    masks = (torch.rand(3, 1, 32, 32) > 0.5).float()
    boxes = torch.tensor([[[2.0, 3.0, 20.0, 25.0]]]).expand(3, 1, 4).clone()
    keypoints = torch.tensor([[[5.0, 7.0], [10.0, 12.0]]]).expand(3, 2, 2).clone()
    out, out_masks, out_boxes, out_keypoints = pipeline(images, masks, boxes, keypoints)
    assert out.shape == images.shape and out.dtype == images.dtype
    assert float((out - images).abs().amax(dim=(1, 2, 3)).min()) > 1e-3  # every sample relit
    assert bool(((out >= 0) & (out <= 1)).all())
    torch.testing.assert_close(out_masks, masks, rtol=0, atol=0)
    torch.testing.assert_close(out_boxes, boxes, rtol=0, atol=0)
    torch.testing.assert_close(out_keypoints, keypoints, rtol=0, atol=0)
    # Replay through the container: the same parameters give the same images, exactly.
    again = pipeline(images, masks, boxes, keypoints, params=pipeline._params)[0]
    assert torch.equal(again, out)
    # A different global seed draws different lights.
    torch.manual_seed(1)
    assert not torch.equal(pipeline(images, masks, boxes, keypoints)[0], out)


def test_the_image_is_the_core_transforms_with_the_same_lights() -> None:
    torch.manual_seed(0)
    aug = _aug()
    images = _images()
    out = aug(images)
    params = aug.last_params
    assert params is not None and params.batch_size == 3
    core = aug.relight
    expected = core(images, params=params, scene=core.estimate_scene(images))
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)


def test_a_sample_of_a_batch_is_its_one_image_call_with_the_same_numbers() -> None:
    torch.manual_seed(0)
    aug = _aug()
    images = _images(batch=4)
    out = aug(images)
    uniforms = aug._params["relight_uniforms"]
    assert uniforms.shape == (4, DRAWS)
    for i in (0, 3):
        single = aug(images[i : i + 1], params={**aug._params,
                                                 "relight_uniforms": uniforms[i : i + 1],
                                                 "batch_prob": aug._params["batch_prob"][i:i + 1]})
        # Equal up to float rounding, which depends on the batch size (batched matrix products
        # in the fitting and in the fallback's low-pass): far below one 8-bit step.
        torch.testing.assert_close(single, out[i : i + 1], rtol=0, atol=1e-5)


def test_kornias_gate_same_on_batch_and_keepdim() -> None:
    images = _images(batch=6)
    torch.manual_seed(0)
    aug = _aug(p=0.5)
    out = aug(images)
    skipped = aug._params["batch_prob"] <= 0.5
    assert 0 < int(skipped.sum()) < 6  # this seed skips some and relights others
    assert torch.equal(out[skipped], images[skipped])
    assert bool(((out[~skipped] - images[~skipped]).abs().amax(dim=(1, 2, 3)) > 1e-3).all())
    assert torch.equal(aug.last_params.applied.cpu(), ~skipped.cpu())  # type: ignore[union-attr]
    assert torch.equal(_aug(p=0.0)(images), images)
    same = _aug(same_on_batch=True)
    same(images)
    rows = same._params["relight_uniforms"]
    assert torch.equal(rows, rows[:1].expand_as(rows))
    one = _aug(keepdim=True)(images[0])
    assert one.shape == images[0].shape


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_batch_gives_the_cpu_image_for_the_same_numbers() -> None:
    torch.manual_seed(0)
    aug = _aug()
    images = _images(batch=4)
    out = aug(images)
    cuda = aug(images.cuda(), params=aug._params)
    assert cuda.device.type == "cuda"
    torch.testing.assert_close(cuda.cpu(), out, rtol=0, atol=2e-3)
