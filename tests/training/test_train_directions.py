"""Direction learning: configs, loss terms, gradient flow, a tiny run that resumes, DDP."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from physlit_aug import lighting
from physlit_aug.latent.directions import DirectionBank, shading_change
from physlit_aug.latent.loaders import load_generator, save_generator
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.physics.color import srgb_to_linear
from training import directions_targets, losses
from training import train_directions as td
from training.config import ConfigError, parse_section

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "training" / "configs"


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def generator_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    G = Generator(12, 0, 16, 32, 3, mapping_kwargs={"num_layers": 2},
                  synthesis_kwargs={"channel_base": 256, "channel_max": 16})
    path = tmp_path_factory.mktemp("gen") / "G.safetensors"
    save_generator(G, path)
    return path


def _tiny(name: str, tmp_path: Path, generator: Path, **train: object) -> Path:
    raw = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
    raw["generator"] = str(generator)
    raw["method"]["num_directions"] = 3
    raw["train"].update({"iterations": 2, "batch_size": 3, "checkpoint_every": 1,
                         "log_every": 1, "sample_every": 100, "time_budget_minutes": 0.0,
                         "validation_batches": 1, **train})
    if "retinex_iterations" in raw.get("estimators", {}):
        raw["estimators"]["retinex_iterations"] = 3
    raw["output"] = {"out": str(tmp_path / name)}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


# --- configs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["impl1", "impl2", "stylitgan_baseline"])
def test_shipped_configs_parse(name: str) -> None:
    config = td.load_config(CONFIGS / f"{name}.yaml")
    assert config.name == name
    assert config.method.kind == {"impl1": "impl1", "impl2": "impl2"}.get(name, "baseline")


def test_unknown_keys_and_inconsistent_configs_are_errors(tmp_path: Path) -> None:
    raw = yaml.safe_load((CONFIGS / "impl2.yaml").read_text())
    raw["train"]["learning_rate"] = 0.1
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['learning_rate'\] in train"):
        td.load_config(path)
    raw = yaml.safe_load((CONFIGS / "stylitgan_baseline.yaml").read_text())
    raw["loss"]["photometric"] = 1.0
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="baseline has no physics"):
        td.load_config(path)
    raw = yaml.safe_load((CONFIGS / "impl1.yaml").read_text())
    raw["method"]["light_conditioned"] = True
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="lambert_phong"):
        td.load_config(path)
    raw = yaml.safe_load((CONFIGS / "impl2.yaml").read_text())
    raw["train"]["alpha"] = [1.0]
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"train.alpha must have 2 entries"):
        td.load_config(path)
    raw = yaml.safe_load((CONFIGS / "impl2.yaml").read_text())
    raw["train"]["lr_schedule"] = "step"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="train.lr_schedule must be constant or cosine"):
        td.load_config(path)
    for key, value, message in (("weighting", "sigmoid", "method.weighting must be one of"),
                                ("condition", "target", "method.condition must be one of")):
        raw = yaml.safe_load((CONFIGS / "impl2.yaml").read_text())
        raw["method"][key] = value
        path.write_text(yaml.safe_dump(raw))
        with pytest.raises(ConfigError, match=message):
            td.load_config(path)
    raw = yaml.safe_load((CONFIGS / "impl2.yaml").read_text())
    raw["method"].update(condition="change", light_conditioned=False)
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="condition change needs method.light_conditioned"):
        td.load_config(path)
    raw["method"].update(condition="shading", weights_per="block")
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="method.weights_per must be one of"):
        td.load_config(path)
    raw = yaml.safe_load((CONFIGS / "impl2.yaml").read_text())
    raw["loss"]["lpips_weights"] = "lpips_vgg.pth"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match="loss.lpips_weights needs loss.vgg_weights"):
        td.load_config(path)


def test_perceptual_term_from_local_weights_and_the_log_says_which(
        tmp_path: Path, vgg16_features: tuple[Path, torch.nn.Sequential]) -> None:
    vgg = str(vgg16_features[0])
    lin = tmp_path / "lpips_vgg.pth"
    torch.save({f"lin{i}.model.1.weight": torch.full((1, c, 1, 1), 0.1)
                for i, c in enumerate((64, 128, 256, 512, 512))}, lin)
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    y = x.flip(-1)
    lines: list[str] = []
    seen = {}
    for name, extra in (("ssim", {}), ("vgg", {"vgg_weights": vgg}),
                        ("lpips", {"vgg_weights": vgg, "lpips_weights": str(lin)})):
        config = td.Config(loss=td.LossConfig(**extra))
        features = td.build_perceptual(config, torch.device("cpu"), lines.append)
        seen[name] = float(losses.perceptual_loss(x, y, features))
        assert losses.perceptual_loss(x, x, features).abs() < 1e-6
    assert ["multi-scale SSIM" in lines[0], "VGG16 features" in lines[1],
            "LPIPS" in lines[2]] == [True] * 3
    assert all(v > 0 for v in seen.values()) and len(set(seen.values())) == 3


def test_learning_rate_schedules() -> None:
    constant = td.TrainConfig(lr=0.02, iterations=100)
    assert {td.learning_rate(constant, step) for step in range(100)} == {0.02}
    cosine = td.TrainConfig(lr=0.02, iterations=100, lr_schedule="cosine")
    rates = [td.learning_rate(cosine, step) for step in range(101)]
    assert rates[0] == 0.02 and rates[100] == 0.0
    assert math.isclose(rates[50], 0.01) and math.isclose(rates[25] + rates[75], 0.02)
    assert all(a > b for a, b in itertools.pairwise(rates))


def test_command_line_overrides(tmp_path: Path, generator_path: Path) -> None:
    args = td.parse_args(["--config", "x", "--iterations", "7", "--out", str(tmp_path),
                          "--device", "cpu", "--generator", str(generator_path)])
    config = td.apply_overrides(td.load_config(CONFIGS / "impl2.yaml"), args)
    assert (config.train.iterations, config.output.out, config.device, config.generator) == (
        7, str(tmp_path), "cpu", str(generator_path))
    with pytest.raises(ConfigError, match="--iterations"):
        td.apply_overrides(config, td.parse_args(["--config", "x", "--iterations", "0"]))


# --- loss terms ---------------------------------------------------------------------------------

def test_loss_terms_know_their_answers() -> None:
    flat = torch.zeros(1, 3, 6, 6)
    flat[:, 2] = -1.0
    # Geometric: a shading ramp on a plane costs; the same step across a crease is free.
    ramp = torch.ones(1, 1, 6, 6)
    ramp[..., 3:] = 2.0
    creased = flat.clone()
    creased[:, 0, :, 3:] = 0.8
    creased[:, 2, :, 3:] = -0.6
    assert losses.geometric_loss(ramp, flat) > 10 * losses.geometric_loss(ramp, creased)
    # Photometric is relative: doubling both shadings changes nothing.
    s = torch.rand(1, 1, 5, 5, generator=_gen()) + 0.5
    t = torch.rand(1, 1, 5, 5, generator=_gen(1)) + 0.5
    assert math.isclose(losses.photometric_loss(s, t), losses.photometric_loss(2 * s, 2 * t),
                        rel_tol=0.02)
    # Distinction at chance is ln K; confident and right is ~0.
    assert math.isclose(losses.distinction_loss(torch.zeros(4, 5), torch.arange(4)),
                        math.log(5), rel_tol=1e-6)
    assert losses.distinction_loss(20 * torch.eye(4), torch.arange(4)) < 1e-6
    # Diversity: identical effects of different directions -> 1; orthogonal -> 0.
    e = torch.randn(1, 3, 4, 4, generator=_gen(2))
    assert math.isclose(losses.diversity_loss(e.expand(2, -1, -1, -1), torch.tensor([0, 1])),
                        1.0, rel_tol=1e-5)
    a = torch.tensor([[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]])
    assert losses.diversity_loss(a, torch.tensor([0, 1])) < 1e-12
    assert losses.diversity_loss(a, torch.tensor([0, 0])) == 0.0  # same direction: no pair
    # Magnitude and saturation.
    assert losses.magnitude_penalty(torch.full((2, 3, 4), 0.5)) == 1.0
    assert losses.saturation_penalty(torch.rand(2, 3, 4, 4)) == 0.0
    x = torch.rand(1, 3, 16, 16, generator=_gen(3))
    assert losses.structural_loss(x, x) < 1e-6 < losses.structural_loss(x, x.flip(-1))
    assert losses.perceptual_loss(x, 0.5 * x, lambda a, b: (a - b).abs().sum()) == (
        0.5 * x).sum()


# --- gradient flow ------------------------------------------------------------------------------

def _model_and_batch(name: str, tmp_path: Path, generator_path: Path, alpha: float = 1.5
                     ) -> tuple[td.DirectionModel, dict[str, object], td.Config, td.Estimators]:
    config = td.load_config(_tiny(name, tmp_path, generator_path, alpha=[alpha, alpha]))
    torch.manual_seed(0)
    model = td.DirectionModel(load_generator(config.generator), config)
    estimators = td.make_estimators(config, seed=0)
    lights = td.fixed_lights(config) if config.physics.renderer == "lambert_phong" else None
    batch = td.draw_batch(model, estimators, config, _gen(5), lights, torch.device("cpu"))
    batch["scale_invariant"] = config.loss.photometric_scale_invariant
    return model, batch, config, estimators


def test_targets_scale_with_the_edit_strength(tmp_path: Path, generator_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    # Every target is the product's relight by the drawn change at strength alpha / alpha_ref
    # (alpha_ref: the middle of train.alpha, here 2): weaker edits aim at smaller changes.
    # (The image change itself need not grow monotonically with the strength: a turned
    # environment can look more like the original at a larger angle.)
    calls: list[tuple[lighting.RelightParams, torch.Tensor]] = []

    def recording(params: lighting.RelightParams, strength: torch.Tensor
                  ) -> lighting.RelightParams:
        calls.append((params, strength))
        return lighting.scale_change(params, strength)

    monkeypatch.setattr(directions_targets, "scale_change", recording)
    config = td.load_config(_tiny("impl2", tmp_path, generator_path, alpha=[0.0, 4.0]))
    model = td.DirectionModel(load_generator(config.generator), config)
    estimators = td.make_estimators(config, seed=0)
    drawn = td.draw_batch(model, estimators, config, _gen(5), None, torch.device("cpu"))
    assert len(calls) == 2  # the light-conditioned target, then the per-direction one
    for params, strength in calls:
        torch.testing.assert_close(strength, drawn["alpha"] / 2.0)
        assert params.batch_size == drawn["alpha"].shape[0]
    # The per-direction change is direction k's fixed change, at its full size for alpha_ref.
    fixed = td.direction_params(config)
    torch.testing.assert_close(calls[1][0].azimuth_deg, fixed.azimuth_deg[drawn["k"]])
    monkeypatch.undo()
    scaled = lighting.scale_change(calls[1][0], drawn["alpha"] / 2.0)
    context = estimators.relighter.prepare(drawn["image"], drawn["scene"])
    torch.testing.assert_close(drawn["k_target"], estimators.relighter.transform(
        drawn["image"], drawn["scene"], scaled, context=context))
    # impl2's bank reads where the whole change (strength 1) changes the image: alpha scales it.
    assert model.bank.condition == "shading"
    whole = estimators.relighter.transform(drawn["image"], drawn["scene"], calls[0][0],
                                           context=context)
    torch.testing.assert_close(drawn["target_sh"][:, 27:], shading_change(drawn["image"], whole))


def test_a_change_bank_carries_the_prior_of_its_changes(tmp_path: Path,
                                                        generator_path: Path) -> None:
    config = td.load_config(_tiny("impl2", tmp_path, generator_path))
    config = dataclasses.replace(config, method=dataclasses.replace(config.method,
                                                                    condition="change"))
    model = td.DirectionModel(load_generator(config.generator), config)
    estimators = td.make_estimators(config, seed=0)
    state = estimators.relighter.generator.get_state()
    prior = td.condition_prior(model, estimators, config, torch.device("cpu"))
    assert prior["samples"] == td.CONDITION_PRIOR_DRAWS and len(prior["mean"]) == 27
    assert torch.equal(estimators.relighter.generator.get_state(), state)  # stream restored
    assert prior == td.condition_prior(model, estimators, config, torch.device("cpu"))


def test_kept_exposure_targets_keep_the_image_brightness(tmp_path: Path,
                                                        generator_path: Path) -> None:
    def brightness_change(keep: bool) -> torch.Tensor:
        folder = tmp_path / str(keep)
        folder.mkdir()
        config = td.load_config(_tiny("impl2", folder, generator_path, batch_size=6))
        config = dataclasses.replace(config, physics=dataclasses.replace(config.physics,
                                                                         keep_exposure=keep))
        model = td.DirectionModel(load_generator(config.generator), config)
        batch = td.draw_batch(model, td.make_estimators(config, seed=0), config, _gen(5), None,
                              torch.device("cpu"))
        mean = [srgb_to_linear(batch[key]).mean((1, 2, 3)) for key in ("image", "k_target")]
        return torch.log2(mean[1] / mean[0]).abs()

    kept, varied = brightness_change(True), brightness_change(False)
    # The re-metering keeps the metered exposure, not the linear mean this measures: each kept
    # draw stays within half a stop (0.06-0.36 with the bundled estimators), the varied ones not.
    assert float(kept.max()) < 0.5, kept
    assert float(varied.mean()) > 2 * float(kept.mean()), (kept, varied)


def _estimator_parameters(estimators: td.Estimators) -> list[torch.nn.Parameter]:
    found: list[torch.nn.Parameter] = []
    for obj in (estimators.decomposer, estimators.relighter.depth_estimator):
        for value in vars(obj).values():
            if isinstance(value, torch.nn.Module):
                found += list(value.parameters())
    return found


@pytest.mark.parametrize("name", ["impl2", "impl1", "stylitgan_baseline"])
def test_every_configured_term_reaches_the_trainable_parameters(
        name: str, tmp_path: Path, generator_path: Path) -> None:
    # A strong edit so that the saturation term is active too.
    model, batch, config, estimators = _model_and_batch(name, tmp_path, generator_path, 25.0)
    weights = td.loss_weights(config)
    parts = model(batch, weights, None)
    configured = {t for t in td.TERMS if weights[t] > 0}
    assert configured == set(parts) - {"total", *td.DIAGNOSTICS}, (
        "a configured term was not computed")
    # Beside the terms: the light-conditioned edits' own photometric term (impl2 only).
    assert ("photometric_light" in parts) == config.method.light_conditioned
    if config.method.light_conditioned:
        with torch.no_grad():
            alpha = batch["alpha"].view(-1, 1, 1)
            edit = model.synthesize(batch["ws"] + alpha * model.bank.delta(batch["target_sh"]))
            by_hand = losses.photometric_loss(
                td.image_shading(edit.clamp(0.0, 1.0), batch["scene"].albedo),
                batch["target_shading"])
        assert torch.allclose(parts["photometric_light"], by_hand)
    # The total is exactly the weighted sum: dropping any term changes it.
    total = sum(weights[t] * parts[t] for t in configured)
    assert torch.allclose(parts["total"], total)
    params = td.trainable_parameters(model)
    for term in configured:
        assert float(parts[term].detach()) > 0, term
        grads = torch.autograd.grad(parts[term], params, retain_graph=True, allow_unused=True)
        norm = sum(float(g.abs().sum()) for g in grads if g is not None)
        assert norm > 0, f"{term} sends no gradient to the directions/classifier/encoder"
    parts["total"].backward()
    assert model.bank.coarse.grad is not None and float(model.bank.coarse.grad.abs().sum()) > 0
    # Frozen: the generator (unless configured) and every estimator parameter.
    assert all(p.grad is None for p in model.G.parameters())
    frozen = _estimator_parameters(estimators)
    if config.estimators.normals == "bundled":
        assert frozen, "the bundled estimators were not found"
    assert all(p.grad is None for p in frozen)


def test_generator_is_trained_only_when_configured(tmp_path: Path, generator_path: Path) -> None:
    model, _, config, _ = _model_and_batch("stylitgan_baseline", tmp_path, generator_path)
    assert not any(p.requires_grad for p in model.G.parameters())
    config = dataclasses.replace(config, method=dataclasses.replace(config.method,
                                                                    train_generator=True))
    trained = td.DirectionModel(load_generator(config.generator), config)
    assert all(p.requires_grad for p in trained.G.parameters())
    assert len(td.trainable_parameters(trained)) > len(td.trainable_parameters(model))


# --- runs ---------------------------------------------------------------------------------------

def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_tiny_run_writes_outputs_and_resumes(tmp_path: Path, generator_path: Path) -> None:
    config_path = _tiny("impl2", tmp_path, generator_path)
    out = tmp_path / "impl2"
    td.main(["--config", str(config_path), "--iterations", "2"])
    for name in ("checkpoint.pt", "train.csv", "curves.png", "samples_alpha.png",
                 "samples_grid.png", "directions.safetensors", "directions.json", "log.txt"):
        assert (out / name).is_file(), name
    assert [r["step"] for r in _rows(out / "train.csv")] == ["1", "2"]
    first = _rows(out / "validation.csv")
    assert [r["step"] for r in first] == ["0", "2"]  # before training and at the end
    metrics = td.main(["--config", str(config_path), "--iterations", "3", "--resume"])
    assert metrics["iterations"] == 3.0
    assert [r["step"] for r in _rows(out / "train.csv")] == ["1", "2", "3"]
    assert [r["step"] for r in _rows(out / "validation.csv")] == ["0", "2", "3"]
    # The fixed validation batches score the same initial bank the same way after a resume.
    assert metrics["val_photometric_first"] == pytest.approx(float(first[0]["photometric"]))
    assert metrics["val_photometric_reduction"] == pytest.approx(
        1.0 - metrics["val_photometric_last"] / metrics["val_photometric_first"])
    assert metrics["val_photometric_light_reduction"] == pytest.approx(
        1.0 - metrics["val_photometric_light_last"] / metrics["val_photometric_light_first"])
    assert "resumed from" in (out / "log.txt").read_text()
    G = load_generator(generator_path)
    bank = DirectionBank.load(out / "directions.safetensors", generator=G)
    assert bank.num_directions == 3 and bank.metrics["iterations"] == 3.0
    prior = bank.lighting_prior
    assert prior["kind"] == "gaussian_sh" and len(prior["mean"]) == 27
    # impl2 conditions on the lighting change and the target's shading change: its latent mode
    # follows a physics relighting of each image, so it needs no prior of changes.
    assert (bank.weighting, bank.condition) == ("linear", "shading")
    assert bank.condition_prior == {}
    assert bank.training_config["config"]["method"]["kind"] == "impl2"
    meta = json.loads((out / "directions.json").read_text())
    assert meta["generator"]["sha256"] == bank.generator_identity["sha256"]


def test_torchrun_with_two_processes(tmp_path: Path, generator_path: Path) -> None:
    config_path = _tiny("stylitgan_baseline", tmp_path, generator_path)
    torchrun = Path(sys.executable).parent / "torchrun"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        [str(torchrun), "--nproc_per_node=2", "--master_port=29533", "-m",
         "training.train_directions", "--config", str(config_path), "--iterations", "2"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    out = tmp_path / "stylitgan_baseline"
    assert "world 2" in (out / "log.txt").read_text()
    assert (out / "directions.safetensors").is_file()
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert len(state["rng"]) == 2  # one random stream per rank, resumable


def test_the_bundled_bank_is_the_impl2_config_run() -> None:
    from physlit_aug.latent.relight import DEFAULT_DIRECTIONS_PATH

    bank = DirectionBank.load(DEFAULT_DIRECTIONS_PATH)
    # Read back through today's config (keys added since take their defaults; a bank that
    # records no severity scale was trained at version 1).
    from physlit_aug.latent.editing import UNRECORDED_SEVERITY_SCALE

    config = dict(bank.training_config["config"])
    config["physics"] = {"severity_scale": UNRECORDED_SEVERITY_SCALE, **config["physics"]}
    recorded = td.as_dict(parse_section(td.Config, config))
    shipped = td.as_dict(td.load_config(CONFIGS / "impl2.yaml"))
    for section in ("method", "estimators", "physics", "train", "loss"):
        assert recorded[section] == shipped[section], section
    assert (bank.weighting, bank.condition) == ("linear", "shading")
    # Its latent mode relights with the physics mode's fit of each image's own lighting.
    from physlit_aug.latent.relight import trained_physics
    from physlit_aug.relighting import FIT_SMOOTHNESS

    assert trained_physics(bank)["fit_smoothness"] == FIT_SMOOTHNESS
    # ... and draws at the severity table it was trained at (version 1: it records none).
    assert trained_physics(bank)["severity_scale"] == 1
