"""Latent relighting in the product: prior sampling, LatentRelight, GeneratedRelit."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader

from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.loaders import CheckpointError
from physlit_aug.latent.relight import (
    DEFAULT_DIRECTIONS_PATH,
    GeneratedRelit,
    LatentParams,
    LatentRelight,
    bank_prior,
    sample_prior_sh,
)
from physlit_aug.latent.stylegan2 import Generator


def _generator(seed: int = 0) -> Generator:
    torch.manual_seed(seed)
    return Generator(12, 0, 16, 16, 3, mapping_kwargs={"num_layers": 1},
                     synthesis_kwargs={"channel_base": 128, "channel_max": 8}).eval()


def _prior(seed: int = 0) -> dict[str, object]:
    gen = torch.Generator().manual_seed(seed)
    mean = torch.randn(27, generator=gen, dtype=torch.float64)
    a = torch.randn(27, 27, generator=gen, dtype=torch.float64) * 0.2
    cov = a @ a.T + 0.01 * torch.eye(27, dtype=torch.float64)
    return {"kind": "gaussian_sh", "mean": mean.tolist(),
            "cholesky": torch.linalg.cholesky(cov).tolist(), "cov": cov}


def _bank(G: Generator, tmp_path: Path) -> Path:
    bank = DirectionBank(3, G.num_ws, G.w_dim, init_std=0.5).bind(G)
    prior = _prior()
    prior.pop("cov")
    bank.lighting_prior = prior
    path = tmp_path / "bank.safetensors"
    bank.save(path)
    return path


def test_prior_samples_have_the_recorded_mean_and_covariance() -> None:
    prior = _prior()
    samples = sample_prior_sh(prior, 20000, torch.Generator().manual_seed(1),
                              dtype=torch.float64).flatten(1)
    assert torch.allclose(samples.mean(0), torch.tensor(prior["mean"], dtype=torch.float64),
                          atol=0.03)
    assert torch.allclose(torch.cov(samples.T), prior["cov"], atol=0.03)


def test_a_bank_without_a_prior_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="no lighting prior"):
        sample_prior_sh({}, 1, torch.Generator())
    with pytest.raises(ValueError, match="cholesky"):
        sample_prior_sh({"kind": "gaussian_sh", "mean": [0.0] * 27, "cholesky": [[1.0]]}, 1,
                        torch.Generator())


def test_latent_relight_is_reproducible_and_replays(tmp_path: Path) -> None:
    G = _generator()
    path = _bank(G, tmp_path)
    ws = G.mapping(torch.randn(2, 12, generator=torch.Generator().manual_seed(2)))
    first = LatentRelight(path, G, seed=5)
    out = first(ws=ws)
    assert out.shape == (2, 3, 16, 16) and 0.0 <= float(out.min()) and float(out.max()) <= 1.0
    assert torch.equal(LatentRelight(path, G, seed=5)(ws=ws), out)
    assert first.last_params is not None
    assert torch.equal(first(ws=ws, params=first.last_params), out)  # replay
    still = LatentParams(sh=first.last_params.sh, alpha=torch.zeros(2))
    original = ((G.synthesis(ws) + 1) * 0.5).clamp(0, 1)
    assert torch.equal(first(ws=ws, params=still), original)  # alpha 0: no edit
    assert not torch.equal(out, original)


def test_a_change_bank_samples_its_condition_prior(tmp_path: Path) -> None:
    G = _generator()
    bank = DirectionBank(3, G.num_ws, G.w_dim, init_std=0.5, weighting="linear",
                         condition="change").bind(G)
    bank.lighting_prior = {**_prior(0), "cov": None}
    with pytest.raises(ValueError, match="lighting change but carries no condition_prior"):
        bank_prior(bank)
    changes = _prior(1)
    changes.pop("cov")
    bank.condition_prior = changes
    assert bank_prior(bank) == changes
    drawn = LatentRelight(bank, G, seed=3).make_params(4).sh
    expected = sample_prior_sh(changes, 4, torch.Generator().manual_seed(3))
    assert torch.equal(drawn, expected)


def test_latent_relight_refuses_another_generator_and_bad_latents(tmp_path: Path) -> None:
    G = _generator()
    path = _bank(G, tmp_path)
    with pytest.raises(CheckpointError, match="made for"):
        LatentRelight(path, _generator(seed=1))
    t = LatentRelight(path, G, seed=0)
    with pytest.raises(ValueError, match="ws"):
        t(ws=torch.zeros(1, 3, 16))
    with pytest.raises(ValueError, match="ws"):
        t(ws=torch.full((1, G.num_ws, G.w_dim), float("nan")))
    with pytest.raises(TypeError, match="ws"):
        t()


def test_images_are_inverted_first(tmp_path: Path) -> None:
    G = _generator()
    t = LatentRelight(_bank(G, tmp_path), G, seed=0, invert_steps=2)
    assert t(torch.rand(2, 3, 16, 16)).shape == (2, 3, 16, 16)


def test_generated_relit_items_repeat_across_workers(tmp_path: Path) -> None:
    G = _generator()
    data = GeneratedRelit(LatentRelight(_bank(G, tmp_path), G, seed=0), n=4, num_variants=3)
    item = data[1]
    assert item["original"].shape == (3, 16, 16) and item["variants"].shape == (3, 3, 16, 16)
    assert item["sh"].shape == (3, 9, 3) and item["alpha"].shape == (3,)
    again = data[1]
    assert all(torch.equal(item[k], again[k]) for k in item)
    assert not torch.equal(data[0]["original"], item["original"])
    batches = list(DataLoader(data, batch_size=2, num_workers=2))
    # Workers run single-threaded: equal up to float rounding of a different reduction order.
    torch.testing.assert_close(batches[0]["variants"][1], item["variants"], atol=1e-5, rtol=0)
    with pytest.raises(IndexError):
        data[4]


def test_relit_dataset_from_generator(tmp_path: Path) -> None:
    from physlit_aug import RelitDataset

    G = _generator()
    data = RelitDataset.from_generator(generator=G, directions=_bank(G, tmp_path), n=3,
                                       num_variants=2, seed=7)
    assert len(data) == 3
    assert data[2]["variants"].shape == (2, 3, 16, 16)
    assert torch.equal(data[0]["original"], ((G(torch.randn(
        1, 12, generator=torch.Generator().manual_seed(7))) + 1) * 0.5).clamp(0, 1)[0])


@pytest.mark.skipif(not DEFAULT_DIRECTIONS_PATH.exists(), reason="bundled bank not installed")
def test_bundled_bank_belongs_to_the_embedded_generator() -> None:
    from physlit_aug.latent.loaders import load_generator

    G = load_generator()
    t = LatentRelight(seed=0)  # bundled bank + embedded generator
    assert t.bank.lighting_prior["kind"] == "gaussian_sh"
    assert t.bank.training_config["config"]["method"]["kind"] == "impl2"
    ws = G.mapping(torch.randn(2, G.z_dim, generator=torch.Generator().manual_seed(0)))
    out = t(ws=ws)
    original = ((G.synthesis(ws) + 1) * 0.5).clamp(0, 1)
    assert out.shape == original.shape and float((out - original).abs().mean()) > 0.01


def _shading_bank(G: Generator, tmp_path: Path) -> Path:
    torch.manual_seed(3)
    bank = DirectionBank(3, G.num_ws, G.w_dim, init_std=0.5, weighting="linear",
                         condition="shading").bind(G)
    bank.training_config = {"config": {"physics": {"severity": 5, "keep_exposure": True}}}
    path = tmp_path / "shading.safetensors"
    bank.save(path)
    return path


def test_a_shading_bank_follows_a_physics_relighting_of_each_image(tmp_path: Path) -> None:
    G = _generator()
    path = _shading_bank(G, tmp_path)
    ws = G.mapping(torch.randn(2, 12, generator=torch.Generator().manual_seed(2)))
    relight = LatentRelight(path, G, seed=5)
    assert relight.relighter is not None and relight.relighter.severity == 5
    # a bank that does not record its fit was trained before the fit's smoothness prior
    assert relight.relighter.fit_smoothness == 0.0
    params = relight.make_params(2, ws)
    assert params.sh.shape == (2, 75) and torch.isfinite(params.sh).all()
    assert params.sh[:, 27:].abs().sum() > 0  # the rendering changed the images
    # The condition is the lighting change and the change the physics rendering makes.
    again = LatentRelight(path, G, seed=5).make_params(2, ws)
    assert torch.equal(again.sh, params.sh) and torch.equal(again.alpha, params.alpha)
    out = relight(ws=ws)
    assert out.shape == (2, 3, 16, 16)
    assert torch.equal(relight(ws=ws, params=relight.last_params), out)  # replay
    assert not torch.equal(LatentRelight(path, G, seed=6)(ws=ws), out)
    with pytest.raises(TypeError, match="draws its conditions from the images"):
        relight.make_params(2)
    # One image relit twice: its scene estimated once, the same conditions as for two copies.
    one, two = (relight.conditions(2, torch.Generator().manual_seed(7), w)
                for w in (ws[:1], ws[:1].expand(2, -1, -1)))
    assert torch.allclose(one, two, rtol=1e-4, atol=1e-3)  # float noise of batched nets
    assert not torch.allclose(one[0], one[1])
    with pytest.raises(ValueError, match="ws has batch size 2; expected 1 or 3"):
        relight.conditions(3, torch.Generator(), ws)
    data = GeneratedRelit(relight, n=2, num_variants=2, seed=4)
    item = data[1]
    assert item["sh"].shape == (2, 75) and torch.equal(data[1]["variants"], item["variants"])


def test_trained_physics_reads_what_the_bank_recorded_and_defaults_the_rest() -> None:
    from physlit_aug.latent.relight import trained_physics

    bank = DirectionBank(2, 4, 8, weighting="linear", condition="shading")
    bank.training_config = {"config": {"physics": {"severity": 3, "fit_smoothness": 0.05,
                                                   "unknown": 1}}}
    physics = trained_physics(bank)
    assert physics["severity"] == 3 and physics["fit_smoothness"] == 0.05
    assert physics["shadows"] is True and "unknown" not in physics
    bank.training_config = {}
    assert trained_physics(bank)["fit_smoothness"] == 0.0
