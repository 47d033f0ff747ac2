"""RelitDataset: item layout, per-item reproducible randomness, the scene cache, folders."""

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physlit_aug.datasets import ImageFiles, RelitDataset
from physlit_aug.estimators.retinex import RetinexDecomposer
from physlit_aug.image_types import UnreadableImageError
from physlit_aug.transforms import PhysicsRelight

SIZE = 20


class _Rooms(torch.utils.data.Dataset):
    """Random images with a depth map and a label, as dicts."""

    def __len__(self) -> int:
        return 6

    def __getitem__(self, index: int) -> dict[str, object]:
        gen = torch.Generator().manual_seed(index)
        image = 0.1 + 0.8 * torch.rand(3, SIZE, SIZE, generator=gen)
        depth = torch.linspace(2.0, 4.0, SIZE)[:, None].expand(1, SIZE, SIZE).clone()
        return {"image": image, "depth": depth, "label": index % 2}


class _CountingDecomposer(RetinexDecomposer):
    calls = 0

    def __call__(self, image: torch.Tensor, normals: torch.Tensor | None) -> object:
        type(self).calls += 1
        return super().__call__(image, normals)


def _dataset(**kwargs: object) -> RelitDataset:
    transform = PhysicsRelight(severity=3, seed=0, intrinsics=RetinexDecomposer(iterations=3,
                                                                                levels=1))
    return RelitDataset(_Rooms(), transform=transform, depth_key="depth", **kwargs)  # type: ignore[arg-type]


def test_item_layout_and_variants() -> None:
    item = _dataset(num_variants=3)[1]
    assert item["image"].shape == (3, SIZE, SIZE)
    assert item["variants"].shape == (3, 3, SIZE, SIZE)
    assert item["params"].batch_size == 3 and item["target"] == {"label": 1}
    assert not torch.equal(item["variants"][0], item["variants"][1])
    assert not torch.equal(item["variants"][0], item["image"])


def test_randomness_is_per_item_and_epoch_and_independent_of_workers() -> None:
    data = _dataset(num_variants=2)
    a, b = data[2]["variants"], data[2]["variants"]
    torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert not torch.equal(data[3]["variants"], a)
    data.set_epoch(1)
    assert not torch.equal(data[2]["variants"], a)
    data.set_epoch(0)
    serial = torch.cat([data[i]["variants"] for i in range(4)])
    loader = torch.utils.data.DataLoader(data, batch_size=2, num_workers=2,
                                         collate_fn=RelitDataset.collate)
    batches = list(loader)
    parallel = torch.cat([batch["variants"].flatten(0, 1) for batch in batches])[:8]
    torch.testing.assert_close(parallel, serial, atol=0, rtol=0)
    assert batches[0]["params"].batch_size == 4


def test_cache_skips_estimation_and_recovers_from_corruption(tmp_path: Path) -> None:
    decomposer = _CountingDecomposer(iterations=3, levels=1)
    transform = PhysicsRelight(severity=3, seed=0, intrinsics=decomposer)
    data = RelitDataset(_Rooms(), transform=transform, depth_key="depth", cache_dir=tmp_path)
    _CountingDecomposer.calls = 0
    first = data[0]["variants"]
    assert _CountingDecomposer.calls == 1
    files = list(tmp_path.glob("*.safetensors"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp"))
    second = data[0]["variants"]
    assert _CountingDecomposer.calls == 1  # the cache answered
    torch.testing.assert_close(first, second, atol=0, rtol=0)
    files[0].write_bytes(b"not a safetensors file")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        third = data[0]["variants"]
    assert _CountingDecomposer.calls == 2
    torch.testing.assert_close(third, first, atol=0, rtol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data[0]  # repaired: no warning any more


def test_from_folder_reads_images_and_class_folders(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for name in ("cats/a.png", "dogs/b.png", "c.jpg"):
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((rng.random((SIZE, SIZE, 3)) * 255).astype(np.uint8)).save(path)
    files = ImageFiles(tmp_path)
    assert [files[i][1] for i in range(len(files))] == [None, "cats", "dogs"]
    transform = PhysicsRelight(seed=0, intrinsics=RetinexDecomposer(iterations=2, levels=1),
                               depth=_ConstantDepth())
    data = RelitDataset.from_folder(tmp_path, transform=transform, num_variants=2)
    item = data[1]
    assert item["target"] == "cats" and item["variants"].shape == (2, 3, SIZE, SIZE)
    with pytest.raises(FileNotFoundError, match="no images"):
        ImageFiles(_empty(tmp_path))


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="num_variants"):
        RelitDataset(_Rooms(), num_variants=0)
    with pytest.raises(TypeError, match="PhysicsRelight"):
        RelitDataset(_Rooms(), transform=lambda x: x)  # type: ignore[arg-type]


def _empty(root: Path) -> Path:
    folder = root / "empty"
    folder.mkdir()
    return folder


class _ConstantDepth:
    """A depth estimator: a constant 3 m wall (the protocol: __call__ + identity)."""

    identity = "constant-depth-test"
    resolution_free = True

    def __call__(self, image: torch.Tensor) -> object:
        from physlit_aug.estimators.base import DepthPrediction

        return DepthPrediction(depth=torch.full_like(image[:, :1], 3.0))


def test_from_folder_resizes_photos_of_different_sizes_into_one_batch(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for name, (height, width) in {"a.png": (30, 40), "b.jpg": (50, 20), "c.png": (24, 24)}.items():
        Image.fromarray((rng.random((height, width, 3)) * 255).astype(np.uint8)).save(
            tmp_path / name)
    transform = PhysicsRelight(seed=0, intrinsics=RetinexDecomposer(iterations=2, levels=1),
                               depth=_ConstantDepth())
    unsized = RelitDataset.from_folder(tmp_path, transform=transform, num_variants=1)
    with pytest.raises(ValueError, match=r"different sizes \(item 0: 30x40, item 1: 50x20"):
        RelitDataset.collate([unsized[0], unsized[1]])
    data = RelitDataset.from_folder(tmp_path, size=(16, 20), transform=transform, num_variants=2)
    loader = torch.utils.data.DataLoader(data, batch_size=3, collate_fn=RelitDataset.collate)
    batch = next(iter(loader))
    assert batch["image"].shape == (3, 3, 16, 20) and batch["variants"].shape == (3, 2, 3, 16, 20)
    # covered, then centre-cropped: the middle of the 50x20 photo, aspect kept
    files = ImageFiles(tmp_path, size=16)
    image, _ = files[1]
    assert image.shape == (3, 16, 16) and image.dtype == torch.uint8
    with pytest.raises(ValueError, match="size must be a positive int"):
        ImageFiles(tmp_path, size=0)


def test_unreadable_and_16bit_files_in_a_folder(tmp_path: Path) -> None:
    ramp = np.linspace(0, 65535, SIZE)[None, :].repeat(SIZE, 0).round().astype(np.uint16)
    Image.fromarray(ramp).save(tmp_path / "deep.png")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("no")
    files = ImageFiles(tmp_path)
    assert len(files) == 3
    with pytest.raises(UnreadableImageError, match=r"empty.png: the file is empty"):
        files[[p.name for p in files.files].index("empty.png")]
    with pytest.warns(UserWarning, match=r"(?s)2 unreadable image\(s\) left out.*empty.png.*"
                                         r"text.jpg"):
        files = ImageFiles(tmp_path, skip_unreadable=True)
    image, _ = files[0]
    # 16 bits scaled to 8 (not clipped to white), grey as three equal channels
    np.testing.assert_array_equal(image[0].numpy(), (ramp / 257).round())
    assert torch.equal(image[0], image[2])


def test_a_bad_image_in_the_base_dataset_is_named_by_its_index() -> None:
    class _OneBad(_Rooms):
        def __getitem__(self, index: int) -> dict[str, object]:
            item = super().__getitem__(index)
            if index == 4:
                image = item["image"]
                assert isinstance(image, torch.Tensor)
                item["image"] = image.permute(1, 2, 0)  # channels-last by mistake
            return item

    data = RelitDataset(_OneBad(), transform=PhysicsRelight(
        seed=0, intrinsics=RetinexDecomposer(iterations=2, levels=1)), depth_key="depth")
    assert data[3]["variants"].shape[0] == 4
    with pytest.raises(ValueError, match=r"item 4 of _OneBad: image has shape \(20, 20, 3\), "
                                         r"which looks channels-last"):
        data[4]
