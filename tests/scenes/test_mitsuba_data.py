"""The data side of the path-traced scenes: photo-texture splits, scene descriptions, and the
sharded renderer ``training/render_mitsuba.py`` (round trip, resuming, file modes, a failing
scene). Most of it runs without Mitsuba (the renderer is replaced by a stub that returns known
tensors); one round trip renders for real where Mitsuba is installed."""

from __future__ import annotations

import json
import os
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from physlit_aug.files import current_umask
from physlit_aug.scenes import mitsuba as pt
from physlit_aug.scenes import photo_textures as ptx
from physlit_aug.scenes.mitsuba_scene import blob_mesh, torus_mesh
from training import render_mitsuba

# --- photo textures ---------------------------------------------------------------------------


def test_texture_splits_are_disjoint_and_keep_reserved_photos_out() -> None:
    """No photo is in both splits, and none that a figure, benchmark or example shows (the
    photos those modules name) is in either."""
    from benchmarks.relight_accuracy import PHOTOS as BENCHMARK_PHOTOS
    from training.eval_estimators import PHOTOS as EVAL_PHOTOS

    train = {source.split(":")[1] for source in ptx.SPLITS["train"]}
    evaluation = {source.split(":")[1] for source in ptx.SPLITS["eval"]}
    assert not train & evaluation
    shown = set(BENCHMARK_PHOTOS) | set(EVAL_PHOTOS)
    assert shown <= ptx.RESERVED
    assert not (train | evaluation) & ptx.RESERVED
    with pytest.raises(ValueError, match="reserved"):
        ptx.load_photo("skimage:astronaut")


def test_texture_bank_reads_only_its_split(monkeypatch: pytest.MonkeyPatch) -> None:
    """The train bank is cut from train photos only: every photo read while building it is one
    of the train split's, and none of the eval split's (counted at the loaders)."""
    pytest.importorskip("skimage")
    read: list[str] = []
    loaders = dict(ptx._LOADERS)

    def recording(package: str) -> Any:
        def load(name: str) -> np.ndarray:
            read.append(f"{package}:{name}")
            return loaders[package](name)
        return load

    monkeypatch.setattr(ptx, "_LOADERS", {key: recording(key) for key in loaders})
    ptx.load_photo.cache_clear()
    try:
        bank = ptx.texture_bank("train", (16, 16), torch.Generator().manual_seed(0), count=6)
    finally:
        ptx.load_photo.cache_clear()
    assert read and set(read) <= set(ptx.SPLITS["train"])
    assert not set(read) & set(ptx.SPLITS["eval"])
    assert bank.shape == (6, 3, 16, 16)
    assert 0.05 - 1e-6 <= float(bank.min()) and float(bank.max()) <= 0.85 + 1e-6


def test_texture_bank_is_a_function_of_the_generator() -> None:
    pytest.importorskip("skimage")
    a = ptx.texture_bank("eval", (8, 8), torch.Generator().manual_seed(3), count=3)
    b = ptx.texture_bank("eval", (8, 8), torch.Generator().manual_seed(3), count=3)
    c = ptx.texture_bank("eval", (8, 8), torch.Generator().manual_seed(4), count=3)
    assert torch.equal(a, b) and not torch.equal(a, c)


# --- descriptions -----------------------------------------------------------------------------


def test_camera_rotation_is_the_opencv_frame() -> None:
    """Looking along world +z with world +y up: camera x (right) is world -x (a right-handed
    world seen from behind), y (down) is world -y, z (forward) is world +z; to_world inverts
    to_camera."""
    camera = pt.Camera((1.0, 2.0, 3.0), (1.0, 2.0, 4.0), (0.0, 1.0, 0.0), 60.0)
    assert np.allclose(camera.rotation(), [[-1, 0, 0], [0, -1, 0], [0, 0, 1]])
    point = np.array([0.3, -0.4, 2.5])
    assert np.allclose(camera.to_camera(camera.to_world(point)), point)


def test_meshes_are_closed_surfaces_of_the_stated_size() -> None:
    """Torus: every vertex at distance ``minor`` from the core circle of radius ``major``; each
    edge shared by exactly two triangles (closed). Blob: a closed icosphere around the origin."""
    vertices, faces = torus_mesh(1.0, 0.3, rings=12, sides=8)
    ring = np.hypot(vertices[:, 0], vertices[:, 1])
    assert np.allclose(np.hypot(ring - 1.0, vertices[:, 2]), 0.3, atol=1e-6)
    for verts, tris in ((vertices, faces), blob_mesh(np.random.default_rng(0), subdivisions=2)):
        edges: dict[tuple[int, int], int] = {}
        for a, b, c in tris.tolist():
            for edge in ((a, b), (b, c), (c, a)):
                key = (min(edge), max(edge))
                edges[key] = edges.get(key, 0) + 1
        assert set(edges.values()) == {2}
        assert int(tris.max()) == len(verts) - 1
    blob, _ = blob_mesh(np.random.default_rng(0), subdivisions=2)
    assert 0.3 < float(np.linalg.norm(blob, axis=1).min()) < float(
        np.linalg.norm(blob, axis=1).max()) < 2.0


def test_random_scenes_are_deterministic_and_split_dependent() -> None:
    pytest.importorskip("skimage")
    a, b = pt.random_scene(7, "train"), pt.random_scene(7, "train")
    assert (a.kind, a.camera, a.lights, a.shapes) == (b.kind, b.camera, b.lights, b.shapes)
    assert torch.equal(a.textures, b.textures)
    other = pt.random_scene(7, "eval")
    assert not torch.equal(a.textures, other.textures)
    with pytest.raises(ValueError, match="split"):
        pt.random_scene(0, "test")
    with pytest.raises(ValueError, match="kind"):
        pt.random_scene(0, "train", kind="castle")
    for kind in pt.KINDS:
        scene = pt.random_scene(1, "train", kind=kind)
        assert scene.kind == kind and scene.shapes and scene.lights
        assert 40.0 <= scene.camera.fov_deg <= 90.0


# --- shards -----------------------------------------------------------------------------------


def fake_example(scene: Any, size: tuple[int, int], spp: int, max_depth: int,
                 relight: bool = False) -> dict[str, Tensor]:
    """A stand-in for render_example: known tensors derived from the seed."""
    height, width = size
    value = float(scene.seed % 97) / 100.0
    example = {"image": torch.full((3, height, width), value), "albedo": torch.rand(3, height,
                                                                                  width),
               "normals": torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, height,
                                                                              width).clone(),
               "depth": torch.full((1, height, width), 2.0),
               "mask": torch.ones(1, height, width, dtype=torch.bool),
               "fov_deg": torch.tensor(60.0), "seed": torch.tensor(scene.seed),
               "exposure": torch.tensor(1.5), "kind": torch.tensor(0)}
    if relight:
        example["target_image"] = example["image"] * 2
    return example


@pytest.fixture
def stub_renderer(monkeypatch: pytest.MonkeyPatch) -> None:
    """render_mitsuba without Mitsuba: scenes are seeds, examples are :func:`fake_example`."""
    fake = types.SimpleNamespace(__version__="stub", variant=lambda: "stub")
    monkeypatch.setattr(pt, "mitsuba_module", lambda threads=None: fake)
    monkeypatch.setattr(pt, "random_scene",
                        lambda seed, split: types.SimpleNamespace(seed=seed, kind="room"))
    monkeypatch.setattr(pt, "render_example", fake_example)
    monkeypatch.setattr(render_mitsuba, "SHARD_SIZE", 2)


def test_shards_round_trip_resume_and_have_the_umask_mode(tmp_path: Path,
                                                         stub_renderer: None) -> None:
    out = tmp_path / "eval"
    args = ["--out", str(out), "--split", "eval", "--count", "5", "--size", "4", "6",
            "--relight"]
    assert render_mitsuba.main(args) == 0
    paths = sorted(out.glob("shard_*.safetensors"))
    assert [p.name for p in paths] == [f"shard_{i:05d}.safetensors" for i in range(3)]
    for path in [*paths, out / "manifest.json"]:
        assert (path.stat().st_mode & 0o777) == 0o666 & ~current_umask(), path.name
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*"))
    data = pt.read_shards(out)
    seeds = list(range(pt.EVAL_SEED_OFFSET, pt.EVAL_SEED_OFFSET + 5))
    assert data["seed"].tolist() == seeds
    assert data["image"].dtype == torch.float16 and data["image"].shape == (5, 3, 4, 6)
    expected = torch.tensor([s % 97 / 100.0 for s in seeds])
    assert torch.allclose(data["image"][:, 0, 0, 0].float(), expected, atol=1e-3)
    assert torch.allclose(data["target_image"].float(), 2 * data["image"].float(), atol=2e-3)
    manifest = pt.read_manifest(out)
    assert manifest["maps_version"] == pt.MAPS_VERSION and manifest["count"] == 5
    assert sorted(manifest["shards"]) == [p.name for p in paths]
    # A rerun of the same command skips every finished shard (files untouched).
    stamps = [p.stat().st_mtime_ns for p in paths]
    paths[1].unlink()
    assert render_mitsuba.main(args) == 0
    assert paths[1].exists()
    assert [paths[0].stat().st_mtime_ns, paths[2].stat().st_mtime_ns] == [stamps[0], stamps[2]]
    # Other settings, or shards of an older maps version, are not continued.
    assert render_mitsuba.main([*args[:-1], "--spp", "8", "--relight"]) == 2
    manifest_path = out / "manifest.json"
    old = json.loads(manifest_path.read_text())
    del old["maps_version"]
    manifest_path.write_text(json.dumps(old))
    assert render_mitsuba.main(args) == 2


def test_a_failing_scene_is_logged_and_left_out(tmp_path: Path, stub_renderer: None,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    bad = 3

    def render_or_fail(scene: Any, *args: Any, **kwargs: Any) -> dict[str, Tensor]:
        if scene.seed == bad:
            raise RuntimeError("renderer exploded")
        return fake_example(scene, *args, **kwargs)

    monkeypatch.setattr(pt, "render_example", render_or_fail)
    out = tmp_path / "train"
    assert render_mitsuba.main(["--out", str(out), "--count", "4", "--size", "4", "6"]) == 0
    assert pt.read_shards(out)["seed"].tolist() == [0, 1, 2]
    log = capsys.readouterr().out
    assert f"scene {bad} failed" in log and "renderer exploded" in log


def test_read_shards_names_a_shard_with_other_keys(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    with pytest.raises(FileNotFoundError, match="no shard"):
        pt.read_shards(tmp_path)
    save_file({"image": torch.zeros(1, 3, 2, 2), "seed": torch.zeros(1)},
              str(tmp_path / "shard_00000.safetensors"))
    save_file({"image": torch.zeros(1, 3, 2, 2)}, str(tmp_path / "shard_00001.safetensors"))
    with pytest.raises(ValueError, match="shard_00001"):
        pt.read_shards(tmp_path)


def test_real_render_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two path-traced scenes (8x10 px, 1 spp) through the job and back: maps and targets of the
    documented shapes and dtypes, the target at least as bright as the image (light added)."""
    pytest.importorskip("mitsuba")
    monkeypatch.setenv(pt.VARIANT_ENV, pt.SCALAR_VARIANT)
    pt.choose_variant.cache_clear()
    try:
        out = tmp_path / "real"
        assert render_mitsuba.main(["--out", str(out), "--split", "eval", "--count", "2",
                                    "--size", "8", "10", "--spp", "1", "--relight"]) == 0
    finally:
        pt.choose_variant.cache_clear()
    data = pt.read_shards(out)
    shapes = {"image": (2, 3, 8, 10), "albedo": (2, 3, 8, 10), "normals": (2, 3, 8, 10),
              "depth": (2, 1, 8, 10), "mask": (2, 1, 8, 10), "target_image": (2, 3, 8, 10),
              "target_lamp_position": (2, 3), "target_sun_direction": (2, 3), "seed": (2,)}
    for key, shape in shapes.items():
        assert tuple(data[key].shape) == shape, key
    assert data["mask"].dtype == torch.bool and data["depth"].dtype == torch.float16
    added = data["target_image"].float() - data["image"].float()
    assert float(added.mean()) > 0 and float(added.min()) > -0.05
    assert bool(torch.isfinite(data["image"].float()).all())
    assert os.access(out / "shard_00000.safetensors", os.R_OK)
