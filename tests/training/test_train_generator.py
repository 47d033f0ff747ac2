"""The embedded generator's trainer: config checks, a tiny run, resuming, loadable output."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
import yaml

from physlit_aug.latent import scene_latent
from physlit_aug.latent.loaders import load_generator, save_generator
from training import train_generator as tg

TINY = {
    "threads": 1,
    "data": {"pool_size": 6, "refresh_per_step": 1, "supersample": 1, "render_chunk": 8},
    "model": {"resolution": 16, "w_dim": 16, "mapping_layers": 1, "channel_base": 64,
              "channel_max": 8},
    "train": {"steps": 2, "batch_size": 3, "checkpoint_every": 1, "log_every": 1,
              "eval_every": 1, "assets_every": 100, "time_budget_minutes": 0.0},
    "eval": {"num_latents": 2},
}


def _config(tmp_path: Path, overrides: dict[str, object] | None = None) -> Path:
    raw = json.loads(json.dumps(TINY))
    raw["output"] = {"assets_dir": str(tmp_path / "assets")}
    for section, values in (overrides or {}).items():
        if isinstance(values, dict):
            raw.setdefault(section, {}).update(values)
        else:
            raw[section] = values
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_shipped_config_is_valid() -> None:
    config = tg.load_config(Path(__file__).resolve().parents[2] / "training/configs/generator.yaml")
    assert config.model.resolution == 64
    assert tg.weights_megabytes(tg.build_generator(config.model)) < tg.MAX_WEIGHTS_MB


def test_continuation_config_is_the_generator_config_but_budget_and_assets() -> None:
    configs = Path(__file__).resolve().parents[2] / "training/configs"
    base = tg.load_config(configs / "generator.yaml")
    cont = tg.load_config(configs / "generator_continue.yaml")
    assert cont.model == base.model and cont.data == base.data and cont.loss == base.loss
    assert cont.output.assets_dir != base.output.assets_dir  # never over the bundled weights
    assert cont.train.time_budget_minutes > 0


@pytest.mark.parametrize("overrides, match", [
    ({"train": {"stepz": 3}}, r"unknown key\(s\) \['stepz'\] in train"),
    ({"colour": 1}, r"unknown key\(s\) \['colour'\]"),
    ({"train": {"steps": "many"}}, "train.steps must be an integer"),
    ({"model": {"resolution": 48}}, "power of two"),
    ({"data": {"pool_size": 2}}, "pool_size"),
])
def test_bad_config_is_an_error(tmp_path: Path, overrides: dict[str, object],
                                match: str) -> None:
    with pytest.raises(tg.ConfigError, match=match):
        tg.load_config(_config(tmp_path, overrides))


def test_two_steps_then_resume_writes_a_loadable_generator(tmp_path: Path) -> None:
    config, out = _config(tmp_path), tmp_path / "run"
    tg.main(["--config", str(config), "--out", str(out), "--device", "cpu"])
    first = torch.load(out / "checkpoint.pt", weights_only=True)
    assert first["step"] == 2
    manifest = tg.main(["--config", str(config), "--out", str(out), "--steps", "3",
                        "--resume"])
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3 and manifest["steps"] == 3
    with open(out / "train.csv") as handle:
        assert [int(row["step"]) for row in csv.DictReader(handle)] == [1, 2, 3]
    # The asset is G_ema of the last checkpoint and loads with the library's loader.
    assets = tmp_path / "assets"
    G = load_generator(assets / tg.WEIGHTS_NAME)
    reference = tg.build_generator(tg.load_config(config).model)
    reference.load_state_dict(state["G_ema"])
    z = scene_latent.latent_seed_z([1, 2])
    with torch.no_grad():
        assert torch.equal(G(z), reference.eval()(z))
    assert G.z_dim == scene_latent.Z_DIM and G.img_resolution == 16
    saved = json.loads((assets / tg.MANIFEST_NAME).read_text())
    assert saved["steps"] == 3 and {"psnr_db", "ssim", "mean_image_psnr_db"} <= set(
        saved["metrics"])
    assert (assets / tg.SAMPLES_NAME).stat().st_size > 0


def test_init_starts_from_a_saved_generator_and_refuses_another_architecture(
        tmp_path: Path) -> None:
    config = _config(tmp_path, {"train": {"steps": 1, "lr": 1e-6}})
    source = tg.build_generator(tg.load_config(config).model)
    with torch.no_grad():
        for p in source.parameters():
            p.add_(0.5)  # far from any fresh initialisation
    save_generator(source, tmp_path / "start.safetensors")
    manifest = tg.main(["--config", str(config), "--out", str(tmp_path / "run"), "--device",
                        "cpu", "--init", str(tmp_path / "start.safetensors")])
    assert manifest["init"]["path"] == str(tmp_path / "start.safetensors")
    assert len(manifest["init"]["sha256"]) == 64
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    # One step at lr 1e-6 from the saved weights: still those weights, not a fresh network
    # (parameters; the w_avg buffer tracks the batch in training, as it should).
    for name, value in source.named_parameters():
        torch.testing.assert_close(state["G_ema"][name], value.detach(), atol=1e-4, rtol=0)
    (tmp_path / "other").mkdir()
    other_config = _config(tmp_path / "other", {"model": {"w_dim": 8}})
    other = tg.build_generator(tg.load_config(other_config).model)
    save_generator(other, tmp_path / "other.safetensors")
    with pytest.raises(tg.ConfigError, match="does not match the config's model"):
        tg.main(["--config", str(config), "--out", str(tmp_path / "run2"), "--device", "cpu",
                 "--init", str(tmp_path / "other.safetensors")])


def test_sample_grid_puts_generated_left_of_render() -> None:
    count = tg.GRID_ROOMS * tg.GRID_LIGHTINGS
    generated, rendered = torch.zeros(count, 3, 4, 4), torch.ones(count, 3, 4, 4)
    grid = tg.sample_grid(generated, rendered)
    assert grid.shape == (3, tg.GRID_ROOMS * 6, tg.GRID_LIGHTINGS * 10)
    assert grid[:, :4, :4].max() == 0 and grid[:, :4, 4:8].min() == 1


def test_grid_rows_share_the_room_and_vary_the_lighting() -> None:
    z = tg.grid_latents().reshape(tg.GRID_ROOMS, tg.GRID_LIGHTINGS, -1)
    assert torch.equal(z[:, 0, scene_latent.LAYOUT_SLICE], z[:, 1, scene_latent.LAYOUT_SLICE])
    assert not torch.equal(z[0, 0, scene_latent.LIGHTING_SLICE],
                           z[0, 1, scene_latent.LIGHTING_SLICE])


def test_regression_losses_vanish_on_identical_images() -> None:
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    parts = tg.regression_losses(x, x, tg.LossConfig())
    assert float(parts["total"].abs()) < 1e-6
    assert float(tg.regression_losses(x, 1 - x, tg.LossConfig())["l1"]) > 0.1
