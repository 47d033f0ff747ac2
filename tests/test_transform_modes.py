"""PhysicsRelight with a direction bank: environments from its lighting prior (physics mode) and
W+ edits (latent mode)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import physlit_aug as pa
from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.relight import LatentParams, LatentRelight
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.lighting import RelightParams, mean_sh_basis, metered_environment
from physlit_aug.physics.color import luminance
from physlit_aug.physics.sh import SH_C00
from physlit_aug.physics.shading import diffuse_shading


def _generator() -> Generator:
    torch.manual_seed(0)
    return Generator(12, 0, 16, 16, 3, mapping_kwargs={"num_layers": 1},
                     synthesis_kwargs={"channel_base": 128, "channel_max": 8}).eval()


def _bank_file(tmp_path: Path, G: Generator, prior: bool = True) -> Path:
    bank = DirectionBank(3, G.num_ws, G.w_dim, init_std=0.5).bind(G)
    if prior:
        mean = torch.zeros(9, 3)
        mean[0] = 1.0 / SH_C00  # a white ambient plus a light from the upper left
        mean[1], mean[3] = -0.6, -0.4
        bank.lighting_prior = {"kind": "gaussian_sh", "mean": mean.flatten().tolist(),
                               "cholesky": (0.05 * torch.eye(27)).tolist()}
    path = tmp_path / "bank.safetensors"
    bank.save(path)
    return path


def _scene(size: int = 24) -> tuple[torch.Tensor, pa.SceneEstimate]:
    gen = torch.Generator().manual_seed(3)
    image = torch.rand(2, 3, size, size, generator=gen) * 0.6 + 0.2
    depth = torch.full((2, 1, size, size), 3.0)
    return image, pa.estimate(image, depth=depth)


def test_prior_environments_are_drawn_replayed_and_serialised(tmp_path: Path) -> None:
    image, scene = _scene()
    t = pa.PhysicsRelight(severity=3, seed=1, directions=_bank_file(tmp_path, _generator()),
                          shadows=False)
    out = t(image, scene=scene)
    params = t.last_params
    assert params.environment is not None and params.environment.shape == (2, 9, 3)
    assert torch.equal(t(image, scene=scene, params=params), out)
    again = RelightParams.from_dict(params.as_dict())
    assert torch.allclose(again.environment, params.environment)
    assert torch.allclose(t(image, scene=scene, params=again), out, atol=1e-6)
    plain = pa.PhysicsRelight(severity=3, seed=1, shadows=False)
    assert plain(image, scene=scene).shape == out.shape
    assert plain.last_params.environment is None
    assert not torch.allclose(plain(image, scene=scene, params=plain.last_params), out)


def test_relit_dataset_draws_from_the_transforms_prior(tmp_path: Path) -> None:
    # RelitDataset draws its variants with the transform's own make_params, so a transform made
    # with directions= gives every variant an environment from the bank's prior.
    image, _ = _scene()
    depth = torch.full((1, 24, 24), 3.0)
    base = [{"image": image[i], "depth": depth} for i in range(2)]
    t = pa.PhysicsRelight(severity=3, seed=1, directions=_bank_file(tmp_path, _generator()),
                          shadows=False)
    item = pa.RelitDataset(base, transform=t, num_variants=2, depth_key="depth")[1]
    assert item["params"].environment is not None
    assert item["params"].environment.shape == (2, 9, 3)
    plain = pa.PhysicsRelight(severity=3, seed=1, shadows=False)
    item = pa.RelitDataset(base, transform=plain, num_variants=2, depth_key="depth")[1]
    assert item["params"].environment is None


def test_metered_environment_keeps_the_view_brightness() -> None:
    _, scene = _scene()
    basis = mean_sh_basis(scene)
    base = pa.Lighting(sh=torch.zeros(2, 9, 3))
    base.sh[:, 0] = 0.8 / SH_C00
    bright = torch.zeros(2, 9, 3)
    bright[:, 0] = 5.0 / SH_C00
    bright[:, 2] = -2.0
    metered = metered_environment(bright, base, basis)

    def mean_luminance(sh: torch.Tensor) -> torch.Tensor:  # independent: the full shading
        shading = diffuse_shading(scene.normals, pa.Lighting(sh=sh))
        return luminance(shading).mean(dim=(-2, -1))

    assert torch.allclose(mean_luminance(metered.sh), mean_luminance(base.sh), rtol=0.02)


def test_a_bank_without_prior_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no lighting prior"):
        pa.PhysicsRelight(directions=_bank_file(tmp_path, _generator(), prior=False))
    with pytest.raises(ValueError, match="mode must be"):
        pa.PhysicsRelight(mode="gan")


def test_latent_mode_edits_latents_like_latent_relight(tmp_path: Path) -> None:
    G = _generator()
    path = _bank_file(tmp_path, G)
    ws = G.mapping(torch.randn(2, 12, generator=torch.Generator().manual_seed(4)))
    t = pa.PhysicsRelight(mode="latent", directions=path, generator=G, seed=7)
    out = t(ws=ws)
    assert out.shape == (2, 3, 16, 16)
    assert isinstance(t.last_params, LatentParams)
    assert torch.equal(out, LatentRelight(path, G, seed=7)(ws=ws))
    assert torch.equal(t(ws=ws, params=t.last_params), out)
    with pytest.raises(ValueError, match="mode='latent'"):
        pa.PhysicsRelight(seed=0)(torch.rand(3, 16, 16), ws=ws)
