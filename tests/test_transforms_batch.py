"""The batched path: a (B,3,H,W) batch relit in one pass equals its samples relit one at a time,
per-sample draws from one generator, autocast leaves the maths alone, CUDA = CPU."""

import pytest
import torch

from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.transforms import CUDA_WHOLE_BATCH_PIXELS, PhysicsRelight, whole_batch_pixels

from .test_transforms import _given_scene, _image, _transform

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.mark.parametrize("compiled", [False, True])
def test_a_batch_equals_its_samples_relit_one_at_a_time(compiled: bool) -> None:
    t = _transform(severity=5, p=0.7)
    batch = 5
    scene, image = _given_scene(batch, 24), _image(batch=batch)
    out = t(image, scene=scene)
    params = t.last_params
    assert bool(params.applied.any()) and not bool(params.applied.all())  # p decided per sample
    assert bool(params.lamp_on.any()) and bool(params.sun_on.any())
    single = _transform(severity=5)
    for i in range(batch):
        index = torch.tensor([i])
        alone = single(image[i : i + 1], scene=scene.select(index), params=params.select(index))
        torch.testing.assert_close(alone, out[i : i + 1], atol=2e-6, rtol=0)
    if compiled:  # the compiled stages batch alike (traced with the eager backend: quick)
        from physlit_aug.physics import cached
        from physlit_aug.physics.shadows import screen_space_visibility

        shade = torch.compile(cached.shade_pixels_srgb, backend="eager")
        trace = torch.compile(screen_space_visibility, backend="eager")
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(cached, "_compiled_shade", lambda _: shade)
            patch.setattr(cached, "_compiled_trace", lambda _: trace)
            fast = _transform(severity=5, compiled=True)
            torch.testing.assert_close(fast(image, scene=scene, params=params), out,
                                       atol=2e-6, rtol=0)


def test_one_draw_for_a_batch_takes_per_sample_numbers_from_one_generator() -> None:
    # One call draws every sample's numbers at once (no per-sample loop): the same transform
    # and seed give the same batch, and different samples get different lights.
    scene = _given_scene(8, 24)
    first = _transform(severity=4).make_params(scene)
    again = _transform(severity=4).make_params(scene)
    assert torch.equal(first.stops, again.stops) and torch.equal(first.lamp_position,
                                                                 again.lamp_position)
    assert len(set(first.stops.tolist())) == 8


def test_relighting_under_autocast_is_the_float32_result() -> None:
    t = _transform(severity=5)
    scene, image = _given_scene(2, 24), _image(batch=2)
    expected = t(image, scene=scene)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = _transform(severity=5)(image, scene=scene, params=t.last_params)
    assert under.dtype == torch.float32
    torch.testing.assert_close(under, expected, atol=0, rtol=0)


def test_big_batches_are_shaded_whole_on_cuda_in_strips_on_the_cpu() -> None:
    assert whole_batch_pixels(torch.device("cuda")) == CUDA_WHOLE_BATCH_PIXELS
    assert whole_batch_pixels(torch.device("cpu")) < 256 * 256 * 256 <= CUDA_WHOLE_BATCH_PIXELS


@CUDA
@pytest.mark.parametrize("compiled", [False, True])
def test_a_cuda_batch_gets_the_cpu_draws_and_image(compiled: bool) -> None:
    scene, image = _given_scene(16, 64), _image(batch=16, size=64)
    cpu = _transform(severity=5, compiled=compiled)
    cuda = _transform(severity=5, compiled=compiled)
    expected = cpu(image, scene=scene)
    out = cuda(image.cuda(), scene=scene.to("cuda"))
    assert out.device.type == "cuda" and out.dtype == torch.float32
    for name in ("stops", "lamp_position", "sun_direction", "mired_shift"):
        torch.testing.assert_close(getattr(cuda.last_params, name).cpu(),
                                   getattr(cpu.last_params, name), atol=1e-5, rtol=1e-5)
    assert torch.equal(cuda.last_params.applied.cpu(), cpu.last_params.applied)
    # Shadow tests may flip a few pixels at float rounding; the images agree elsewhere.
    difference = (out.cpu() - expected).abs()
    assert float(difference.median()) < 1e-5 and float((difference > 1e-3).float().mean()) < 1e-3


@CUDA
def test_a_cuda_batch_of_256_is_relit_in_one_pass_and_replays() -> None:
    batch, size = 256, 64
    scene = SceneEstimate(**{k: v.cuda() for k, v in _given_scene(1, size).tensors().items()})
    scene = scene.select(torch.zeros(batch, dtype=torch.long, device="cuda"))
    image = _image(batch=1, size=size).cuda().expand(batch, -1, -1, -1).contiguous()
    t = _transform(severity=3)
    out = t(image, scene=scene)
    assert out.shape == image.shape and bool(torch.isfinite(out).all())
    assert torch.equal(t(image, scene=scene, params=t.last_params), out)


@CUDA
def test_estimation_on_the_fly_runs_batched_on_cuda() -> None:
    image = _image(batch=4, size=64).cuda()
    t = PhysicsRelight(severity=3, seed=0)
    out = t(image)
    assert out.device.type == "cuda" and out.shape == image.shape


def test_transform_and_prepare_called_directly_under_autocast() -> None:
    t = _transform(severity=5)
    scene, image = _given_scene(2, 24), _image(batch=2)
    expected = t(image, scene=scene)
    other = _transform(severity=5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        context = other.prepare(image, scene)
        out = other.transform(image, scene, t.last_params, context=context)
    torch.testing.assert_close(out, expected, atol=0, rtol=0)
