"""torchvision v2 adapter inside the real ``v2.Compose``: pass-through, alignment, types, replay."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from PIL import Image
from torchvision import tv_tensors
from torchvision.transforms import InterpolationMode, v2

from physlit_aug.adapters.torchvision import Depth, PhysicsRelight, depth_batch, resample_depth
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.transforms import PhysicsRelight as CorePhysicsRelight

FAST = RetinexDecomposer(iterations=3, levels=1)
H, W = 32, 40


def _relight(**kwargs: Any) -> PhysicsRelight:
    kwargs.setdefault("seed", 0)
    kwargs.setdefault("intrinsics", FAST)
    kwargs.setdefault("severity", 4)
    return PhysicsRelight(**kwargs)


def _uint8_image(batch: int | None = None, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    shape = (3, H, W) if batch is None else (batch, 3, H, W)
    return torch.randint(30, 220, shape, generator=gen, dtype=torch.uint8)


def _ramp_depth() -> torch.Tensor:
    """Near on the left, far on the right: a flip changes it (and the scene's geometry)."""
    return torch.linspace(1.5, 5.0, W).expand(1, H, W).clone()


def _sample() -> dict[str, Any]:
    mask = torch.zeros(H, W, dtype=torch.uint8)
    mask[5:20, 3:15] = 1
    mask[22:30, 25:38] = 2
    return {
        "image": tv_tensors.Image(_uint8_image()),
        "mask": tv_tensors.Mask(mask),
        "boxes": tv_tensors.BoundingBoxes(torch.tensor([[3.0, 5.0, 15.0, 20.0],
                                                        [25.0, 22.0, 38.0, 30.0]]),
                                          format="XYXY", canvas_size=(H, W)),
        "keypoints": tv_tensors.KeyPoints(torch.tensor([[4.0, 6.0], [30.0, 25.0]]),
                                          canvas_size=(H, W)),
        "labels": torch.tensor([1, 2]),
        "name": "room-7",
        "depth": Depth(_ramp_depth()),
    }


def _pipeline(relight: PhysicsRelight | None) -> v2.Compose:
    steps: list[Any] = [v2.RandomHorizontalFlip(p=0.5),
                        v2.RandomResizedCrop(size=(24, 28), scale=(0.5, 1.0), antialias=True)]
    if relight is not None:
        steps.append(relight)
    steps += [v2.RandomVerticalFlip(p=0.5), v2.ToDtype(torch.float32, scale=True)]
    return v2.Compose(steps)


@pytest.mark.parametrize("torch_seed", [0, 1, 2])
def test_targets_match_the_pipeline_without_relight(torch_seed: int) -> None:
    with_relight, without = _pipeline(_relight()), _pipeline(None)
    torch.manual_seed(torch_seed)
    out = with_relight(_sample())
    torch.manual_seed(torch_seed)
    ref = without(_sample())
    for key in ("mask", "boxes", "keypoints", "labels", "depth"):
        assert type(out[key]) is type(ref[key])
        torch.testing.assert_close(out[key], ref[key], atol=0, rtol=0)
    assert out["name"] == "room-7"
    assert type(out["image"]) is tv_tensors.Image and out["image"].dtype == torch.float32
    assert out["image"].shape == ref["image"].shape == (3, 24, 28)
    assert (out["image"] - ref["image"]).abs().mean() > 0.01  # relit
    assert out["image"].min() >= 0.0 and out["image"].max() <= 1.0


def test_non_images_pass_as_the_same_objects_and_global_rng_is_untouched() -> None:
    sample = _sample()
    torch.manual_seed(0)
    state = torch.get_rng_state()
    out = _relight()(sample)
    assert torch.equal(torch.get_rng_state(), state)
    for key in ("mask", "boxes", "keypoints", "labels", "depth", "name"):
        assert out[key] is sample[key]
    assert not torch.equal(out["image"], sample["image"])


def test_depth_follows_a_flip_and_the_relight_uses_the_flipped_depth() -> None:
    image, depth = _uint8_image(), _ramp_depth()
    out = v2.Compose([v2.RandomHorizontalFlip(p=1.0), _relight()])(
        tv_tensors.Image(image), Depth(depth))
    relit, out_depth = out
    assert type(out_depth) is Depth
    torch.testing.assert_close(out_depth.as_subclass(torch.Tensor), depth.flip(-1),
                               atol=0, rtol=0)
    flipped = image.flip(-1)
    core = CorePhysicsRelight(severity=4, seed=0, intrinsics=FAST)
    expected = core(flipped, depth=depth.flip(-1)[None])
    torch.testing.assert_close(relit.as_subclass(torch.Tensor), expected, atol=0, rtol=0)
    # Had it used the unflipped depth, the result would differ: the depth really matters here.
    wrong = CorePhysicsRelight(severity=4, seed=0, intrinsics=FAST)(flipped, depth=depth[None])
    assert (wrong.float() - expected.float()).abs().max() > 10


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32, torch.float64])
def test_plain_tensor_image_keeps_dtype_and_other_plain_tensors_pass(dtype: torch.dtype) -> None:
    image = _uint8_image()
    if dtype != torch.uint8:
        image = image.to(dtype) / 255
    extra = torch.arange(6.0)
    pipeline = v2.Compose([v2.RandomHorizontalFlip(p=1.0), _relight()])
    relit, passed, depth = pipeline(image, extra, Depth(_ramp_depth()))
    assert type(relit) is torch.Tensor and relit.dtype == dtype and relit.shape == image.shape
    assert not torch.equal(relit, image.flip(-1))
    assert passed is extra
    assert type(depth) is Depth


def test_plain_tensor_is_not_an_image_when_an_image_is_present() -> None:
    image = tv_tensors.Image(_uint8_image())
    plain = _uint8_image(seed=1)
    out_image, out_plain = _relight()(image, plain, Depth(_ramp_depth()))[:2]
    assert out_plain is plain
    assert not torch.equal(out_image, image)


def test_pil_image_in_pil_image_out() -> None:
    array = _uint8_image().permute(1, 2, 0).numpy()
    pil = Image.fromarray(array)
    out, mask = v2.Compose([v2.RandomHorizontalFlip(p=1.0), _relight()])(
        pil, tv_tensors.Mask(torch.ones(H, W)), Depth(_ramp_depth()))[:2]
    assert isinstance(out, Image.Image) and out.mode == "RGB" and out.size == (W, H)
    assert out.tobytes() != pil.transpose(Image.Transpose.FLIP_LEFT_RIGHT).tobytes()
    assert torch.equal(mask, torch.ones(H, W))


def test_batch_is_relit_per_sample_from_one_draw() -> None:
    images = tv_tensors.Image(_uint8_image(batch=3))
    depth = torch.stack([_ramp_depth(), _ramp_depth().flip(-1), _ramp_depth() * 0.5])
    t = _relight(severity=3)
    out = t(images, Depth(depth))[0]
    params = t.last_params
    assert params is not None and params.batch_size == 3
    assert len(set(params.azimuth_deg.tolist())) == 3  # one draw, three different samples
    for i in range(3):
        core = CorePhysicsRelight(severity=3, seed=0, intrinsics=FAST)
        single = core(images[i].as_subclass(torch.Tensor), params=params.select(i),
                      depth=depth[i : i + 1])
        # Batched and single-image estimation may round differently: 1 level of 255.
        assert (out[i].int() - single.int()).abs().max() <= 1


def test_replay_with_params_is_exact() -> None:
    t = _relight()
    sample = _sample()
    first = t(sample)["image"]
    params = t.last_params
    second = t(sample)["image"]
    assert not torch.equal(first, second)
    replayed = t(sample, params=params)["image"]
    torch.testing.assert_close(replayed, first, atol=0, rtol=0)
    assert t.last_params is params
    with pytest.raises(TypeError, match="params must be RelightParams"):
        t(sample, params={"stops": 1.0})


def test_same_seed_same_output_and_p_zero_is_identity() -> None:
    a = _relight(seed=5)(_sample())["image"]
    b = _relight(seed=5)(_sample())["image"]
    c = _relight(seed=6)(_sample())["image"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    sample = _sample()
    assert torch.equal(_relight(p=0.0)(sample)["image"], sample["image"])


def test_rotation_holes_in_depth_are_filled_or_refused() -> None:
    image, depth = tv_tensors.Image(_uint8_image()), Depth(_ramp_depth())
    torch.manual_seed(0)
    rotated = v2.RandomRotation(degrees=(30.0, 30.0))(image, depth)
    assert bool((rotated[1] == 0).any())  # the corners are uncovered: holes
    out = _relight()(*rotated)[0]
    assert out.shape == image.shape
    with pytest.raises(ValueError, match="holes"):
        _relight(depth_holes="error")(*rotated)
    with pytest.raises(ValueError, match="depth_holes"):
        _relight(depth_holes="zero")


def test_bad_depth_is_refused_clearly() -> None:
    image = tv_tensors.Image(_uint8_image())
    with pytest.raises(ValueError, match="at most one"):
        _relight()(image, Depth(_ramp_depth()), Depth(_ramp_depth()))
    with pytest.raises(TypeError, match="floating point"):
        _relight()(image, Depth(torch.ones(H, W, dtype=torch.int32)))
    with pytest.raises(ValueError, match="shape"):
        depth_batch(torch.ones(2, 2, H, W))


def test_sample_without_image_passes_through() -> None:
    mask = tv_tensors.Mask(torch.ones(H, W))
    depth = Depth(_ramp_depth())
    out = _relight()({"mask": mask, "depth": depth})
    assert out["mask"] is mask and out["depth"] is depth


def test_hyperparameters_are_forwarded() -> None:
    t = _relight(severity=2, p=0.25, seed=9, shadows=False, auto_exposure=False)
    assert (t.severity, t.p, t.seed, t.relight.shadows) == (2, 0.25, 9, False)
    assert not t.relight.auto_exposure and _relight().relight.auto_exposure
    assert _relight(compiled=True).relight.compiled and not t.relight.compiled
    assert _relight(fit_smoothness=0.0).relight.fit_smoothness == 0.0
    assert "severity=2" in repr(t) and "depth_holes='fill'" in repr(t)
    with pytest.raises(ValueError):
        _relight(severity=7)


def _plane_depth(size: int = 48) -> torch.Tensor:
    """A floor-like plane: depth linear in the row, 6 at the top to 1.5 at the bottom."""
    return torch.linspace(6.0, 1.5, size)[:, None].expand(1, size, size).clone()


def test_upscaling_crop_keeps_a_plane_planar_where_nearest_makes_terraces() -> None:
    plane = _plane_depth()
    crop = v2.RandomResizedCrop(size=(48, 48), scale=(0.3, 0.3), ratio=(1.0, 1.0))
    torch.manual_seed(0)
    depth = crop(Depth(plane)).as_subclass(torch.Tensor)
    torch.manual_seed(0)
    as_mask = crop(tv_tensors.Mask(plane)).as_subclass(torch.Tensor)
    # Bilinear resampling of a linear function is linear: zero second differences (interior).
    assert depth[0, 1:-1].diff(n=2, dim=0).abs().max() < 1e-4
    step = depth[0, 1:-1].diff(dim=0)
    assert bool((step > 0).all() | (step < 0).all())
    # The same crop done as a mask (nearest) repeats rows: the terraces this kernel avoids.
    assert as_mask[0].diff(n=2, dim=0).abs().max() > 0.05
    assert bool((as_mask[0].diff(dim=0) == 0).any())


def test_rotation_leaves_holes_at_zero_and_never_blends_them_into_depth() -> None:
    plane = _plane_depth()
    rotate = v2.RandomRotation(degrees=(25.0, 25.0), interpolation=InterpolationMode.BILINEAR)
    depth = rotate(Depth(plane)).as_subclass(torch.Tensor)
    mask = rotate(tv_tensors.Mask(torch.ones(1, 48, 48))).as_subclass(torch.Tensor)
    holes = depth == 0
    assert bool(holes.any()) and bool((~holes).any())
    assert float(depth[~holes].min()) >= 1.5 - 1e-5 and float(depth.max()) <= 6.0 + 1e-5
    # The valid region is the rotated image footprint, give or take its boundary pixels.
    assert int((holes != (mask == 0)).sum()) < 4 * 48


def test_step_edge_stays_aligned_with_a_mask() -> None:
    edge = torch.full((1, 48, 48), 5.0)
    edge[:, 12:36, 16:40] = 2.0
    region = torch.zeros(1, 48, 48, dtype=torch.uint8)
    region[:, 12:36, 16:40] = 1
    pipeline = v2.Compose([v2.RandomResizedCrop((40, 40), scale=(0.4, 0.9)),
                           v2.RandomHorizontalFlip(), v2.RandomAffine(degrees=10.0)])
    for seed in range(3):
        torch.manual_seed(seed)
        depth, mask = pipeline(Depth(edge), tv_tensors.Mask(region))
        inside = torch.nn.functional.max_pool2d(1.0 - mask.float(), 3, 1, 1) == 0
        outside = torch.nn.functional.max_pool2d(mask.float(), 3, 1, 1) == 0
        outside &= depth > 0  # affine holes
        assert bool(inside.any()) and bool(outside.any())
        torch.testing.assert_close(depth[inside], torch.full_like(depth[inside], 2.0))
        torch.testing.assert_close(depth[outside], torch.full_like(depth[outside], 5.0))


def test_nearest_when_asked_and_integer_depth_are_resampled_like_masks() -> None:
    plane = _plane_depth()
    nearest = v2.Resize((70, 70), interpolation=InterpolationMode.NEAREST)
    torch.testing.assert_close(nearest(Depth(plane)).as_subclass(torch.Tensor),
                               nearest(tv_tensors.Mask(plane)).as_subclass(torch.Tensor))
    integer = (plane * 1000).to(torch.int32)
    resize = v2.Resize((70, 70))
    assert torch.equal(resize(Depth(integer)).as_subclass(torch.Tensor),
                       resize(tv_tensors.Mask(integer)).as_subclass(torch.Tensor))


def test_padding_makes_holes_whatever_the_fill() -> None:
    plane = _plane_depth(16)
    padded = v2.Pad(2, fill=7)(Depth(plane), tv_tensors.Image(torch.zeros(3, 16, 16)))
    depth = padded[0].as_subclass(torch.Tensor)
    assert depth.shape == (1, 20, 20) and float(padded[1].max()) == 7.0
    assert bool((depth[:, :2] == 0).all()) and torch.equal(depth[:, 2:-2, 2:-2], plane)


def test_resample_depth_renormalises_by_the_valid_fraction() -> None:
    depth = torch.tensor([[[2.0, 4.0], [0.0, 0.0]]])

    def mean(x: torch.Tensor) -> torch.Tensor:
        return x.mean(dim=(-2, -1), keepdim=True)
    assert resample_depth(depth, mean).tolist() == [[[3.0]]]  # half valid: (2 + 4) / 2
    depth[0, 0, 1] = 0.0
    assert resample_depth(depth, mean).tolist() == [[[0.0]]]  # a quarter valid: a hole
