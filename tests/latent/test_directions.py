"""Direction banks: placement on W+ layers, light conditioning, file format and identity checks."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import physlit_aug as pa
from physlit_aug.latent.directions import (
    LOG_EPS,
    DirectionBank,
    default_layer_ranges,
    generator_identity,
    lighting_change,
    scene_centre,
    shading_change,
)
from physlit_aug.latent.loaders import CheckpointError
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.physics.lights import Lighting, PointLights

W_DIM = 16


def _tiny(resolution: int = 16, seed: int = 0) -> Generator:
    torch.manual_seed(seed)
    return Generator(W_DIM, 0, W_DIM, resolution, 3, mapping_kwargs={"num_layers": 2},
                     synthesis_kwargs={"channel_base": 32 * resolution, "channel_max": 32}).eval()


def _bank(num_ws: int = 6, seed: int = 0, **kwargs: object) -> DirectionBank:
    torch.manual_seed(seed)
    return DirectionBank(3, num_ws, W_DIM, init_std=1.0, **kwargs)  # type: ignore[arg-type]


def _ws(batch: int = 2, num_ws: int = 6, seed: int = 1) -> torch.Tensor:
    return torch.randn(batch, num_ws, W_DIM, generator=torch.Generator().manual_seed(seed))


def _sh(batch: int = 2, seed: int = 2) -> torch.Tensor:
    return torch.randn(batch, 9, 3, generator=torch.Generator().manual_seed(seed))


def test_offsets_sit_on_their_layer_ranges_only() -> None:
    bank = _bank(num_ws=10, coarse_layers=(1, 3), mid_layers=(5, 8))
    assert bank.coarse.shape == (3, 2, W_DIM) and bank.mid.shape == (3, 3, W_DIM)
    ws = _ws(num_ws=10)
    edited = bank.apply(ws, 2, alpha=0.5)
    assert torch.equal(edited[:, [0, 3, 4, 8, 9]], ws[:, [0, 3, 4, 8, 9]])
    assert torch.allclose(edited[:, 1:3], ws[:, 1:3] + 0.5 * bank.coarse[2])
    assert torch.allclose(edited[:, 5:8], ws[:, 5:8] + 0.5 * bank.mid[2])


def test_default_ranges_are_coarse_then_mid() -> None:
    assert default_layer_ranges(14) == ((0, 4), (4, 8))
    bank = _bank(num_ws=6)
    assert (bank.coarse_layers, bank.mid_layers) == ((0, 4), (4, 6))


def test_light_conditioned_edit_is_the_weighted_sum_of_single_directions() -> None:
    bank = _bank()
    ws, sh = _ws(), _sh()
    weights = bank.light_weights(sh)
    assert weights.shape == (2, 3) and torch.allclose(weights.sum(dim=1), torch.ones(2))
    assert (weights > 0).all()
    single = [bank.apply(torch.zeros(1, 6, W_DIM), k, alpha=1.0)[0] for k in range(3)]
    expected = ws + 0.7 * torch.einsum("bk,kld->bld", weights, torch.stack(single))
    assert torch.allclose(bank.apply(ws, sh, alpha=0.7), expected, atol=1e-6)
    lighting = pa.Lighting(sh=sh)
    assert torch.equal(bank.apply(ws, lighting, 0.7), bank.apply(ws, sh, 0.7))


def test_alpha_and_index_forms() -> None:
    bank = _bank()
    ws = _ws()
    assert torch.equal(bank.apply(ws, 1, alpha=0.0), ws)
    per_sample = bank.apply(ws, torch.tensor([0, 2]), alpha=torch.tensor([1.0, -2.0]))
    assert torch.allclose(per_sample[0], bank.apply(ws[:1], 0, 1.0)[0])
    assert torch.allclose(per_sample[1], bank.apply(ws[1:], 2, -2.0)[0])
    assert bank(ws.double(), 1).dtype == torch.float64


def test_gradients_reach_directions_and_encoder() -> None:
    bank = _bank()
    bank.apply(_ws(), _sh(), alpha=1.0).square().sum().backward()
    grads = [p.grad for p in bank.parameters()]
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


def test_module_apply_with_a_function_still_works() -> None:
    bank = _bank()
    seen: list[str] = []
    nn.Sequential(bank).apply(lambda m: seen.append(type(m).__name__))
    assert "DirectionBank" in seen and "Linear" in seen


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda b: b.apply(torch.zeros(2, 5, W_DIM), 0), ValueError, r"ws must have shape"),
        (lambda b: b.apply(_ws(), 3), ValueError, r"\[0, 3\)"),
        (lambda b: b.apply(_ws(), torch.zeros(2, 9, 2)), ValueError, r"sh must have shape"),
        (lambda b: b.apply(_ws(), _sh(batch=3)), ValueError, "3 edits for 2 latents"),
        (lambda b: b.apply(_ws(), 0, alpha=torch.ones(3)), ValueError, "alpha"),
        (lambda b: b.apply(_ws(), True), TypeError, "bool"),
    ],
)
def test_bad_inputs(call: object, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        call(_bank())  # type: ignore[operator]


def test_bad_ranges() -> None:
    with pytest.raises(ValueError, match="overlap"):
        DirectionBank(2, 8, W_DIM, coarse_layers=(0, 4), mid_layers=(3, 6))
    with pytest.raises(ValueError, match="num_ws=8"):
        DirectionBank(2, 8, W_DIM, coarse_layers=(0, 9))


def test_generator_identity() -> None:
    G, same, other = _tiny(seed=0), _tiny(seed=0), _tiny(seed=1)
    ident = generator_identity(G)
    assert ident == generator_identity(same) and ident["sha256"] != generator_identity(other)[
        "sha256"]
    assert {k: ident[k] for k in ("num_ws", "w_dim", "img_resolution")} == {
        "num_ws": 6, "w_dim": W_DIM, "img_resolution": 16}
    with torch.no_grad():
        same.synthesis.b8.conv1.noise_const[0, 0] += 1.0  # buffers count too
    assert generator_identity(same)["sha256"] != ident["sha256"]


def test_save_load_roundtrip(tmp_path: Path) -> None:
    G = _tiny()
    bank = _bank(training={"steps": 500, "lr": 1e-3}, metrics={"albedo_l1": 0.02}).bind(G)
    json_path = bank.save(tmp_path / "bank.safetensors")
    meta = json.loads(json_path.read_text())
    assert meta["format_version"] == 3 and meta["generator"] == generator_identity(G)
    assert meta["encoder"]["weighting"] == "softmax" and meta["encoder"]["condition"] == "lighting"
    assert meta["coarse_layers"] == [0, 4] and meta["training"]["steps"] == 500
    loaded = DirectionBank.load(tmp_path / "bank.safetensors", generator=G)
    assert loaded.metrics == {"albedo_l1": 0.02} and loaded.generator_identity == meta["generator"]
    ws, sh = _ws(), _sh()
    assert torch.equal(loaded.apply(ws, sh, 0.3), bank.apply(ws, sh, 0.3))


def test_linear_weighting_and_change_condition_roundtrip(tmp_path: Path) -> None:
    prior = {"kind": "gaussian_sh", "mean": [0.0] * 27, "cholesky": torch.eye(27).tolist()}
    bank = _bank(weighting="linear", condition="change", condition_prior=prior)
    sh = _sh()
    weights = bank.light_weights(sh)
    assert not torch.allclose(weights.sum(1), torch.ones(2))  # not a convex combination
    assert torch.allclose(weights, bank.encoder(sh.flatten(1)))
    bank.save(tmp_path / "bank.safetensors")
    loaded = DirectionBank.load(tmp_path / "bank.safetensors")
    assert (loaded.weighting, loaded.condition, loaded.condition_prior) == (
        "linear", "change", prior)
    assert torch.equal(loaded.apply(_ws(), sh, 0.5), bank.apply(_ws(), sh, 0.5))
    with pytest.raises(ValueError, match="condition must be one of"):
        DirectionBank(3, 6, W_DIM, condition="target")


def test_per_layer_weights_weigh_each_direction_on_each_of_its_layers(tmp_path: Path) -> None:
    bank = _bank(num_ws=10, coarse_layers=(1, 3), mid_layers=(5, 8), weights_per="layer")
    ws, sh = _ws(num_ws=10), _sh()
    weights = bank.light_weights(sh)  # softmax over the directions, layer by layer
    assert weights.shape == (2, 3, 5) and torch.allclose(weights.sum(1), torch.ones(2, 5))
    edited = bank.apply(ws, sh, alpha=0.5)
    assert torch.equal(edited[:, [0, 3, 4, 8, 9]], ws[:, [0, 3, 4, 8, 9]])
    for column, layer in enumerate([1, 2, 5, 6, 7]):
        offsets = bank.directions()[:, layer]  # (K, w_dim)
        expected = ws[:, layer] + 0.5 * weights[:, :, column] @ offsets
        assert torch.allclose(edited[:, layer], expected, atol=1e-6)
    # Equal weights on every layer are the whole-direction edit; an index is one whole direction.
    uniform = weights[:, :, :1].expand(-1, -1, 5)
    assert torch.allclose(bank.combine(uniform), bank.combine(weights[:, :, 0]), atol=1e-6)
    assert torch.allclose(bank.apply(ws, 2, 1.0)[:, 1:3], ws[:, 1:3] + bank.coarse[2])
    with pytest.raises(ValueError, match=r"per-layer weights must have shape \(B, 3, 5\)"):
        bank.combine(torch.zeros(2, 3, 4))
    bank.save(tmp_path / "bank.safetensors")
    loaded = DirectionBank.load(tmp_path / "bank.safetensors")
    assert loaded.weights_per == "layer"
    assert torch.equal(loaded.apply(ws, sh, 0.5), edited)
    linear = _bank(weighting="linear", weights_per="layer")
    assert torch.allclose(linear.light_weights(sh).flatten(1), linear.encoder(sh.flatten(1)))
    with pytest.raises(ValueError, match="weights_per must be one of"):
        DirectionBank(3, 6, W_DIM, weights_per="block")


def test_version_1_files_read_as_softmax_lighting_banks(tmp_path: Path) -> None:
    bank = _bank()
    json_path = bank.save(tmp_path / "bank.safetensors")
    meta = json.loads(json_path.read_text())
    meta["format_version"] = 1
    meta["encoder"] = {"hidden_features": meta["encoder"]["hidden_features"]}
    del meta["condition_prior"]
    json_path.write_text(json.dumps(meta))
    loaded = DirectionBank.load(tmp_path / "bank.safetensors")
    assert (loaded.weighting, loaded.condition) == ("softmax", "lighting")
    assert torch.allclose(loaded.light_weights(_sh()).sum(1), torch.ones(2))


def test_version_2_files_read_as_banks_with_one_weight_per_direction(tmp_path: Path) -> None:
    bank = _bank(weighting="linear", condition="change")
    json_path = bank.save(tmp_path / "bank.safetensors")
    meta = json.loads(json_path.read_text())
    meta["format_version"] = 2
    del meta["encoder"]["weights_per"]
    json_path.write_text(json.dumps(meta))
    loaded = DirectionBank.load(tmp_path / "bank.safetensors")
    assert (loaded.weighting, loaded.condition, loaded.weights_per) == (
        "linear", "change", "direction")
    assert torch.equal(loaded.apply(_ws(), _sh(), 0.5), bank.apply(_ws(), _sh(), 0.5))


def test_condition_of_a_change_bank_is_the_whole_lighting_change() -> None:
    K = torch.tensor([[[4.0, 0.0, 1.5], [0.0, 4.0, 1.5], [0.0, 0.0, 1.0]]]).expand(2, 3, 3)
    depth = torch.full((2, 1, 4, 4), 2.0)
    centre = scene_centre(depth, K)
    assert torch.allclose(centre, torch.tensor([[0.0, 0.0, 2.0]] * 2))
    own = Lighting(sh=_sh())
    lamp = PointLights(position=torch.tensor([[[0.0, -1.0, 2.0]]] * 2),
                       intensity=torch.full((2, 1, 3), 2.0))
    target = Lighting(sh=own.sh * 0.5, point_lights=lamp)
    change = DirectionBank(3, 6, W_DIM, condition="change").condition_of(target, own, centre)
    # The lamp 1 unit above the centre (-y): a distant light of irradiance 2 from (0, -1, 0);
    # Sloan's basis there (DESIGN order): Y00, Y1-1 = 0.488603 y, Y20 = 0.315392 (3 z^2 - 1),
    # Y22 = 0.546274 (x^2 - y^2), the others 0.
    expected = -0.5 * own.sh
    for index, basis in ((0, 0.282095), (1, -0.488603), (6, -0.315392), (8, -0.546274)):
        expected[:, index] += 2.0 * basis
    assert torch.allclose(change, expected, atol=1e-5)
    assert torch.allclose(lighting_change(target, own, centre), change)
    with pytest.raises(TypeError, match="own lighting and the scene centre"):
        DirectionBank(3, 6, W_DIM, condition="change").condition_of(target)
    assert torch.equal(DirectionBank(3, 6, W_DIM).condition_of(target), target.sh)


def test_shading_change_is_the_cell_mean_log_ratio_of_linear_rgb() -> None:
    image = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(0)) * 0.8 + 0.1
    relit = image.clone()
    relit[:, :, :2, :2] = (image[:, :, :2, :2] * 1.2).clamp(0, 1)  # the top-left cell only
    change = shading_change(image, relit).view(2, 3, 4, 4)
    assert change[:, :, 1:].abs().max() == 0 and change[:, :, :, 1:].abs().max() == 0
    linear = pa.physics.color.srgb_to_linear
    expected = (torch.log(linear(relit[:, :, :2, :2]) + LOG_EPS)
                - torch.log(linear(image[:, :, :2, :2]) + LOG_EPS)).mean((2, 3))
    assert torch.allclose(change[:, :, 0, 0], expected, atol=1e-6)
    assert (change[:, :, 0, 0] > 0).all()


def test_a_shading_bank_reads_the_lighting_change_and_the_shading_change() -> None:
    bank = DirectionBank(3, 6, W_DIM, condition="shading", weighting="linear")
    assert bank.condition_features == 27 + 48 and bank.encoder[0].in_features == 75
    own, centre = Lighting(sh=_sh()), torch.zeros(2, 3)
    target = Lighting(sh=own.sh * 2.0)
    image = torch.full((2, 3, 8, 8), 0.4)
    relit = torch.full((2, 3, 8, 8), 0.6)
    condition = bank.condition_of(target, own, centre, image=image, relit=relit)
    assert condition.shape == (2, 75)
    assert torch.allclose(condition[:, :27], lighting_change(target, own, centre).flatten(1))
    assert torch.allclose(condition[:, 27:], shading_change(image, relit))
    assert bank.apply(_ws(), condition, 1.0).shape == (2, 6, W_DIM)
    with pytest.raises(TypeError, match="image and its physics relighting"):
        bank.condition_of(target, own, centre)
    with pytest.raises(TypeError, match="not a Lighting"):
        bank.apply(_ws(), target, 1.0)
    with pytest.raises(ValueError, match=r"sh must have shape \(B, 75\)"):
        bank.apply(_ws(), _sh(), 1.0)


def test_load_refuses_a_bank_for_another_generator(tmp_path: Path) -> None:
    G, other, larger = _tiny(seed=0), _tiny(seed=1), _tiny(resolution=32)
    _bank().bind(G).save(tmp_path / "bank.safetensors")
    with pytest.raises(CheckpointError) as info:
        DirectionBank.load(tmp_path / "bank.safetensors", generator=other)
    message = str(info.value)
    assert generator_identity(G)["sha256"][:12] in message
    assert generator_identity(other)["sha256"][:12] in message and "bank.safetensors" in message
    with pytest.raises(CheckpointError, match=r"num_ws=6.*num_ws=8"):
        DirectionBank.load(tmp_path / "bank.safetensors", generator=larger)
    _bank().save(tmp_path / "unbound.safetensors")  # no identity recorded: shapes still checked
    assert DirectionBank.load(tmp_path / "unbound.safetensors", generator=other).num_ws == 6
    with pytest.raises(CheckpointError, match=r"num_ws=6.*num_ws=8"):
        DirectionBank.load(tmp_path / "unbound.safetensors", generator=larger)


def test_load_bad_files(tmp_path: Path) -> None:
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    _bank(seed=0).save(a)
    _bank(seed=1).save(b)
    meta = json.loads((tmp_path / "a.json").read_text())
    a.write_bytes(b.read_bytes())
    with pytest.raises(CheckpointError, match=r"a.safetensors: tensors hash .* do not belong"):
        DirectionBank.load(a)
    _bank(seed=0).save(a)
    (tmp_path / "a.json").write_text(json.dumps({**meta, "notes": "x"}))
    with pytest.raises(CheckpointError, match=r"a.json: .*unknown \['notes'\]"):
        DirectionBank.load(a)
    (tmp_path / "a.json").write_text(json.dumps({**meta, "format_version": 4}))
    with pytest.raises(CheckpointError, match=r"version 4; expected .* version 1, 2 or 3"):
        DirectionBank.load(a)
    (tmp_path / "a.json").write_text(json.dumps({**meta, "encoder": {
        **meta["encoder"], "weighting": "sigmoid"}}))
    with pytest.raises(CheckpointError, match=r"invalid bank metadata .*weighting"):
        DirectionBank.load(a)
    (tmp_path / "a.json").write_text(json.dumps({**meta, "encoder": [64]}))
    with pytest.raises(CheckpointError, match=r"invalid bank metadata"):
        DirectionBank.load(a)
    (tmp_path / "a.json").write_text(json.dumps(meta)[:40])
    with pytest.raises(CheckpointError, match=r"a.json: unreadable or truncated JSON"):
        DirectionBank.load(a)
    (tmp_path / "a.json").write_text(json.dumps(meta))
    a.write_bytes(a.read_bytes()[:-64])
    with pytest.raises(CheckpointError, match=r"a.safetensors: truncated or corrupt"):
        DirectionBank.load(a)
    with pytest.raises(CheckpointError, match=r"c.json: missing"):
        DirectionBank.load(tmp_path / "c.safetensors")


def test_save_refuses_non_json_metrics_before_writing(tmp_path: Path) -> None:
    bank = _bank(metrics={"loss": float("nan")})
    with pytest.raises(ValueError, match="JSON compliant|Out of range"):
        bank.save(tmp_path / "bank.safetensors")
    assert list(tmp_path.iterdir()) == []


def _stylitgan_file(tmp_path: Path, num_ws: int = 8, zero_from: int = 6) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(7, num_ws, W_DIM)).astype(np.float32)
    directions[:, zero_from:] = 0.0
    path = tmp_path / "stylitgan_directions_7.npy"
    np.save(path, directions)
    return path, directions


def test_from_stylitgan_reproduces_the_offsets(tmp_path: Path) -> None:
    path, directions = _stylitgan_file(tmp_path)
    bank = DirectionBank.from_stylitgan(path)
    assert bank.num_directions == 7 and (bank.coarse_layers, bank.mid_layers) == ((0, 4), (4, 8))
    ws = _ws(num_ws=8)
    for k in (0, 6):
        expected = ws + 1.5 * torch.from_numpy(directions[k])
        assert torch.equal(bank.apply(ws, k, alpha=1.5), expected)
    assert bank.source["kind"] == "stylitgan" and len(bank.source["sha256"]) == 64
    bank.save(tmp_path / "imported.safetensors")
    assert torch.equal(DirectionBank.load(tmp_path / "imported.safetensors").directions(),
                       torch.from_numpy(directions))


def test_from_stylitgan_bad_files(tmp_path: Path) -> None:
    path, _ = _stylitgan_file(tmp_path)
    with pytest.raises(CheckpointError, match=r"W\+ layers \[4, 5\] hold non-zero offsets"):
        DirectionBank.from_stylitgan(path, coarse_layers=(0, 2), mid_layers=(2, 4))
    with pytest.raises(CheckpointError, match=r"num_ws=8, w_dim=16; the given one has num_ws=6"):
        DirectionBank.from_stylitgan(path, generator=_tiny())
    G8 = _tiny(resolution=32)
    assert DirectionBank.from_stylitgan(path, generator=G8).generator_identity == (
        generator_identity(G8))
    flat = tmp_path / "flat.npy"
    np.save(flat, np.zeros((7, W_DIM), dtype=np.float32))
    with pytest.raises(CheckpointError, match=r"flat.npy: array of shape \(7, 16\).*"
                                              r"\(K, num_ws, w_dim\)"):
        DirectionBank.from_stylitgan(flat)
    objects = tmp_path / "objects.npy"
    np.save(objects, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(CheckpointError, match="objects.npy: unreadable"):
        DirectionBank.from_stylitgan(objects)
    truncated = tmp_path / "truncated.npy"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="truncated.npy: unreadable or truncated"):
        DirectionBank.from_stylitgan(truncated)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_bank_and_identity() -> None:
    G = _tiny()
    ident = generator_identity(G)
    bank = _bank().cuda()
    out = bank.apply(_ws().cuda(), _sh().cuda(), 1.0)
    assert out.device.type == "cuda" and generator_identity(G.cuda()) == ident
