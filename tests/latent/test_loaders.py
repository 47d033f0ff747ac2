"""Checkpoint loaders: fixtures written in each layout by our own code load back exactly; bad or
malicious files are refused with a message naming the file."""

import argparse
import collections
import copyreg
import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.torch
import torch
from torch import nn

from physlit_aug.latent import loaders
from physlit_aug.latent.loaders import (
    CheckpointError,
    UnsafeCheckpointError,
    detect_format,
    load_generator,
    save_generator,
)
from physlit_aug.latent.stylegan2 import Generator, estimate_w_avg

Z_DIM = W_DIM = 16


def _tiny(resolution: int = 16, seed: int = 0, **synthesis: Any) -> Generator:
    torch.manual_seed(seed)
    kwargs = {"channel_base": 32 * resolution, "channel_max": 32, **synthesis}
    G = Generator(Z_DIM, 0, W_DIM, resolution, 3, mapping_kwargs={"num_layers": 2},
                  synthesis_kwargs=kwargs).eval()
    with torch.no_grad():  # non-trivial values everywhere, so a mix-up of keys shows
        G.mapping.w_avg.normal_()
        for module in G.modules():
            if hasattr(module, "noise_strength"):
                module.noise_strength.uniform_(0.1, 0.5)
    return G


def _outputs(G: Generator) -> tuple[torch.Tensor, torch.Tensor]:
    z = torch.randn(3, Z_DIM, generator=torch.Generator().manual_seed(11))
    with torch.no_grad():
        return G(z, truncation_psi=0.7), G.synthesis(G.mapping(z), noise_mode="const")


def _assert_same_generator(loaded: Generator, original: Generator) -> None:
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    theirs = original.state_dict()
    assert all(torch.equal(v, theirs[k]) for k, v in loaded.state_dict().items())
    for a, b in zip(_outputs(loaded), _outputs(original), strict=True):
        assert torch.equal(a, b)


# --------------------------------------------------------------------------------------------
# stylegan2-ada-pytorch pickles, written with a tiny pickler that emits the same globals as
# torch_utils.persistence: each network is REDUCE(torch_utils.persistence.
# _reconstruct_persistent_obj, (meta,)) with meta = {type, version, module_src, class_name,
# state}; hyper-parameter dicts are dnnlib.util.EasyDict; tensors pickle the way torch does.

FAKE_SOURCE_MARKER = "fake_source_executed"


class _Global:
    """Stands for the global ``module.name``; callable only so that pickle accepts it."""

    def __init__(self, module: str, name: str) -> None:
        self.module, self.name = module, name

    def __call__(self, *args: Any) -> None:
        raise AssertionError("never called")


class _Persistent:
    def __init__(self, module: nn.Module, class_name: str, init_kwargs: dict[str, Any],
                 module_src: str) -> None:
        self.module, self.class_name = module, class_name
        self.init_kwargs, self.module_src = init_kwargs, module_src


class _EasyDict(dict[str, Any]):
    pass


def _module_state(module: nn.Module, init_kwargs: dict[str, Any], src: str) -> dict[str, Any]:
    state = dict(vars(module))
    state["_modules"] = collections.OrderedDict(
        (name, _Persistent(child, type(child).__name__, {}, src))
        for name, child in module._modules.items())
    state["_init_args"] = ()
    state["_init_kwargs"] = init_kwargs
    for key in ("weight_gain", "act_gain"):  # numpy floats in the real networks
        if key in state:
            state[key] = np.float64(state[key])
    return state


class _AdaPickler(pickle._Pickler):  # the pure-Python pickler: its save() can be extended
    def save(self, obj: Any, save_persistent_id: bool = True) -> None:
        if obj is _EasyDict:
            obj = _Global("dnnlib.util", "EasyDict")
        if isinstance(obj, _Global):
            self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
            return
        super().save(obj, save_persistent_id)

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, _Persistent):
            meta = {"type": "class", "version": 6, "module_src": obj.module_src,
                    "class_name": obj.class_name,
                    "state": _module_state(obj.module, obj.init_kwargs, obj.module_src)}
            return _Global("torch_utils.persistence", "_reconstruct_persistent_obj"), (meta,)
        if isinstance(obj, _EasyDict):  # a dict subclass: NEWOBJ + SETITEMS, as pickle does
            return copyreg.__newobj__, (_EasyDict,), None, None, iter(obj.items())
        return NotImplemented


class _Discriminator(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(2, 3))


def _ada_kwargs(G: Generator) -> dict[str, Any]:
    config = G.config
    return {**{k: config[k] for k in ("z_dim", "c_dim", "w_dim", "img_resolution",
                                      "img_channels")},
            "mapping_kwargs": _EasyDict(config["mapping_kwargs"]),
            "synthesis_kwargs": _EasyDict(config["synthesis_kwargs"])}


def write_ada_pickle(G: Generator, path: Path, protocol: int = 4,
                     module_src: str = "", g_ema_kwargs: dict[str, Any] | None = None,
                     extra: dict[str, Any] | None = None) -> Path:
    kwargs = _ada_kwargs(G) if g_ema_kwargs is None else g_ema_kwargs
    snapshot = {
        "training_set_kwargs": {"class_name": "training.dataset.ImageFolderDataset",
                                "path": "bedrooms.zip", "resolution": G.img_resolution},
        "G": _Persistent(G, "Generator", kwargs, module_src),
        "D": _Persistent(_Discriminator(), "Discriminator", {"c_dim": 0}, module_src),
        "G_ema": _Persistent(G, "Generator", kwargs, module_src),
        "augment_pipe": None, **(extra or {})}
    buffer = io.BytesIO()
    _AdaPickler(buffer, protocol=protocol).dump(snapshot)
    path.write_bytes(buffer.getvalue())
    return path


@pytest.mark.parametrize("protocol", [3, 4])
def test_ada_pickle_loads_exactly(tmp_path: Path, protocol: int) -> None:
    # Every synthesis option stylegan2-ada-pytorch's snapshots (and its legacy.py) record.
    G = _tiny(16, conv_clamp=256, num_fp16_res=2, architecture="skip",
              resample_filter=[1, 3, 3, 1], use_noise=True, activation="lrelu")
    path = write_ada_pickle(G, tmp_path / "network-snapshot.pkl", protocol)
    raw = path.read_bytes()
    for name in (b"torch_utils.persistence", b"dnnlib.util", b"_rebuild_tensor_v2",
                 b"_load_from_bytes", b"multiarray"):
        assert name in raw  # the fixture uses the globals of a real snapshot
    assert detect_format(path) == "ada_pickle"
    _assert_same_generator(load_generator(path), G)


def test_ada_module_source_is_never_executed(tmp_path: Path) -> None:
    marker = tmp_path / FAKE_SOURCE_MARKER
    source = f"import pathlib\npathlib.Path({str(marker)!r}).touch()\n"
    G = _tiny(8)
    loaded = load_generator(write_ada_pickle(G, tmp_path / "g.pkl", module_src=source))
    assert not marker.exists()
    _assert_same_generator(loaded, G)


class _RunsACommand:
    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.system, (self.command,)


@pytest.mark.parametrize("inside_snapshot", [False, True])
def test_pickle_calling_os_system_is_refused(tmp_path: Path, inside_snapshot: bool) -> None:
    marker = tmp_path / "pwned"
    payload = _RunsACommand(f"touch {marker}")
    path = tmp_path / "evil.pkl"
    if inside_snapshot:
        write_ada_pickle(_tiny(8), path, extra={"training_set_kwargs": {"x": payload}})
    else:
        path.write_bytes(pickle.dumps(payload))
    with pytest.raises(UnsafeCheckpointError, match=r"(posix|os)\.system") as info:
        load_generator(path)
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_other_dangerous_globals_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "eval.pkl"
    path.write_bytes(pickle.dumps({"G_ema": eval}))
    with pytest.raises(UnsafeCheckpointError, match="builtins.eval"):
        load_generator(path)


def test_pickle_cannot_modify_allowed_globals(tmp_path: Path) -> None:
    # GLOBAL torch._utils._rebuild_tensor_v2; BUILD with slot state {'__defaults__': (1,)}
    # would rewrite the real function's defaults for the whole process.
    path = tmp_path / "tamper.pkl"
    path.write_bytes(b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\nN}(V__defaults__\n(I1\ntu"
                     b"\x86b.")
    before = torch._utils._rebuild_tensor_v2.__defaults__
    with pytest.raises(CheckpointError, match="tamper.pkl"):
        load_generator(path)
    assert torch._utils._rebuild_tensor_v2.__defaults__ == before == (None,)


def test_ada_pickle_bad_layouts(tmp_path: Path) -> None:
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps({"G": 1, "D": 2}))
    with pytest.raises(CheckpointError, match=r"plain.pkl: unknown pickle layout.*'G_ema'"):
        load_generator(plain)
    G = _tiny(8)
    wrong_class = tmp_path / "wrong.pkl"
    buffer = io.BytesIO()
    _AdaPickler(buffer, protocol=4).dump(
        {"G_ema": _Persistent(_Discriminator(), "Discriminator", {}, "")})
    wrong_class.write_bytes(buffer.getvalue())
    with pytest.raises(CheckpointError, match="'G_ema' is a Discriminator"):
        load_generator(wrong_class)
    unsupported = write_ada_pickle(G, tmp_path / "resnet.pkl", g_ema_kwargs={
        **_ada_kwargs(G), "synthesis_kwargs": {"architecture": "resnet"}})
    with pytest.raises(CheckpointError, match="resnet.pkl: unsupported generator configuration"):
        load_generator(unsupported)


def test_ada_pickle_truncated(tmp_path: Path) -> None:
    path = write_ada_pickle(_tiny(8), tmp_path / "g.pkl")
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match=r"g.pkl: truncated or corrupt pickle"):
        load_generator(path)


def test_ada_pickle_wrong_num_ws_or_resolution(tmp_path: Path) -> None:
    G = _tiny(8)
    kwargs_16 = {**_ada_kwargs(G), "img_resolution": 16}
    with pytest.raises(CheckpointError, match=r"big.pkl: G_ema records num_ws=4, but its "
                                              r"configuration \(img_resolution=16\) implies "
                                              r"num_ws=6"):
        load_generator(write_ada_pickle(G, tmp_path / "big.pkl", g_ema_kwargs=kwargs_16))
    G.num_ws = 6  # a consistent record, but the tensors are still those of an 8x8 generator
    with pytest.raises(CheckpointError, match=r"big2.pkl: weights do not match .*num_ws=6.*"
                                              r"missing \['synthesis.b16"):
        load_generator(write_ada_pickle(G, tmp_path / "big2.pkl", g_ema_kwargs=kwargs_16))


# --------------------------------------------------------------------------------------------
# rosinality/stylegan2-pytorch: a g_ema state dict written in their key layout (model.py:
# style.{1..n}, input.input (1,C,4,4), conv1 / convs.{k} StyledConv (conv.weight (1,O,I,3,3),
# conv.modulation, noise.weight (1,), activate.bias), to_rgb1 / to_rgbs.{i} (bias (1,3,1,1)),
# noises.noise_{n} (1,1,r,r), blur kernels stored times factor**2 = 4).


def write_rosinality(G: Generator, path: Path, latent_avg: bool = True) -> Path:
    sd = G.state_dict()
    out: dict[str, torch.Tensor] = {}
    for j in range(G.mapping.num_layers):
        out[f"style.{j + 1}.weight"] = sd[f"mapping.fc{j}.weight"]
        out[f"style.{j + 1}.bias"] = sd[f"mapping.fc{j}.bias"]
    out["input.input"] = sd["synthesis.b4.const"][None]

    def styled_conv(ours: str, theirs: str, noise: int, upsample: bool) -> None:
        out[f"{theirs}.conv.weight"] = sd[f"{ours}.weight"][None]
        out[f"{theirs}.conv.modulation.weight"] = sd[f"{ours}.affine.weight"]
        out[f"{theirs}.conv.modulation.bias"] = sd[f"{ours}.affine.bias"]
        out[f"{theirs}.noise.weight"] = sd[f"{ours}.noise_strength"].reshape(1)
        out[f"{theirs}.activate.bias"] = sd[f"{ours}.bias"]
        out[f"noises.noise_{noise}"] = sd[f"{ours}.noise_const"][None, None]
        if upsample:
            out[f"{theirs}.conv.blur.kernel"] = sd[f"{ours}.resample_filter"] * 4

    def to_rgb(ours: str, theirs: str) -> None:
        out[f"{theirs}.conv.weight"] = sd[f"{ours}.weight"][None]
        out[f"{theirs}.conv.modulation.weight"] = sd[f"{ours}.affine.weight"]
        out[f"{theirs}.conv.modulation.bias"] = sd[f"{ours}.affine.bias"]
        out[f"{theirs}.bias"] = sd[f"{ours}.bias"].reshape(1, 3, 1, 1)

    styled_conv("synthesis.b4.conv1", "conv1", 0, False)
    to_rgb("synthesis.b4.torgb", "to_rgb1")
    for i, res in enumerate(G.synthesis.block_resolutions[1:]):
        styled_conv(f"synthesis.b{res}.conv0", f"convs.{2 * i}", 2 * i + 1, True)
        styled_conv(f"synthesis.b{res}.conv1", f"convs.{2 * i + 1}", 2 * i + 2, False)
        to_rgb(f"synthesis.b{res}.torgb", f"to_rgbs.{i}")
        out[f"to_rgbs.{i}.upsample.kernel"] = sd[f"synthesis.b{res}.resample_filter"] * 4
    checkpoint: dict[str, Any] = {
        "g_ema": {k: v.clone() for k, v in out.items()},
        "args": argparse.Namespace(size=G.img_resolution, latent=W_DIM, n_mlp=2)}
    if latent_avg:
        checkpoint["latent_avg"] = sd["mapping.w_avg"].clone()
    torch.save(checkpoint, path)
    return path


def test_rosinality_loads_exactly(tmp_path: Path) -> None:
    G = _tiny(16, channels={4: 32, 8: 24, 16: 8})  # not the channel_base formula
    path = write_rosinality(G, tmp_path / "550000.pt")
    assert detect_format(path) == "rosinality"
    loaded = load_generator(path)
    assert loaded.synthesis.channels == {4: 32, 8: 24, 16: 8}
    _assert_same_generator(loaded, G)


def test_rosinality_without_latent_avg_estimates_it(tmp_path: Path) -> None:
    G = _tiny(8)
    loaded = load_generator(write_rosinality(G, tmp_path / "g.pt", latent_avg=False))
    z = torch.randn(20_000, Z_DIM, generator=torch.Generator().manual_seed(99))
    with torch.no_grad():
        w = G.mapping(z)[:, 0]
    spread = (w - w.mean(0)).norm(dim=1).mean()
    assert (loaded.mapping.w_avg - w.mean(0)).norm() < 0.05 * spread
    assert torch.equal(loaded.mapping.w_avg,
                       estimate_w_avg(loaded, loaders.ROSINALITY_W_AVG_SAMPLES, 0))


def test_rosinality_bare_state_dict_and_bad_layouts(tmp_path: Path) -> None:
    G = _tiny(8)
    full = torch.load(write_rosinality(G, tmp_path / "full.pt"), weights_only=False)
    bare = tmp_path / "bare.pt"
    torch.save(full["g_ema"], bare)
    loaded = load_generator(bare)  # w_avg estimated; the untruncated outputs are exact
    assert torch.equal(_outputs(loaded)[1], _outputs(G)[1])
    unknown = tmp_path / "unknown.pt"
    torch.save({"model": torch.zeros(3)}, unknown)
    with pytest.raises(CheckpointError, match=r"unknown.pt: unknown layout.*rosinality"):
        load_generator(unknown)
    extra = tmp_path / "extra.pt"
    torch.save({"g_ema": {**full["g_ema"], "convs.9.conv.weight": torch.zeros(1)}}, extra)
    with pytest.raises(CheckpointError, match=r"extra.pt: unexpected keys \['convs.9"):
        load_generator(extra)
    missing = tmp_path / "missing.pt"
    torch.save({"g_ema": {k: v for k, v in full["g_ema"].items() if "to_rgbs.0.bias" != k}},
               missing)
    with pytest.raises(CheckpointError, match=r"missing.pt: .*lacks \['to_rgbs.0.bias'\]"):
        load_generator(missing)


def test_rosinality_truncated_and_malicious(tmp_path: Path) -> None:
    path = write_rosinality(_tiny(8), tmp_path / "g.pt")
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match=r"g.pt: truncated or corrupt torch checkpoint"):
        load_generator(path)
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"g_ema": _RunsACommand(f"touch {marker}")}, evil)
    with pytest.raises(UnsafeCheckpointError, match=r"evil.pt: refused.*system"):
        load_generator(evil)
    assert not marker.exists()


# --------------------------------------------------------------------------------------------
# Our safetensors + JSON format.


def test_own_format_roundtrip(tmp_path: Path) -> None:
    G = _tiny(16, channels={4: 16, 8: 16, 16: 8})
    json_path = save_generator(G, tmp_path / "generator.safetensors", training={"steps": 3},
                               metrics={"fid": 1.5})
    assert json_path == tmp_path / "generator.json" and detect_format(
        tmp_path / "generator.safetensors") == "safetensors"
    _assert_same_generator(load_generator(tmp_path / "generator.safetensors"), G)


def test_own_format_bad_files(tmp_path: Path) -> None:
    G, H = _tiny(8, seed=0), _tiny(8, seed=1)
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    save_generator(G, a)
    save_generator(H, b)
    (tmp_path / "a.json").write_text((tmp_path / "b.json").read_text())
    with pytest.raises(CheckpointError, match=r"a.safetensors: weights hash .*/a.json"):
        load_generator(a)
    save_generator(G, a)
    meta = loaders.read_json(tmp_path / "a.json", "x")
    (tmp_path / "a.json").write_text(loaders.json.dumps({**meta, "num_ws": 7}))
    with pytest.raises(CheckpointError, match=r"a.json: num_ws=7 but .* implies num_ws=4"):
        load_generator(a)
    (tmp_path / "a.json").write_text(loaders.json.dumps({**meta, "colour": "red"}))
    with pytest.raises(CheckpointError, match=r"unknown \['colour'\]"):
        load_generator(a)
    (tmp_path / "a.json").write_text(loaders.json.dumps({**meta, "format_version": 9}))
    with pytest.raises(CheckpointError, match="version 9; expected"):
        load_generator(a)
    (tmp_path / "a.json").write_text(loaders.json.dumps(meta))
    a.write_bytes(a.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match=r"a.safetensors: truncated or corrupt safetensors"):
        load_generator(a)
    (tmp_path / "b.json").unlink()
    with pytest.raises(CheckpointError, match=r"b.json: missing"):
        load_generator(b)
    # Weights for another resolution under a config for 8x8: named, nothing loaded.
    save_generator(_tiny(16), tmp_path / "c.safetensors")
    (tmp_path / "c.json").write_text(loaders.json.dumps(meta | {"weights_sha256": loaders
                                     .state_dict_sha256(safetensors.torch.load_file(
                                         str(tmp_path / "c.safetensors")))}))
    with pytest.raises(CheckpointError, match=r"c.safetensors: weights do not match .*8, "
                                              r"num_ws=4.*unexpected \['synthesis.b16"):
        load_generator(tmp_path / "c.safetensors")


def test_unknown_files_and_missing_paths(tmp_path: Path) -> None:
    junk = tmp_path / "notes.bin"
    junk.write_bytes(b"hello world, not a checkpoint")
    with pytest.raises(CheckpointError, match=r"notes.bin: unknown checkpoint layout"):
        load_generator(junk)
    with pytest.raises(FileNotFoundError, match="nothing.pkl"):
        load_generator(tmp_path / "nothing.pkl")


def test_embedded_generator_missing_says_how_to_make_it(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(loaders, "DEFAULT_GENERATOR_PATH", tmp_path / "generator.safetensors")
    with pytest.raises(FileNotFoundError, match=r"generator.safetensors.*training/"
                                                r"train_generator.py"):
        load_generator()
    G = _tiny(8)
    save_generator(G, tmp_path / "generator.safetensors")
    _assert_same_generator(load_generator(), G)


@pytest.mark.skipif(not loaders.DEFAULT_GENERATOR_PATH.exists(), reason="not trained yet")
def test_bundled_generator_loads() -> None:
    G = load_generator()
    assert G.img_channels == 3 and G.num_ws == 2 * int(np.log2(G.img_resolution)) - 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_load_to_cuda(tmp_path: Path) -> None:
    G = _tiny(8)
    save_generator(G, tmp_path / "g.safetensors")
    loaded = load_generator(tmp_path / "g.safetensors", device="cuda")
    assert loaded.synthesis.b4.const.device.type == "cuda"
