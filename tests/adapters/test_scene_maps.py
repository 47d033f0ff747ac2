"""SceneMaps inside the real v2 pipeline: a cached scene follows crops and flips, no estimation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from torchvision import tv_tensors
from torchvision.transforms import v2

from physlit_aug.adapters.scene_maps import SceneMaps, maps_to_scene, scene_maps
from physlit_aug.adapters.torchvision import Depth, PhysicsRelight
from physlit_aug.cache import SceneCache
from physlit_aug.estimators.api import estimate
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.physics.lights import Lighting
from physlit_aug.transforms import PhysicsRelight as CorePhysicsRelight

H, W = 48, 56


class _NoEstimation(RetinexDecomposer):
    def __call__(self, image: torch.Tensor, normals: torch.Tensor | None = None) -> Any:
        raise AssertionError("the scene travelled with the sample: nothing is estimated")


def _image() -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    return torch.randint(30, 220, (3, H, W), generator=gen, dtype=torch.uint8)


def _cached_maps(tmp_path: Path, image: torch.Tensor) -> SceneMaps:
    """The scene as a data set keeps it: estimated once, stored compact, read back."""
    rgb = image[None].float() / 255.0
    depth = torch.linspace(1.5, 5.0, W).expand(1, 1, H, W).clone()  # a ramp: flips matter
    scene = estimate(rgb, depth=depth, intrinsics=RetinexDecomposer(iterations=3, levels=1))
    cache = SceneCache(tmp_path, short_side=24)
    cache.save("k", scene, Lighting(sh=torch.zeros(1, 9, 3)))
    entry = cache.load_compact("k")
    assert entry is not None
    return scene_maps(entry[0], size=(H, W))


def test_cached_scene_follows_a_random_resized_crop_and_flip(tmp_path: Path) -> None:
    image = _image()
    maps = _cached_maps(tmp_path, image)[0]
    geometry = [v2.RandomResizedCrop(size=(32, 40), scale=(0.3, 0.9), antialias=True),
                v2.RandomHorizontalFlip(p=1.0)]
    relight = PhysicsRelight(seed=0, severity=4, intrinsics=_NoEstimation())
    mask = tv_tensors.Mask((torch.arange(H * W).reshape(H, W) % 7).to(torch.uint8))
    sample = {"image": tv_tensors.Image(image), "scene": SceneMaps(maps), "mask": mask}
    torch.manual_seed(3)
    out = v2.Compose([*geometry, relight])(sample)
    torch.manual_seed(3)
    moved = v2.Compose(geometry)(sample)  # the same crop and flip without the relight
    assert type(out["scene"]) is SceneMaps and out["image"].shape == (3, 32, 40)
    torch.testing.assert_close(out["mask"], moved["mask"], atol=0, rtol=0)
    torch.testing.assert_close(out["scene"], moved["scene"], atol=0, rtol=0)
    # The relit crop equals relighting the crop with the cropped scene and the same draw.
    crop = moved["image"].as_subclass(torch.Tensor)
    scene = maps_to_scene(crop[None].float() / 255.0, moved["scene"])
    expected = CorePhysicsRelight(seed=0, severity=4)(crop, scene=scene,
                                                       params=relight.last_params)
    torch.testing.assert_close(out["image"].as_subclass(torch.Tensor), expected, atol=0, rtol=0)
    assert not torch.equal(out["image"].as_subclass(torch.Tensor), crop)  # it was relit


def test_flip_mirrors_normals_and_resize_keeps_depth_like_depth(tmp_path: Path) -> None:
    maps = _cached_maps(tmp_path, _image())[0]
    flipped = v2.RandomHorizontalFlip(p=1.0)(SceneMaps(maps)).as_subclass(torch.Tensor)
    torch.testing.assert_close(flipped[1], -maps[1].flip(-1))
    torch.testing.assert_close(flipped[2:], maps[2:].flip(-1))
    up = v2.RandomVerticalFlip(p=1.0)(SceneMaps(maps)).as_subclass(torch.Tensor)
    torch.testing.assert_close(up[2], -maps[2].flip(-2))
    resize = v2.Resize((20, 24), antialias=True)
    small = resize(SceneMaps(maps)).as_subclass(torch.Tensor)
    torch.testing.assert_close(small[:1], resize(Depth(maps[:1])).as_subclass(torch.Tensor))
    padded = v2.Pad(2, fill=9)(SceneMaps(maps)).as_subclass(torch.Tensor)
    assert float(padded[:, 0, 0].abs().max()) == 0.0  # a hole, not the fill


def test_holes_are_masked_and_warps_that_turn_normals_are_refused(tmp_path: Path) -> None:
    image = _image()
    maps = _cached_maps(tmp_path, image)[0]
    padded = v2.Pad(4)(SceneMaps(maps))
    rgb = v2.Pad(4)(tv_tensors.Image(image)).as_subclass(torch.Tensor)[None].float() / 255.0
    scene = maps_to_scene(rgb, padded)
    assert scene.mask is not None and not bool(scene.mask[0, 0, 0, 0])
    assert bool(scene.mask[0, 0, 10, 10]) and bool((scene.depth > 0).all())
    with pytest.raises(TypeError, match="rotate the normals"):
        v2.RandomRotation(30)(SceneMaps(maps))
    with pytest.raises(ValueError, match="move them with the same transforms"):
        maps_to_scene(rgb[:, :, :20], padded)
