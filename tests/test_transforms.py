"""PhysicsRelight: types in = types out, replay, seeds, per-sample p, workers, bad input."""

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.lighting import identity_params
from physlit_aug.physics.scene import SceneEstimate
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


def _one_pixel(value: float) -> torch.Tensor:
    image = torch.full((3, 24, 24), 0.5)
    image[2, 17, 3] = value
    return image


@pytest.mark.parametrize(
    ("image", "error", "message"),
    [
        (torch.full((3, 24, 24), float("nan")), ValueError, "NaN"),
        # one bad pixel in a valid image (the check is one min/max reduction when all is well)
        (torch.full((3, 24, 24), 0.5).index_put_((torch.tensor(1),), torch.tensor(float("nan"))),
         ValueError, "contains 576 NaN/Inf"),
        (_one_pixel(float("nan")), ValueError, "contains 1 NaN/Inf"),
        (_one_pixel(float("inf")), ValueError, "contains 1 NaN/Inf"),
        (_one_pixel(-0.25), ValueError, r"must lie in \[0, 1\].*got min -0.25"),
        (torch.full((3, 24, 24), 2.0), ValueError, r"must lie in \[0, 1\].*max 2"),
        (torch.rand(5, 24, 24), ValueError, "1, 3 or 4 channels"),
        (torch.rand(24, 24), ValueError, "shape"),
        (torch.randint(0, 9, (3, 24, 24)), TypeError, "uint8, uint16 or floating point"),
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
        _transform()(_image(), params={"stops": 1}, depth=_depth())
    for bad in (-0.1, float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ValueError, match="fit_smoothness must be a finite number"):
            PhysicsRelight(fit_smoothness=bad)  # type: ignore[arg-type]


def test_fit_smoothness_is_the_prior_of_the_fit_the_relight_starts_from() -> None:
    from physlit_aug.relighting import FIT_SMOOTHNESS, fit_lighting

    scene, image = _given_scene(2, 24), _image(2)
    params = PhysicsRelight(severity=4, seed=1).make_params(scene)
    outputs = {}
    for smoothness in (0.0, FIT_SMOOTHNESS):
        t = PhysicsRelight(severity=4, fit_smoothness=smoothness)
        outputs[smoothness] = t(image, scene=scene, params=params)
        # the same as handing the transform that fit as the image's own lighting
        base = fit_lighting(image, scene, smoothness=smoothness)
        expected = t.transform(image, scene, params, base=base)
        torch.testing.assert_close(outputs[smoothness], expected)
    assert not torch.allclose(outputs[0.0], outputs[FIT_SMOOTHNESS], atol=1e-3)
    assert "fit_smoothness=0.0" in repr(PhysicsRelight(fit_smoothness=0.0))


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



def _given_scene(batch: int, size: int, dtype: torch.dtype = torch.float32) -> SceneEstimate:
    """A tilted floor-like scene with a box-shaped bump (shadows), in closed form."""
    from physlit_aug.physics.geometry import depth_to_normals, intrinsics_from_fov

    depth = _depth(batch, size).to(dtype)[:, :, :, :]
    depth[:, :, size // 3 : size // 2, size // 3 : size // 2] *= 0.8
    K = intrinsics_from_fov(60.0, size, size, batch_size=batch, dtype=dtype)
    gen = torch.Generator().manual_seed(0)
    albedo = (0.2 + 0.6 * torch.rand(batch, 3, size, size, generator=gen)).to(dtype)
    return SceneEstimate(depth=depth, normals=depth_to_normals(depth, K), albedo=albedo,
                         shading=torch.full((batch, 1, size, size), 0.6, dtype=dtype), K=K)


def test_the_context_is_kept_for_the_same_scene_and_image_only(
        monkeypatch: pytest.MonkeyPatch) -> None:
    t = _transform(severity=5)
    built: list[int] = []
    build = t._build_context

    def counted(*args: Any) -> Any:
        built.append(1)
        return build(*args)

    monkeypatch.setattr(t, "_build_context", counted)
    scene, image = _given_scene(2, 24), _image(batch=2)
    first = t(image, scene=scene)
    replay = t(image, params=t.last_params, scene=scene)
    assert len(built) == 1 and torch.equal(replay, first)
    # A fresh transform (nothing kept) renders the same draw identically.
    assert torch.equal(_transform(severity=5)(image, scene=scene), first)
    image.mul_(0.5)  # the caller reuses its buffer: the kept context must not be used
    changed = t(image, params=t.last_params, scene=scene)
    assert len(built) == 2 and not torch.equal(changed, first)
    # The same scene carried by another object (rebuilt from a cache entry, SceneMaps...):
    # reused, the same image; another scene (one map changed): built again.
    copy = SceneEstimate(**{name: value.clone() for name, value in scene.tensors().items()})
    assert torch.equal(t(image, params=t.last_params, scene=copy), changed)
    assert len(built) == 2
    moved = SceneEstimate(**{**scene.tensors(), "depth": scene.depth * 1.01})
    t(image, params=t.last_params, scene=moved)
    assert len(built) == 3
    t.clear_cache()
    t(image, params=t.last_params, scene=scene)
    assert len(built) == 4
    import pickle

    other = _transform()
    other(image, scene=scene)
    assert other._context_cache is not None
    assert pickle.loads(pickle.dumps(other))._context_cache is None  # workers start empty


def test_a_context_prepared_without_auto_exposure_meters_when_it_is_turned_on() -> None:
    scene = _given_scene(2, 24, torch.float64)
    image = _image(batch=2).double()
    params = _transform(severity=5).make_params(scene)
    assert bool((params.lamp_on | params.sun_on).any())
    off = _transform(severity=5, auto_exposure=False)
    context = off.prepare(image, scene)
    assert context.meter is None  # nothing metered that nobody asks for
    off.auto_exposure = True
    metered = off.transform(image, scene, params, context=context)
    fresh = _transform(severity=5).transform(image, scene, params)
    torch.testing.assert_close(metered, fresh, atol=1e-9, rtol=0)


def test_huge_batches_are_shaded_in_strips_like_the_whole(monkeypatch: pytest.MonkeyPatch) -> None:
    from physlit_aug import transforms

    scene = _given_scene(2, 24, torch.float64)
    image = _image(batch=2).double()
    t = _transform(severity=5)
    whole = [t(image, scene=scene) for _ in range(4)]
    params = t.last_params
    assert params is not None and bool(params.lamp_on.any() or params.sun_on.any())
    monkeypatch.setattr(transforms, "CONTEXT_CACHE_MAX_PIXELS", 100)
    monkeypatch.setattr(transforms, "STRIP_PIXELS", 5 * 2 * 24)  # strips of 5 rows
    t = _transform(severity=5)
    strips = [t(image, scene=scene) for _ in range(4)]
    assert t._context_cache is None  # too big to keep
    for a, b in zip(whole, strips, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


# One 4096 x 4096 uint8 image with a given scene, both lights on (the most work), in a fresh
# process so that its peak resident memory belongs to this call alone. The growth is counted from
# the resident memory just before the call to the peak after it (torch's CPU allocations are not
# seen by tracemalloc).
_MEMORY_SCRIPT = """
import json, resource, sys
import torch
torch.set_num_threads(1)
import physlit_aug as pa
from physlit_aug.physics.geometry import intrinsics_from_fov

def resident_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()

size = int(sys.argv[1])
image = torch.randint(0, 256, (3, size, size), dtype=torch.uint8,
                      generator=torch.Generator().manual_seed(0))
depth = torch.linspace(2.0, 4.0, size).view(1, 1, size, 1).expand(1, 1, size, size).contiguous()
normals = torch.zeros(1, 3, size, size)
normals[:, 1] = -0.6
normals[:, 2] = -0.8
scene = pa.SceneEstimate(depth=depth, normals=normals, albedo=torch.full((1, 3, size, size), 0.5),
                         shading=torch.full((1, 1, size, size), 0.7),
                         K=intrinsics_from_fov(60.0, size, size))
small = pa.SceneEstimate(**{k: v[..., :32, :32] if v.ndim == 4 else v
                            for k, v in scene.tensors().items()})
# A seed whose first draw has both lights on (the draws do not depend on the scene's size).
seed = next(s for s in range(100)
            if (lambda p: bool(p.lamp_on[0] and p.sun_on[0]))(
                pa.PhysicsRelight(severity=5, seed=s).make_params(small)))
pa.PhysicsRelight(severity=5, seed=seed)(image[:, :32, :32], scene=small)  # warm-up
t = pa.PhysicsRelight(severity=5, seed=seed)
before = resident_bytes()
out = t(image, scene=scene)
assert bool(t.last_params.lamp_on[0] and t.last_params.sun_on[0])
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
assert out.shape == image.shape and out.dtype == torch.uint8
print(json.dumps({"growth_bytes": peak - before, "pixels": size * size,
                  "changed": bool((out != image).any())}))
"""


def test_a_4096_image_with_a_given_scene_stays_within_the_stated_memory_bound() -> None:
    import json
    import os
    import subprocess
    import sys

    from physlit_aug import transforms

    size = 4096
    doc = " ".join((PhysicsRelight.__doc__ or "").split())
    floor_gb = transforms.MEMORY_FLOOR_BYTES / 1e9
    assert f"max({floor_gb:g} GB, {transforms.MEMORY_BYTES_PER_PIXEL} bytes per pixel)" in doc
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(size)], env=env,
                            capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["changed"]
    bound = max(transforms.MEMORY_FLOOR_BYTES, transforms.MEMORY_BYTES_PER_PIXEL * size * size)
    assert 0 < report["growth_bytes"] < bound, report


def _counted_stages(monkeypatch: pytest.MonkeyPatch, backend: str) -> dict[str, int]:
    """Route the compiled stages through fresh ``torch.compile`` objects of ``backend`` and
    count their calls."""
    from physlit_aug.physics import cached
    from physlit_aug.physics.shadows import screen_space_visibility

    calls = {"shade": 0, "trace": 0}
    torch._dynamo.reset()
    shade = torch.compile(cached.shade_pixels_srgb, backend=backend)
    trace = torch.compile(screen_space_visibility, backend=backend)

    def counted_shade(*args: Any) -> torch.Tensor:
        calls["shade"] += 1
        return shade(*args)

    def counted_trace(*args: Any, **kwargs: Any) -> torch.Tensor:
        calls["trace"] += 1
        return trace(*args, **kwargs)

    monkeypatch.setattr(cached, "_compiled_shade", lambda _: counted_shade)
    monkeypatch.setattr(cached, "_compiled_trace", lambda _: counted_trace)
    return calls


def test_compiled_shading_and_shadows_give_the_eager_image(monkeypatch: pytest.MonkeyPatch) -> None:
    # PhysicsRelight(compiled=True): the per-pixel stage (the pixelwise arrangement and the
    # polynomial sRGB branch) and the shadow trace under torch.compile (inductor) against the
    # eager transform, same draw.
    calls = _counted_stages(monkeypatch, "inductor")
    eager, compiled = _transform(severity=4), _transform(severity=4, compiled=True)
    image = _image(batch=2)
    scene = eager.estimate_scene(image, _depth(2))
    expected = eager(image, scene=scene)
    params = eager.last_params
    assert bool(params.lamp_on.any() | params.sun_on.any())  # shading with a light, not SH only
    torch.testing.assert_close(compiled(image, scene=scene, params=params), expected,
                               atol=2e-6, rtol=0)
    assert calls["shade"] and calls["trace"]  # compiled stages shaded and traced, not eager ones
    pixels = (image * 255).round().to(torch.uint8)
    codes = compiled(pixels, scene=scene, params=params).int() - eager(
        pixels, scene=scene, params=params).int()
    assert int(codes.abs().max()) <= 1
    with pytest.raises(TypeError, match="compiled"):
        _transform(compiled="yes")


def test_compiled_transform_keeps_one_graph_per_stage_across_sizes_batches_and_draws(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Issue target: at most 2 compiles in a run of mixed image sizes, batch sizes and draws
    # (lamp and/or sun on or off, p < 1). Counted by torch's own counters, graphs traced with
    # the "eager" backend (the graph count is dynamo's; inductor only generates code per graph).
    from torch._dynamo.utils import counters

    calls = _counted_stages(monkeypatch, "eager")
    eager, compiled = _transform(severity=5, p=0.8), _transform(severity=5, p=0.8,
                                                                  compiled=True)
    before = counters["stats"]["unique_graphs"]
    kinds = set()
    for index, (batch, size) in enumerate([(1, 24), (3, 32), (1, 40), (2, 24), (4, 28),
                                           (1, 36), (5, 20), (2, 44), (1, 30), (3, 26),
                                           (1, 24), (2, 32)]):
        image = _image(batch=batch, size=size, seed=index)
        scene = _given_scene(batch, size)
        params = eager.make_params(scene)
        kinds.add((bool(params.lamp_on.any()), bool(params.sun_on.any()),
                   bool(params.applied.all())))
        torch.testing.assert_close(compiled(image, scene=scene, params=params),
                                   eager(image, scene=scene, params=params), atol=2e-6, rtol=0)
    assert len(kinds) >= 3  # the draws mixed lamps, suns and skipped samples
    assert calls["shade"] == 12 and calls["trace"] == 12
    assert counters["stats"]["unique_graphs"] - before == 2
