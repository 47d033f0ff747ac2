"""Estimator metrics off our renderer's domain (training/estimators_transfer.py)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor

from physlit_aug.estimators.base import DepthPrediction
from physlit_aug.estimators.bundled import (
    ASSETS_DIR,
    DEPTH_WEIGHTS_FILE,
    INTRINSICS_WEIGHTS_FILE,
    MANIFEST_FILE,
)
from physlit_aug.physics.geometry import DEFAULT_FOV_DEG
from physlit_aug.scenes.mitsuba import EVAL_SEED_OFFSET
from training import estimators_transfer as et
from training import eval_estimators


def _shard(folder: Path, seeds: list[int], size: tuple[int, int] = (12, 16)) -> dict[str, Tensor]:
    from safetensors.torch import save_file

    n = len(seeds)
    g = torch.Generator().manual_seed(0)
    normals = torch.nn.functional.normalize(
        torch.randn(n, 3, *size, generator=g) + torch.tensor([0.0, 0.0, -2.0]).view(1, 3, 1, 1),
        dim=1)
    mask = torch.ones(n, 1, *size, dtype=torch.bool)
    mask[:, :, :3] = False  # sky
    tensors = {"image": torch.rand(n, 3, *size, generator=g).half(),
               "albedo": torch.rand(n, 3, *size, generator=g).half(),
               "normals": normals.half(),
               "depth": (1.0 + torch.rand(n, 1, *size, generator=g)).half(),
               "mask": mask, "fov_deg": torch.linspace(45.0, 80.0, n),
               "seed": torch.tensor(seeds, dtype=torch.int64),
               "kind": torch.arange(n, dtype=torch.int64) % 6}
    folder.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(folder / "shard_00000.safetensors"))
    return tensors


def test_masked_metrics_ignore_invalid_pixels_and_know_their_answers() -> None:
    depth = 1.0 + torch.rand(2, 1, 6, 8, generator=torch.Generator().manual_seed(1))
    mask = torch.ones_like(depth, dtype=torch.bool)
    mask[:, :, 0] = False
    predicted = 3.0 * depth - 0.5
    predicted[:, :, 0] = 50.0  # wrong only where there is no ground truth
    assert float(et.masked_aligned_absrel(predicted, depth, mask).max()) < 1e-5
    assert float(et.masked_aligned_absrel(predicted, depth, torch.ones_like(mask)).min()) > 0.05
    # The best constant of depths {1, 3}: mean 2, AbsRel (1/1 + 1/3) / 2.
    two = torch.tensor([1.0, 3.0]).view(1, 1, 1, 2)
    assert float(et.masked_constant_absrel(two, torch.ones_like(two, dtype=torch.bool))[0]) \
        == pytest.approx(2.0 / 3.0, rel=1e-5)
    albedo = torch.rand(2, 3, 6, 8)
    wrong = 2.0 * albedo
    wrong[:, :, 0] = 0.0
    assert float(et.masked_si_mse(wrong, albedo, mask).max()) < 1e-10
    assert float(et.masked_si_mse(wrong, albedo, torch.ones_like(mask)).min()) > 1e-4
    up = torch.zeros(1, 3, 2, 2)
    up[:, 2] = -1.0
    tilted = up.clone()
    tilted[:, 0], tilted[:, 2] = math.sin(0.2), -math.cos(0.2)
    metrics = et.normal_metrics(tilted, up, torch.ones(1, 1, 2, 2, dtype=torch.bool))
    assert metrics["normals_median_deg"] == pytest.approx(math.degrees(0.2), abs=1e-3)
    assert metrics["normals_within_11_25"] == 0.0 and metrics["normals_within_30"] == 1.0


def test_best_plane_fits_planes_exactly_and_not_curved_depth() -> None:
    v, u = torch.meshgrid(torch.arange(20.0), torch.arange(30.0), indexing="ij")
    mask = torch.ones(1, 1, 20, 30, dtype=torch.bool)
    plane = (1.0 / (0.3 + 0.01 * u + 0.005 * v))[None, None]  # a tilted 3D plane
    fits = et.best_plane_absrel(plane, mask)
    assert fits["inverse_affine"] < 1e-6 and fits["best"] == fits["inverse_affine"]
    assert fits["depth_affine"] > 1e-3
    bowl = (2.0 + 0.01 * ((u - 15) ** 2 + (v - 10) ** 2))[None, None]
    assert et.best_plane_absrel(bowl, mask)["best"] > 0.05


def test_motorcycle_depth_follows_its_calibration() -> None:
    image, depth, valid, fov = et.motorcycle_rgbd()
    assert image.shape[-2:] == depth.shape[-2:] == (500, 741)
    assert fov == pytest.approx(40.84, abs=0.05)
    assert 0.85 < float(valid.float().mean()) < 1.0
    metres = depth[valid] / 1000.0
    assert 0.5 < float(metres.min()) and float(metres.max()) < 6.0  # a motorbike in a studio


class _Oracle:
    """A depth "estimator" that returns given maps and records the fields of view it was told."""

    def __init__(self, depth: Tensor, normals: Tensor, fovs: list[float], fov: float) -> None:
        self.depth, self.normals = depth, normals
        fovs.append(fov)

    def __call__(self, image: Tensor) -> DepthPrediction:
        return DepthPrediction(depth=self.depth[: image.shape[0]],
                               normals=self.normals[: image.shape[0]], K=None, is_metric=False)


def test_mitsuba_eval_refuses_training_seeds_and_scores_the_truth_perfectly(
        tmp_path: Path) -> None:
    _shard(tmp_path / "train", [5, 6])
    with pytest.raises(ValueError, match="seed 5 is a training seed"):
        et.load_mitsuba_eval(tmp_path / "train")
    _shard(tmp_path / "eval", [EVAL_SEED_OFFSET + i for i in range(3)])
    data = et.load_mitsuba_eval(tmp_path / "eval")
    assert data["image"].shape == (3, 3, 12, 16) and data["mask"][:, :, :3].sum() == 0
    fovs: list[float] = []
    calls: list[int] = []

    def make_depth(fov: float) -> Any:
        calls.append(1)
        index = 0 if len(calls) == 1 else len(calls) - 2  # the true-fov pass goes per image
        if len(calls) == 1:
            return _Oracle(2.0 * data["depth"] + 1.0, data["normals"], fovs, fov)
        return _Oracle(data["depth"][index:index + 1], data["normals"][index:index + 1], fovs,
                       fov)

    def decomposer(image: Tensor, normals: Tensor) -> tuple[Tensor, Tensor]:
        return 0.5 * data["albedo"], torch.ones_like(image[:, :1])

    result = et.mitsuba_metrics(make_depth, decomposer, data)
    assert fovs[0] == DEFAULT_FOV_DEG
    assert fovs[1:] == pytest.approx(data["fov_deg"].tolist())
    for row in ("assumed_fov", "true_fov"):
        assert result["rows"][row]["normals_median_deg"] < 0.1
        assert result["rows"][row]["depth_absrel_aligned"] < 1e-3
    assert result["rows"]["assumed_fov"]["albedo_si_mse"] < 1e-8
    assert result["rows"]["flat normals, constant depth"]["normals_median_deg"] > 10.0
    assert sum(m["scenes"] for m in result["per_kind"].values()) == 3
    text = et.transfer_markdown({"mitsuba": result})
    assert "| assumed_fov | 0.0 |" in text and "| kitchen | 1 |" in text


def test_rgbd_check_scores_the_true_depth_zero_and_the_cli_writes_reports(
        tmp_path: Path) -> None:
    _, depth, _, fov = et.motorcycle_rgbd()
    told: list[float] = []
    result = et.rgbd_check(lambda f: _Oracle(depth, torch.zeros(1, 3, *depth.shape[-2:]), told,
                                              f))
    assert told == pytest.approx([DEFAULT_FOV_DEG, fov])
    assert result["ours_assumed_fov"] < 1e-5
    assert 0.05 < result["plane"]["best"] < result["constant"]
    # The command line with the bundled nets on a two-scene eval folder (no procedural rooms).
    _shard(tmp_path / "eval", [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + 1])
    out = tmp_path / "out"
    assets = tmp_path / "assets"
    assets.mkdir()
    for name in (DEPTH_WEIGHTS_FILE, INTRINSICS_WEIGHTS_FILE):
        shutil.copy(ASSETS_DIR / name, assets / name)
    (assets / MANIFEST_FILE).write_text(json.dumps({"steps": 3, "metrics": {"kept": 1}}))
    eval_estimators.main(["--no-rooms", "--mitsuba", str(tmp_path / "eval"), "--threads", "1",
                          "--out", str(out), "--assets", str(assets), "--record"])
    manifest = json.loads((assets / MANIFEST_FILE).read_text())
    assert manifest["metrics"]["kept"] == 1 and manifest["steps"] == 3
    recorded = manifest["metrics"]["mitsuba_eval"]
    assert recorded["scenes"] == 2 and "--mitsuba" in recorded["command"]
    assert "normals_median_deg" in recorded["assumed_fov"]
    assert "rgbd_stereo_motorcycle" not in manifest["metrics"]
    saved = json.loads((out / "estimators_transfer.json").read_text())
    assert saved["mitsuba"]["scenes"] == 2 and "rgbd" not in saved
    assert 0.0 <= saved["mitsuba"]["rows"]["assumed_fov"]["normals_median_deg"] <= 180.0
    assert "Path-traced scenes" in (out / "estimators_transfer.md").read_text()
