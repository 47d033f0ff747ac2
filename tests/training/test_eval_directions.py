"""Direction evaluation: the physics residual and the distinction probe know their answers; a
bank evaluates end to end."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import yaml

from physlit_aug.latent import scene_latent
from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.loaders import load_generator, save_generator
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.physics.color import linear_to_srgb
from physlit_aug.physics.geometry import depth_to_normals, intrinsics_from_fov
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.shading import diffuse_shading
from physlit_aug.relighting import FIT_SMOOTHNESS
from training import eval_directions as ed
from training import train_directions as td

ROOT = Path(__file__).resolve().parents[2]


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_sh_residual_is_zero_for_an_sh_relighting_and_not_for_paint() -> None:
    coarse = torch.rand(1, 1, 4, 4, generator=_gen())
    depth = 3.0 + torch.nn.functional.interpolate(coarse, size=(32, 32), mode="bicubic")
    normals = depth_to_normals(depth, intrinsics_from_fov(60.0, 32, 32))
    albedo = 0.2 + 0.6 * torch.rand(1, 3, 32, 32, generator=_gen(1))
    sh = 0.05 * torch.randn(1, 9, 3, generator=_gen(2))
    sh[:, 0] = 1.2
    shading = diffuse_shading(normals, Lighting(sh=sh))
    image = linear_to_srgb((albedo * shading).clamp(0, 1))
    assert float(ed.sh_residual(image, albedo, normals)) < 2e-3
    painted = image.clone()
    painted[..., 8:16, 8:16] = 0.9  # not a lighting change: a new bright patch of paint
    assert float(ed.sh_residual(painted, albedo, normals)) > 10 * float(
        ed.sh_residual(image, albedo, normals))


def test_centroid_accuracy_separates_distinct_effects_only() -> None:
    K, N, D = 4, 10, 32
    prototypes = torch.randn(K, 1, D, generator=_gen(3))
    distinct = prototypes + 0.05 * torch.randn(K, N, D, generator=_gen(4))
    assert ed.centroid_accuracy(distinct) == 1.0
    same = torch.randn(1, N, D, generator=_gen(5)).expand(K, -1, -1)
    assert ed.centroid_accuracy(same) <= 1.0 / K + 1e-6


def test_psnr_known_value() -> None:
    x = torch.zeros(1, 3, 4, 4)
    assert math.isclose(float(ed.psnr(x, x + 0.1)), 20.0, rel_tol=1e-5)


@pytest.fixture(scope="module")
def tiny_bank(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("eval")
    torch.manual_seed(0)
    # z_dim 12 = scene_latent.Z_DIM: its latents have ground-truth scenes.
    G = Generator(12, 0, 16, 32, 3, mapping_kwargs={"num_layers": 2},
                  synthesis_kwargs={"channel_base": 256, "channel_max": 16})
    gen_path = folder / "G.safetensors"
    save_generator(G, gen_path)
    raw = yaml.safe_load((ROOT / "training" / "configs" / "impl2.yaml").read_text())
    raw["generator"] = str(gen_path)
    raw["method"]["num_directions"] = 3
    raw["train"].update({"iterations": 1, "batch_size": 3, "log_every": 1,
                         "checkpoint_every": 1, "sample_every": 10})
    raw["output"] = {"out": str(folder / "run")}
    config = folder / "impl2.yaml"
    config.write_text(yaml.safe_dump(raw))
    td.main(["--config", str(config)])
    return folder / "run" / "directions.safetensors", gen_path


def test_a_bank_evaluates_end_to_end(tiny_bank: tuple[Path, Path]) -> None:
    bank_path, gen_path = tiny_bank
    G = load_generator(gen_path)
    metrics = ed.evaluate_bank(bank_path, G, seeds=4, severity=3, alpha=1.0, embedded=True,
                               log=lambda _: None)
    for key in ("psnr_db", "ssim", "albedo_mse", "edit_strength", "strength_vs_init",
                "direction_similarity", "distinction_accuracy", "physics_residual",
                "photometric_reduction"):
        assert math.isfinite(metrics[key]), key
    assert 0.0 <= metrics["distinction_accuracy"] <= 1.0
    assert metrics["chance_accuracy"] == pytest.approx(1 / 3)
    assert metrics["edit_strength"] > 0 and metrics["physics_residual"] >= 0
    report = ed.markdown({"impl2": metrics}, {"latents": 4, "severity": 3, "generator": "tiny"})
    assert report.count("\n| impl2 |") == 1
    # Held-out chunks shared between banks give the same numbers as chunks of their own.
    shared = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True)
    for _ in range(2):
        again = ed.evaluate_bank(bank_path, G, seeds=4, severity=3, alpha=1.0, embedded=True,
                                 log=lambda _: None, targets=shared)
        assert again == metrics
    # A set further on: other latents and other target draws, where the sets overlap the same.
    later = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True, offset=2)
    assert torch.equal(later.latents(0, 2), shared.latents(2, 4))
    assert not torch.equal(later.chunk(0, 2)["ws"], shared.chunk(0, 2)["ws"])
    assert torch.equal(later.chunk(0, 2)["target"], shared.chunk(2, 4)["target"])
    # The targets' fit of each image's own lighting: the trainer's by default, or as asked.
    assert shared.estimators.relighter.fit_smoothness == td.PhysicsConfig.fit_smoothness
    assert td.PhysicsConfig.fit_smoothness == FIT_SMOOTHNESS == 0.03  # the product's
    unsmoothed = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True,
                                   fit_smoothness=0.0)
    assert unsmoothed.estimators.relighter.fit_smoothness == 0.0
    assert torch.equal(unsmoothed.chunk(0, 2)["image"], shared.chunk(0, 2)["image"])
    assert not torch.equal(unsmoothed.chunk(0, 2)["target"], shared.chunk(0, 2)["target"])


def test_photometric_reduction_is_zero_without_an_edit_and_one_on_the_target(
        tiny_bank: tuple[Path, Path]) -> None:
    G = load_generator(tiny_bank[1])
    targets = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True)
    held_out = targets.chunk(0, 3)
    decomposer = targets.estimators.decomposer
    unedited = ed.edit_metrics(held_out["image"], held_out, decomposer)
    assert float(unedited["photometric"].min()) > 0
    assert torch.equal(unedited["photometric"], unedited["photometric_unedited"])
    # No edit, no change: nothing left for a lighting to explain (0 by the clamp).
    assert float(unedited["physics_residual"].max()) == 0.0
    assert targets.chunk(0, 3) is held_out  # kept for the next bank
    exact = ed.edit_metrics(held_out["target"], held_out, decomposer)
    assert float(exact["photometric"].max()) == 0.0
    means = ed._means({name: [value] for name, value in exact.items()})
    assert means["photometric_reduction"] == 1.0
    assert means["psnr_db_se"] == pytest.approx(float(exact["psnr_db"].std()) / 3 ** 0.5)


def test_best_relighting_finds_a_true_relighting_and_never_loses_to_no_edit(
        tiny_bank: tuple[Path, Path]) -> None:
    G = load_generator(tiny_bank[1])
    z = torch.randn(3, 12, generator=_gen(6))
    blocks = torch.randn(5, 4, generator=_gen(7))
    relit_z = z.clone()
    relit_z[:, 8:] = blocks[2]
    albedo = torch.full((3, 3, 32, 32), 0.5)
    target = ed._synth(G, G.mapping(relit_z))  # the room under block 2's lighting
    best, loss = ed.best_relighting(G, z, target, albedo, blocks)
    assert torch.equal(best, target) and float(loss.max()) == 0.0
    other = torch.rand(3, 3, 32, 32, generator=_gen(8))
    _, loss = ed.best_relighting(G, z, other, albedo, blocks)
    assert torch.all(loss <= ed.photometric(ed._synth(G, G.mapping(z)), other, albedo))


def test_targets_scored_as_edits_reach_them_exactly(tiny_bank: tuple[Path, Path]) -> None:
    G = load_generator(tiny_bank[1])
    targets = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True)
    scored = ed.evaluate_targets(targets, seeds=3)
    assert scored["photometric"] == 0.0 and scored["photometric_reduction"] == 1.0
    assert scored["edit_strength"] > 0 and math.isfinite(scored["physics_residual"])
    assert "psnr_db" not in scored  # an exact match has no meaningful PSNR


def test_oracle_evaluates_and_is_tabulated(tiny_bank: tuple[Path, Path]) -> None:
    G = load_generator(tiny_bank[1])
    oracle = ed.evaluate_oracle(G, seeds=3, severity=3, relightings=2, log=lambda _: None)
    assert 0.0 <= oracle["photometric_reduction"] <= 1.0
    assert oracle["relightings"] == 2 and math.isfinite(oracle["physics_residual"])
    report = ed.markdown({"oracle": oracle}, {"latents": 3, "severity": 3, "generator": "tiny",
                                              "oracle_relightings": 2})
    assert "| oracle |" in report and "best (lowest photometric loss) of 2" in report


def test_fitted_offsets_reach_a_reachable_target(tiny_bank: tuple[Path, Path]) -> None:
    G = load_generator(tiny_bank[1]).requires_grad_(False)
    ws = G.mapping(torch.randn(2, 12, generator=_gen(9)))
    moved = ws.clone()
    moved[:, :4] += 0.5 * torch.randn(2, 4, ws.shape[2], generator=_gen(10))
    target = ed._synth(G, moved)  # an edit on the fitted layers exists that matches it
    albedo = torch.full((2, 3, 32, 32), 0.5)
    before = ed.photometric(ed._synth(G, ws), target, albedo)
    fitted = ed.fit_offsets(G, ws, target, albedo, (0, 4), steps=60, lr=0.05)
    after = ed.photometric(fitted, target, albedo)
    assert torch.all(after < 0.3 * before)
    row = ed.evaluate_fitted(G, ed.HeldOutTargets(G, severity=3, embedded=True,
                                                  keep_exposure=True), seeds=3,
                             log=lambda _: None)
    assert 0.0 < row["photometric_reduction"] <= 1.0 and row["latents"] == 3.0


def test_fitted_weights_do_no_worse_than_the_encoder(tiny_bank: tuple[Path, Path]) -> None:
    bank_path, gen_path = tiny_bank
    G = load_generator(gen_path)
    targets = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True)
    own = ed.evaluate_bank(bank_path, G, seeds=3, severity=3, alpha=1.0, embedded=True,
                           log=lambda _: None, targets=targets)
    fitted = ed.evaluate_fitted_weights(DirectionBank.load(bank_path, generator=G), G, targets,
                                        seeds=3, alpha=1.0,
                                        log=lambda _: None)
    assert fitted["latents"] == 3.0
    assert fitted["photometric"] < own["photometric"]  # Adam from the encoder's weights


def test_true_relightings_are_the_oracles_candidates_unchosen(
        tiny_bank: tuple[Path, Path]) -> None:
    G = load_generator(tiny_bank[1])
    assert torch.equal(ed.oracle_blocks(2), ed.oracle_blocks(5)[:2])  # prefix-stable draws
    targets = ed.HeldOutTargets(G, severity=3, embedded=True, keep_exposure=True)
    row = ed.evaluate_relightings(G, seeds=3, relightings=2, targets=targets,
                                  log=lambda _: None)
    oracle = ed.evaluate_oracle(G, seeds=3, severity=3, relightings=2, log=lambda _: None,
                                targets=targets)
    assert row["relightings"] == 2 and math.isfinite(row["physics_residual"])
    # The oracle picks, per room, the best of the same relightings (or no edit): never worse.
    assert oracle["photometric"] <= row["photometric"]
    # A relighting replaces the lighting block alone: a room's own block gives back its image,
    # the rest of the latent stays (another block changes the others).
    z = targets.chunk(0, 3)["z"]
    relit = ed.true_relighting(G, z, z[0, scene_latent.LIGHTING_SLICE])
    unedited = ed._synth(G, G.mapping(z))
    assert torch.equal(relit[0], unedited[0]) and not torch.equal(relit[1:], unedited[1:])


def test_lpips_column_from_local_vgg_weights(
        tiny_bank: tuple[Path, Path], tmp_path: Path,
        vgg16_features: tuple[Path, torch.nn.Sequential]) -> None:
    bank_path, gen_path = tiny_bank
    args = [str(bank_path), "--generator", str(gen_path), "--seeds", "3", "--fitted-seeds", "0",
            "--out", str(tmp_path)]
    report = ed.main([*args, "--vgg-weights", str(vgg16_features[0])])
    row = report["results"][ed._name(bank_path)]
    assert math.isfinite(row["lpips"]) and row["lpips"] > 0
    assert "lpips" not in report["results"]["physics targets themselves"]  # it is the target
    assert report["setup"]["lpips"] == "uniform channel weights"
    assert "| LPIPS vs physics |" in (tmp_path / "eval.md").read_text()
    assert "LPIPS: VGG16 from local weights, uniform channel weights." in (
        tmp_path / "eval.md").read_text()
    plain = ed.main(args)
    assert "LPIPS" not in (tmp_path / "eval.md").read_text()
    assert plain["results"][ed._name(bank_path)]["psnr_db"] == row["psnr_db"]
    with pytest.raises(SystemExit):
        ed.main([*args, "--lpips-weights", str(tmp_path / "lin.pth")])


def test_row_names() -> None:
    from physlit_aug.latent.relight import DEFAULT_DIRECTIONS_PATH

    assert ed._name(DEFAULT_DIRECTIONS_PATH) == "bundled"
    assert ed._name(Path("runs/directions/impl2/directions.safetensors")) == "impl2"
    assert ed._name(Path("elsewhere/my_bank.safetensors")) == "my_bank"
