"""The scene cache: compact entries, their size, checksums and format versions."""

from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from physlit_aug.cache import (
    CACHE_FORMAT,
    SceneCache,
    compact_scene,
    expand_scene,
    grid_size,
)
from physlit_aug.estimators.api import estimate
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate


def _scene(size: int = 32, tinted: bool = False) -> tuple[torch.Tensor, SceneEstimate]:
    gen = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, size, size, generator=gen) * 0.8 + 0.1
    rows = torch.linspace(1.0, 3.0, size)[:, None].expand(size, size)
    scene = estimate(image, depth=rows[None, None].clone(), intrinsics="retinex")
    if tinted:  # a 3-channel shading, as the bundled decomposer gives
        shading = scene.shading.expand(-1, 3, -1, -1) * torch.tensor([1.0, 0.9, 0.8])[:, None,
                                                                                        None]
        scene = SceneEstimate(depth=scene.depth, normals=scene.normals,
                              albedo=srgb_to_linear(image) / shading.clamp_min(1e-4),
                              shading=shading, K=scene.K)
    return image, scene


def _lighting() -> Lighting:
    sh = torch.zeros(1, 9, 3)
    sh[:, 0] = 2.0
    return Lighting(sh=sh)


def test_grid_keeps_aspect_and_never_upsamples() -> None:
    assert grid_size(256, 256) == (64, 64)
    assert grid_size(480, 640) == (64, 85)
    assert grid_size(40, 30) == (40, 30)


def test_entry_of_a_256_image_fits_in_64_kb(tmp_path: Path) -> None:
    _, scene = _scene(256, tinted=True)
    path = SceneCache(tmp_path).save("k", scene, _lighting())
    assert path.stat().st_size <= 64 * 1024
    stored = load_file(str(path))
    assert stored["depth"].shape == (1, 1, 64, 64) and stored["depth"].dtype == torch.float16
    assert stored["shading"].shape == (1, 3, 64, 64)
    assert "albedo" not in stored and "residual" not in stored  # derived from the image


def test_expand_at_the_grid_size_gives_the_scene_back() -> None:
    image, scene = _scene(32)
    compact = compact_scene(scene, short_side=64, dtype=torch.float32)  # grid = image
    rebuilt = expand_scene(image, compact)
    torch.testing.assert_close(rebuilt.depth, scene.depth)
    torch.testing.assert_close(rebuilt.normals, scene.normals)
    torch.testing.assert_close(rebuilt.K, scene.K)
    # The albedo comes from the image: it explains the image where it is not clipped.
    linear = srgb_to_linear(image)
    explained = rebuilt.albedo * rebuilt.shading
    torch.testing.assert_close(explained + rebuilt.residual, linear)
    assert float((explained - linear).abs().mean()) < 1e-3


def test_coarse_entry_relights_close_to_the_full_scene(tmp_path: Path) -> None:
    from physlit_aug.transforms import PhysicsRelight

    image, scene = _scene(128)
    cache = SceneCache(tmp_path)
    cache.save("k", scene, _lighting())
    hit = cache.load("k", image)
    assert hit is not None
    rebuilt, lighting = hit
    torch.testing.assert_close(lighting.sh, _lighting().sh)
    transform = PhysicsRelight(severity=3, seed=0, shadows=False)
    params = transform.make_params(scene)
    full = transform.transform(image, scene, params)
    cached = transform.transform(image, rebuilt, params)
    assert float((full - cached).abs().mean()) < 0.01


def test_checksum_mismatch_is_named_and_recomputed(tmp_path: Path) -> None:
    image, scene = _scene(32)
    cache = SceneCache(tmp_path)
    path = cache.save("k", scene, _lighting())
    tensors = load_file(str(path))
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
    tensors["depth"] = tensors["depth"] * 1.5  # valid file, other bytes
    save_file(tensors, str(path), metadata=metadata)
    with pytest.warns(RuntimeWarning, match=r"k\.safetensors does not match its checksum"):
        assert cache.load("k", image) is None


def test_old_format_is_named_and_recomputed(tmp_path: Path) -> None:
    image, scene = _scene(32)
    cache = SceneCache(tmp_path)
    old = {name: value.to(torch.float16) if value.is_floating_point() else value
           for name, value in scene.tensors().items()}
    old["lighting_sh"] = _lighting().sh
    save_file(old, str(cache.path("old")), metadata={"format": "1"})
    with pytest.warns(RuntimeWarning, match=f"has format 1, this library reads format "
                                            f"{CACHE_FORMAT}"):
        assert cache.load("old", image) is None
    with pytest.warns(RuntimeWarning, match="unreadable"):
        cache.path("bad").write_bytes(b"not safetensors")
        assert cache.load("bad", image) is None
    assert cache.load("missing", image) is None
