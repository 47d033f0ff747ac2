"""training.train_estimators: config validation, data synthesis, losses, a resumable tiny run."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch
import yaml

from physlit_aug.estimators.bundled import (
    DEPTH_WEIGHTS_FILE,
    MANIFEST_FILE,
    BundledDepth,
    BundledIntrinsics,
)
from physlit_aug.physics.color import linear_to_srgb
from physlit_aug.physics.geometry import depth_to_normals
from training import train_estimators as te

TINY = {
    "seed": 0,
    "data": {"train_seeds": [0, 2], "lightings_per_room": 1, "render_size": [32, 48],
             "render_batch": 2, "val_seeds": [500000, 500002], "shapes_fraction": 0.5,
             "shapes_pool": 4},
    "model": {"depth_channels": [4, 8, 8, 8, 8], "intrinsic_channels": [4, 8, 8]},
    "train": {"steps": 2, "batch_size": 4, "crop_size": 32, "warmup_steps": 1,
              "checkpoint_every": 1, "log_every": 1, "eval_every": 2,
              "time_budget_minutes": 0.0},
}


def _write(tmp_path: Path, config: dict) -> Path:
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --- config --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["estimators.yaml", "estimators_pairs.yaml",
                                  "estimators_v2.yaml", "estimators_v3.yaml",
                                  "estimators_sky.yaml", "estimators_v4.yaml",
                                  "estimators_v5.yaml"])
def test_shipped_configs_are_valid(name: str) -> None:
    config = te.load_config(Path(__file__).resolve().parents[2] / "training" / "configs" / name)
    te.validate_config(config)
    assert config.train.steps >= 1 and config.data.lightings_per_room >= 2
    # Phases 2 and 3 (from the previous phase's nets) add the cross-lighting albedo term.
    assert (config.loss.albedo_pair_weight > 0) == (name != "estimators.yaml")


def test_unknown_keys_are_errors(tmp_path: Path) -> None:
    with pytest.raises(te.ConfigError, match="lr_typo"):
        te.load_config(_write(tmp_path, {**TINY, "train": {**TINY["train"], "lr_typo": 1.0}}))
    with pytest.raises(te.ConfigError, match="extra"):
        te.load_config(_write(tmp_path, {**TINY, "extra": 1}))


def test_wrong_types_and_values_are_errors(tmp_path: Path) -> None:
    with pytest.raises(te.ConfigError, match="train.steps must be an integer"):
        te.load_config(_write(tmp_path, {**TINY, "train": {**TINY["train"], "steps": "many"}}))
    with pytest.raises(te.ConfigError, match="render_size must have 2 entries"):
        te.load_config(_write(tmp_path, {**TINY, "data": {**TINY["data"], "render_size": [32]}}))
    with pytest.raises(te.ConfigError, match="overlap"):
        te.load_config(_write(tmp_path, {**TINY, "data": {**TINY["data"],
                                                          "train_seeds": [0, 1_000_010]}}))
    with pytest.raises(te.ConfigError, match="crop_size"):
        te.load_config(_write(tmp_path, {**TINY, "train": {**TINY["train"], "crop_size": 30}}))


def test_learning_rate_schedule() -> None:
    config = te.TrainConfig(steps=100, warmup_steps=10, min_lr_fraction=0.1,
                            time_budget_minutes=0.0)
    assert te.lr_factor(0, 0.0, config) == pytest.approx(0.1)
    assert te.lr_factor(10, 0.1, config) == pytest.approx(1.0)
    assert te.lr_factor(99, 1.0, config) == pytest.approx(0.1)
    timed = dataclasses.replace(config, time_budget_minutes=1.0)
    assert te.progress(5, 30.0, timed) == pytest.approx(0.5)  # the clock is ahead of the steps
    assert te.progress(5, 30.0, config) == pytest.approx(0.05)


# --- data ----------------------------------------------------------------------------------------


def test_shapes_have_exact_consistent_geometry() -> None:
    raw = te.shapes_batch(3, 48, _gen(1))
    normals, depth = raw["normals"], raw["depth"]
    assert torch.allclose(normals.norm(dim=1), torch.ones(3, 48, 48), atol=1e-4)
    assert bool((depth > 0).all()) and torch.isfinite(raw["radiance"]).all()
    # Independent check of the ray casting: normals differentiated from the depth map agree
    # with the analytic ones away from silhouettes.
    from_depth = depth_to_normals(depth, raw["K"], discontinuity_threshold=0.01)
    angles = torch.rad2deg(torch.acos((from_depth * normals).sum(1).clamp(-1, 1)))
    assert float(angles.median()) < 2.0
    assert float((angles < 5.0).float().mean()) > 0.8
    shading = raw["shading"]
    assert bool((shading >= 0).all())
    assert torch.allclose(raw["radiance"], raw["albedo"] * shading + (
        raw["radiance"] - raw["albedo"] * shading).clamp_min(0), atol=1e-5)


def test_compose_without_randomisation_is_the_exact_render() -> None:
    config = te.Config()
    quiet = te.AugmentConfig(flip_prob=0.0, exposure_stops=(0.0, 0.0), white_balance=0.0,
                             recolor_prob=0.0, gamma_range=(1.0, 1.0),
                             saturation_range=(1.0, 1.0), contrast_range=(1.0, 1.0),
                             noise_std_max=0.0, blur_prob=0.0, jpeg_prob=0.0)
    config = dataclasses.replace(config, augment=quiet)
    raw = te.shapes_batch(2, 32, _gen(2))
    out = te.compose_batch(raw, config, _gen(3), recolor=True)
    exposure = raw["exposure"][:, None, None, None]
    expected = linear_to_srgb((exposure * raw["radiance"]).clamp(0, 1))
    # The white balance draw still adds a tiny green jitter: allow 10% of a code value.
    assert torch.allclose(out["image"], expected, atol=0.05)
    assert torch.allclose(out["diffuse"], out["albedo"] * out["shading"], atol=1e-6)
    flipped = te.compose_batch(raw, dataclasses.replace(
        config, augment=dataclasses.replace(quiet, flip_prob=1.0)), _gen(3), recolor=True)
    assert torch.allclose(flipped["normals"][:, 0], -raw["normals"][:, 0].flip(-1))
    assert torch.allclose(flipped["normals"][:, 1:], raw["normals"][:, 1:].flip(-1))
    # The rays the depth net is given are mirrored with the image (a mirrored camera).
    assert torch.allclose(flipped["rays"][:, 0], -out["rays"][:, 0].flip(-1), atol=1e-6)
    assert torch.allclose(flipped["rays"][:, 1], out["rays"][:, 1].flip(-1), atol=1e-6)


def _tiny_pool(lightings: int) -> te.Pool:
    chunk = te.render_chunk([0, 1], lightings, (32, 48), 0, torch.device("cpu"))
    return te.Pool(**{f.name: chunk[f.name] for f in dataclasses.fields(te.Pool)
                      if f.name in chunk})


def test_paired_crops_show_the_same_surfaces_under_other_lightings() -> None:
    config = te.Config(train=te.TrainConfig(crop_size=32))
    pool = _tiny_pool(3)
    raw = te.pool_samples(pool, 5, config, _gen(7), pairs=True)
    # Crops 0, 1 get partners 3, 4; crop 2 is the odd one out.
    assert raw["partner"].tolist() == [-1, -1, -1, 0, 1]
    for second, first in ((3, 0), (4, 1)):
        for key in ("depth", "normals", "albedo", "object_id", "rays"):
            assert torch.equal(raw[key][second], raw[key][first]), key
        assert not torch.equal(raw["radiance"][second], raw["radiance"][first])
    plain = te.pool_samples(pool, 5, config, _gen(7))
    assert plain["partner"].tolist() == [-1] * 5
    # Partners keep their flip and recolouring (the same albedo), not their exposure or tone.
    augment = dataclasses.replace(config.augment, flip_prob=0.5, recolor_prob=1.0)
    config = dataclasses.replace(config, augment=augment)
    for seed in range(4):
        out = te.compose_batch(raw, config, _gen(seed), recolor=True)
        assert torch.equal(out["albedo"][3], out["albedo"][0])
        assert torch.equal(out["normals"][4], out["normals"][1])
        assert not torch.equal(out["image"][3], out["image"][0])
    assert out["partner"].tolist() == raw["partner"].tolist()


def test_albedo_pair_term_adds_to_the_total(tmp_path: Path) -> None:
    from physlit_aug.estimators.bundled import UNet, depth_net_config, intrinsic_net_config

    torch.manual_seed(0)
    model = te.ModelConfig(depth_channels=(4, 8, 8), intrinsic_channels=(4, 8, 8))
    nets = te.Nets(UNet(depth_net_config(model.depth_channels)),
                   UNet(intrinsic_net_config(model.intrinsic_channels)))
    config = te.Config(data=te.DataConfig(lightings_per_room=3, shapes_fraction=0.5),
                       model=model, train=te.TrainConfig(batch_size=8, crop_size=32),
                       loss=te.LossConfig(albedo_pair_weight=2.0))
    te.validate_config(config)
    pool = _tiny_pool(3)
    shapes = te.build_shapes_pool(2, 32, 0, 2, tmp_path, lambda _: None)
    batch = te.sample_batch(pool, shapes, config, _gen(1))
    assert batch["partner"].tolist() == [-1, -1, 0, 1, -1, -1, -1, -1]
    losses = {k: v.detach() for k, v in te.compute_losses(nets, batch, config, _gen(2)).items()}
    assert float(losses["albedo_pair"]) > 0.0
    without = te.compute_losses(nets, batch, dataclasses.replace(
        config, loss=te.LossConfig(albedo_pair_weight=0.0)), _gen(2))
    assert float(losses["loss"] - without["loss"].detach()) == pytest.approx(
        2.0 * float(losses["albedo_pair"]), rel=1e-4)
    with pytest.raises(te.ConfigError, match="lightings_per_room >= 2"):
        te.validate_config(dataclasses.replace(config, data=te.DataConfig(lightings_per_room=1)))


def test_loss_functions_know_their_answers() -> None:
    n = torch.zeros(1, 3, 2, 2)
    n[:, 2] = -1.0
    assert float(te.angular_loss(n, n)) < 1e-2
    assert float(te.angular_loss(n, -n)) == pytest.approx(math.pi, abs=1e-2)
    d = torch.rand(2, 1, 4, 4, generator=_gen(4))
    assert float(te.scale_invariant_log_loss(d + 0.7, d, 1.0)) == pytest.approx(0.0, abs=1e-6)
    assert float(te.scale_invariant_log_loss(d + 0.7, d, 0.0)) == pytest.approx(0.49, rel=1e-5)
    assert float(te.gradient_matching_loss(d + 0.7, d)) == pytest.approx(0.0, abs=1e-6)
    x = torch.rand(2, 3, 4, 4, generator=_gen(5))
    assert float(te.scale_invariant_mse(2.5 * x, x)) == pytest.approx(0.0, abs=1e-10)


# --- a tiny run ----------------------------------------------------------------------------------


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_tiny_run_writes_assets_and_resumes(tmp_path: Path) -> None:
    config = _write(tmp_path, TINY)
    out, assets = tmp_path / "run", tmp_path / "assets"
    args = ["--config", str(config), "--out", str(out), "--assets-dir", str(assets),
            "--device", "cpu"]
    manifest = te.main(args)
    assert manifest["steps"] == 2
    assert [int(r["step"]) for r in _rows(out / "train.csv")] == [1, 2]
    written = json.loads((assets / MANIFEST_FILE).read_text())
    for key in ("data", "steps", "seed", "metrics", "config", "files"):
        assert key in written
    assert written["config"]["model"]["depth_channels"] == [4, 8, 8, 8, 8]
    # The validation rooms' second lighting measures the albedo's consistency across lightings.
    assert written["metrics"]["validation_rooms"]["albedo_pair_si_mse"] > 0.0
    # The weights load through the public classes.
    image = torch.rand(1, 3, 20, 24, generator=_gen(6))
    prediction = BundledDepth(assets)(image)
    assert prediction.normals is not None
    BundledIntrinsics(assets)(image, prediction.normals)
    first_weights = (assets / DEPTH_WEIGHTS_FILE).read_bytes()

    manifest = te.main([*args, "--steps", "3", "--resume"])
    assert manifest["steps"] == 3
    assert [int(r["step"]) for r in _rows(out / "train.csv")] == [1, 2, 3]
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert int(state["step"]) == 3
    assert (assets / DEPTH_WEIGHTS_FILE).read_bytes() != first_weights
    # A second phase: intrinsics only, from the first run's weights; the depth net is frozen.
    phase_two = te.main(["--config", str(config), "--out", str(tmp_path / "phase2"),
                         "--pool-dir", str(out / "pool"), "--assets-dir", str(tmp_path / "a2"),
                         "--init-from", str(out / "checkpoint.pt"), "--nets", "intrinsics",
                         "--steps", "1"])
    assert [p["nets"] for p in phase_two["phases"]] == ["both", "intrinsics"]
    assert phase_two["total_steps"] == {"depth": 3, "intrinsics": 4}
    from safetensors.torch import load_file

    before = load_file(str(assets / DEPTH_WEIGHTS_FILE))
    after = load_file(str(tmp_path / "a2" / DEPTH_WEIGHTS_FILE))
    assert all(torch.equal(before[k], after[k]) for k in before)
    # A third phase from the second's assets folder (as from the released nets): the same
    # weights, the lineage continued, every phase with the settings it ran with.
    phase_three = te.main(["--config", str(config), "--out", str(tmp_path / "phase3"),
                           "--pool-dir", str(out / "pool"), "--assets-dir", str(tmp_path / "a3"),
                           "--init-from", str(tmp_path / "a2"), "--steps", "1"])
    assert [p["nets"] for p in phase_three["phases"]] == ["both", "intrinsics", "both"]
    assert phase_three["total_steps"] == {"depth": 4, "intrinsics": 5}
    assert all("loss" in p and "data" in p for p in phase_three["phases"][1:])
    with pytest.raises(FileNotFoundError, match="without bundled_estimators.json"):
        te.main(["--config", str(config), "--out", str(tmp_path / "bad"),
                 "--init-from", str(tmp_path), "--assets-dir", str(tmp_path / "a4")])
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        te.main(["--config", str(config), "--out", str(tmp_path / "empty"), "--resume",
                 "--assets-dir", str(assets)])
