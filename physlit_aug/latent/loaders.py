"""Load StyleGAN2 generators from checkpoints without executing code from them.

Three layouts are read, detected from the file's first bytes (the suffix breaks ties):

* **stylegan2-ada-pytorch snapshots** (``.pkl``, e.g. NVIDIA's LSUN models, StyLitGAN's
  ``stylitgan_bedroom.pkl``): a pickled dict ``{'G', 'D', 'G_ema', 'augment_pipe',
  'training_set_kwargs'}`` whose networks are "persistent" objects, each pickled as
  ``torch_utils.persistence._reconstruct_persistent_obj(meta)`` with
  ``meta = {type, version, module_src, class_name, state}``; ``state`` is the module's
  ``__dict__`` (``_parameters``, ``_buffers``, ``_modules``, ``_init_args``, ``_init_kwargs``,
  ...). Unpickling such a file normally *executes* ``module_src``. Here a restricted unpickler
  (:class:`RestrictedUnpickler`) resolves only the globals needed to rebuild tensors and plain
  containers, maps the persistence hook and ``dnnlib.util.EasyDict`` to inert stand-ins that
  only record ``init_kwargs`` and ``state``, and refuses every other global. The stand-in of
  ``G_ema`` gives the constructor arguments of our :class:`~physlit_aug.latent.stylegan2.Generator`
  and a state dict that loads key for key.
* **rosinality/stylegan2-pytorch checkpoints** (``.pt``): ``torch.save`` of ``{'g_ema': state
  dict, ...}`` (or of the state dict itself), read with ``torch.load(weights_only=True)``; the
  keys are renamed by :data:`ROSINALITY_KEY_MAP`.
* **our own format**: ``name.safetensors`` (tensors) + ``name.json`` (config), written by
  :func:`save_generator`.

Every failure raises :class:`CheckpointError` (a ``ValueError``) naming the file and what was
expected; a generator is returned only once all of its weights have loaded (nothing half-loaded).
"""

from __future__ import annotations

import argparse
import collections
import functools
import hashlib
import io
import json
import os
import pickle
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import safetensors
import safetensors.torch
import torch
import torch._utils
from torch import Tensor

from physlit_aug.latent.stylegan2 import Generator, estimate_w_avg

GENERATOR_FORMAT = "physlit_aug.stylegan2_generator"
GENERATOR_FORMAT_VERSION = 1
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_GENERATOR_PATH = ASSETS_DIR / "generator.safetensors"
TRAIN_GENERATOR_SCRIPT = "training/train_generator.py"

ZIP_MAGIC = b"PK\x03\x04"
PICKLE_PROTO_OPCODE = 0x80
SNIFF_BYTES = 16

# Rosinality's mapping lr multiplier is a constructor argument that its checkpoints do not store;
# every released configuration uses the default.
ROSINALITY_LR_MULTIPLIER = 0.01
# Rosinality stores its blur kernels multiplied by the upsampling gain factor**2; ours are
# normalised to unit sum.
ROSINALITY_KERNEL_GAIN = 4.0
ROSINALITY_W_AVG_SAMPLES = 10_000
ROSINALITY_W_AVG_SEED = 0

# Our key (left) <- rosinality key (right), with the reshaping. ``b{r}`` for r = 2**(i+3) is
# rosinality's i-th upsampling stage; ``{conv}`` is ``conv1`` for ``b4.conv1``, ``convs.{2i}``
# for ``b{r}.conv0`` and ``convs.{2i+1}`` for ``b{r}.conv1``; ``{rgb}`` is ``to_rgb1`` for
# ``b4`` and ``to_rgbs.{i}`` otherwise; ``noise_{n}`` is 0 for ``b4.conv1`` and ``k + 1`` for
# ``convs.{k}``. Resample filters absent from their file (``b4``, every ``conv1``) keep the
# default [1,3,3,1] filter, which is what their code uses there.
ROSINALITY_KEY_MAP: tuple[tuple[str, str, str], ...] = (
    ("mapping.fc{j}.weight", "style.{j+1}.weight", "same"),
    ("mapping.fc{j}.bias", "style.{j+1}.bias", "same"),
    ("mapping.w_avg", "latent_avg (top level; estimated when absent)", "flatten to (w_dim,)"),
    ("synthesis.b4.const", "input.input", "(1,C,4,4) -> (C,4,4)"),
    ("synthesis.b{r}.conv{k}.weight", "{conv}.conv.weight", "(1,O,I,k,k) -> (O,I,k,k)"),
    ("synthesis.b{r}.conv{k}.affine.weight", "{conv}.conv.modulation.weight", "same"),
    ("synthesis.b{r}.conv{k}.affine.bias", "{conv}.conv.modulation.bias", "same"),
    ("synthesis.b{r}.conv{k}.noise_strength", "{conv}.noise.weight", "(1,) -> ()"),
    ("synthesis.b{r}.conv{k}.noise_const", "noises.noise_{n}", "(1,1,r,r) -> (r,r)"),
    ("synthesis.b{r}.conv{k}.bias", "{conv}.activate.bias", "same"),
    ("synthesis.b{r}.conv0.resample_filter", "convs.{2i}.conv.blur.kernel", "divide by 4"),
    ("synthesis.b{r}.torgb.weight", "{rgb}.conv.weight", "(1,3,I,1,1) -> (3,I,1,1)"),
    ("synthesis.b{r}.torgb.affine.weight", "{rgb}.conv.modulation.weight", "same"),
    ("synthesis.b{r}.torgb.affine.bias", "{rgb}.conv.modulation.bias", "same"),
    ("synthesis.b{r}.torgb.bias", "{rgb}.bias", "(1,3,1,1) -> (3,)"),
    ("synthesis.b{r}.resample_filter", "to_rgbs.{i}.upsample.kernel", "divide by 4"),
)

_ADA_GENERATOR_ARGS = ("z_dim", "c_dim", "w_dim", "img_resolution", "img_channels")


class CheckpointError(ValueError):
    """A checkpoint could not be loaded; the message names the file and what was expected."""


class UnsafeCheckpointError(CheckpointError):
    """A pickle asked for a global outside the allow-list; nothing from it was executed."""


# --------------------------------------------------------------------------------------------
# Restricted unpickling of stylegan2-ada-pytorch snapshots.


class PersistentStub:
    """Inert stand-in for a ``torch_utils.persistence`` object: its class name and state only.

    Attributes:
        class_name: the pickled class name (``'Generator'``, ``'SynthesisLayer'``, ...).
        version: persistence format version recorded in the pickle.
        state: the module's pickled ``__dict__``.
    """

    __slots__ = ("class_name", "state", "version")

    def __init__(self, meta: object) -> None:
        if not isinstance(meta, dict):
            raise pickle.UnpicklingError(
                f"persistent object metadata must be a dict, got {type(meta).__name__}")
        if meta.get("type") != "class" or not isinstance(meta.get("class_name"), str):
            raise pickle.UnpicklingError(
                "persistent object metadata must have type 'class' and a class_name, got "
                f"type={meta.get('type')!r}")
        state = meta.get("state")
        self.class_name: str = meta["class_name"]
        self.version: object = meta.get("version")
        self.state: dict[str, Any] = dict(state) if isinstance(state, dict) else {}

    @property
    def init_args(self) -> tuple[Any, ...]:
        return tuple(self.state.get("_init_args", ()))

    @property
    def init_kwargs(self) -> dict[str, Any]:
        return _plain(self.state.get("_init_kwargs", {}))

    def state_dict(self, prefix: str = "") -> dict[str, Tensor]:
        """Parameters and persistent buffers of this module and its children, flattened."""
        out: dict[str, Tensor] = {}
        skip = set(self.state.get("_non_persistent_buffers_set", ()) or ())
        for group in ("_parameters", "_buffers"):
            for name, value in (self.state.get(group) or {}).items():
                if value is None or (group == "_buffers" and name in skip):
                    continue
                if not isinstance(value, Tensor):
                    raise CheckpointError(f"{prefix}{name} is a {type(value).__name__}, "
                                          "expected a tensor")
                out[prefix + name] = value.detach()
        for name, child in (self.state.get("_modules") or {}).items():
            if child is None:
                continue
            if not isinstance(child, PersistentStub):
                raise CheckpointError(f"submodule {prefix}{name} is a {type(child).__name__}, "
                                      "expected a persistent module")
            out.update(child.state_dict(f"{prefix}{name}."))
        return out


class _EasyDictStandIn(dict[str, Any]):
    """Stand-in for ``dnnlib.util.EasyDict``: a plain dict (attribute access not needed)."""

    def __setstate__(self, state: object) -> None:
        if isinstance(state, dict):
            self.update(state)


def _plain(value: Any) -> Any:
    """Recursively turn stand-in dicts and OrderedDicts into plain dicts (tuples stay)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def _reconstruct_persistent_stub(meta: object) -> PersistentStub:
    return PersistentStub(meta)


def _numpy_scalar(dtype: object, data: object) -> Any:
    """Rebuild a numeric numpy scalar from its bytes (object dtypes refused)."""
    if not isinstance(dtype, np.dtype) or dtype.kind not in "biufc" or not isinstance(data, bytes):
        raise pickle.UnpicklingError(f"only numeric numpy scalars are allowed, got dtype {dtype!r}")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


def _storage_from_bytes(data: object) -> Any:
    """Rebuild a tensor storage pickled by ``torch.storage._load_from_bytes`` (weights only)."""
    if not isinstance(data, bytes):
        raise pickle.UnpicklingError("a storage must be given as bytes")
    storage = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    if not isinstance(storage, torch.TypedStorage | torch.UntypedStorage):
        raise pickle.UnpicklingError(f"expected a tensor storage, got {type(storage).__name__}")
    return storage


# The complete allow-list: (module, name) -> what it resolves to. The two numpy module names
# are numpy 1.x and 2.x spellings of the same function.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
    ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
    ("numpy.core.multiarray", "scalar"): _numpy_scalar,
    ("numpy._core.multiarray", "scalar"): _numpy_scalar,
    ("numpy", "dtype"): np.dtype,
    ("torch_utils.persistence", "_reconstruct_persistent_obj"): _reconstruct_persistent_stub,
    ("dnnlib.util", "EasyDict"): _EasyDictStandIn,
}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only :data:`ALLOWED_GLOBALS` and refuses everything else.

    Args:
        file: binary file object.
        path: file name used in error messages.
    """

    def __init__(self, file: BinaryIO, path: str | os.PathLike[str]) -> None:
        super().__init__(file)
        self.path = str(path)

    def find_class(self, module: str, name: str) -> Any:
        target = ALLOWED_GLOBALS.get((module, name))
        if target is None:
            raise UnsafeCheckpointError(
                f"{self.path}: refusing to load the global '{module}.{name}'; a StyleGAN2 "
                "snapshot needs only tensors, containers and the persistence data "
                f"(allowed: {', '.join(sorted(f'{m}.{n}' for m, n in ALLOWED_GLOBALS))})")
        # A pickle may BUILD (set attributes) on any object it holds, globals included. Hand out
        # per-call wrappers so that such writes cannot reach the real functions or classes:
        # built-in types refuse attribute writes by themselves.
        if isinstance(target, type):
            if target.__module__ == "builtins" or target in (collections.OrderedDict, np.dtype):
                return target
            return type(target.__name__, (target,), {})
        return functools.partial(target)

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")


def load_restricted_pickle(path: str | os.PathLike[str]) -> Any:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`.

    Raises:
        UnsafeCheckpointError: the pickle needs a global outside the allow-list.
        CheckpointError: the file is truncated or not a pickle.
    """
    try:
        with open(path, "rb") as handle:
            return RestrictedUnpickler(handle, path).load()
    except CheckpointError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, KeyError, RuntimeError, MemoryError) as error:
        raise CheckpointError(f"{path}: truncated or corrupt pickle ({type(error).__name__}: "
                              f"{error}); expected a complete stylegan2-ada-pytorch snapshot"
                              ) from error


def _generator_from_ada_stub(stub: object, path: str) -> Generator:
    if not isinstance(stub, PersistentStub) or stub.class_name != "Generator":
        found = stub.class_name if isinstance(stub, PersistentStub) else type(stub).__name__
        raise CheckpointError(f"{path}: 'G_ema' is a {found}, expected a stylegan2-ada-pytorch "
                              "Generator")
    kwargs = stub.init_kwargs
    for name, value in zip(_ADA_GENERATOR_ARGS, stub.init_args, strict=False):
        kwargs[name] = value
    missing = [name for name in _ADA_GENERATOR_ARGS if name not in kwargs]
    if missing:
        raise CheckpointError(f"{path}: G_ema init kwargs lack {missing}; expected "
                              f"{list(_ADA_GENERATOR_ARGS)} (found {sorted(kwargs)})")
    G = _build_generator(kwargs, path)
    num_ws = stub.state.get("num_ws")
    if num_ws is not None and int(num_ws) != G.num_ws:
        raise CheckpointError(f"{path}: G_ema records num_ws={num_ws}, but its configuration "
                              f"(img_resolution={G.img_resolution}) implies num_ws={G.num_ws}")
    _load_weights(G, stub.state_dict(), path)
    return G


def _load_ada_pickle(path: str) -> Generator:
    data = load_restricted_pickle(path)
    if not isinstance(data, dict) or "G_ema" not in data:
        found = sorted(map(str, data)) if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path}: unknown pickle layout {found}; expected a "
                              "stylegan2-ada-pytorch snapshot dict with 'G_ema'")
    return _generator_from_ada_stub(data["G_ema"], path)


# --------------------------------------------------------------------------------------------
# Rosinality checkpoints.


def _torch_load_weights(path: str) -> Any:
    """``torch.load(weights_only=True)``; ``argparse.Namespace`` (their ``args``) is allowed."""
    allow = getattr(torch.serialization, "safe_globals", None)  # torch >= 2.5
    try:
        if allow is None:
            return torch.load(path, map_location="cpu", weights_only=True)
        with allow([argparse.Namespace]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "global" in str(error).lower():
            lines = [ln.strip() for ln in str(error).splitlines() if "global" in ln.lower()]
            raise UnsafeCheckpointError(f"{path}: refused by torch.load(weights_only=True): "
                                        f"{lines[0] if lines else error}") from error
        raise CheckpointError(f"{path}: corrupt torch checkpoint ({error}); expected a "
                              "torch.save file") from error
    except (RuntimeError, EOFError, ValueError, OSError, KeyError) as error:
        raise CheckpointError(f"{path}: truncated or corrupt torch checkpoint ({error}); "
                              "expected a complete torch.save file") from error


def _rosinality_structure(state: Mapping[str, Tensor], path: str) -> tuple[int, int, int]:
    """(number of mapping layers, style dim, log2 resolution) of a rosinality state dict."""
    if "style.1.weight" not in state or "input.input" not in state:
        raise CheckpointError(
            f"{path}: unknown layout (keys {sorted(state)[:8]}...); expected a rosinality "
            "g_ema state dict with 'style.N.weight', 'input.input', 'convs.N...', 'to_rgbs.N...'")
    num_mlp = sum(1 for key in state if re.fullmatch(r"style\.\d+\.weight", key))
    num_up = sum(1 for key in state if re.fullmatch(r"to_rgbs\.\d+\.conv\.weight", key))
    return num_mlp, int(state["style.1.weight"].shape[1]), num_up + 2


def rosinality_to_ada(state: Mapping[str, Tensor],
                      path: str = "<state dict>") -> tuple[dict[str, Any], dict[str, Tensor]]:
    """Translate a rosinality ``g_ema`` state dict to our config and keys.

    The renaming is :data:`ROSINALITY_KEY_MAP`.

    Args:
        state: rosinality state dict.
        path: file name for messages.

    Returns:
        ``(config, state_dict)``; ``mapping.w_avg`` is absent (the caller supplies it) and the
        resample filters rosinality does not store are absent too.
    """
    num_mlp, w_dim, log2_res = _rosinality_structure(state, path)
    resolution = 2**log2_res
    channels = {4: int(state["input.input"].shape[1])}
    for i in range(log2_res - 2):
        channels[2 ** (i + 3)] = int(state[f"convs.{2 * i}.conv.weight"].shape[1])
    config = {"z_dim": w_dim, "c_dim": 0, "w_dim": w_dim, "img_resolution": resolution,
              "img_channels": int(state["to_rgb1.conv.weight"].shape[1]),
              "mapping_kwargs": {"num_layers": num_mlp,
                                 "lr_multiplier": ROSINALITY_LR_MULTIPLIER},
              "synthesis_kwargs": {"channels": {str(k): v for k, v in channels.items()}}}
    pairs: list[tuple[str, str, Callable[[Tensor], Tensor]]] = []

    def same(t: Tensor) -> Tensor:
        return t

    def squeeze0(t: Tensor) -> Tensor:
        return t[0]

    def scalar(t: Tensor) -> Tensor:
        return t.reshape(())

    def flat(t: Tensor) -> Tensor:
        return t.reshape(-1)

    def plane(t: Tensor) -> Tensor:
        return t[0, 0]

    def kernel(t: Tensor) -> Tensor:
        return t / ROSINALITY_KERNEL_GAIN

    for j in range(num_mlp):
        pairs += [(f"mapping.fc{j}.weight", f"style.{j + 1}.weight", same),
                  (f"mapping.fc{j}.bias", f"style.{j + 1}.bias", same)]
    pairs.append(("synthesis.b4.const", "input.input", squeeze0))
    convs = [("synthesis.b4.conv1", "conv1", 0)]
    rgbs = [("synthesis.b4.torgb", "to_rgb1")]
    for i in range(log2_res - 2):
        block = f"synthesis.b{2 ** (i + 3)}"
        convs += [(f"{block}.conv0", f"convs.{2 * i}", 2 * i + 1),
                  (f"{block}.conv1", f"convs.{2 * i + 1}", 2 * i + 2)]
        rgbs.append((f"{block}.torgb", f"to_rgbs.{i}"))
        pairs += [(f"{block}.conv0.resample_filter", f"convs.{2 * i}.conv.blur.kernel", kernel),
                  (f"{block}.resample_filter", f"to_rgbs.{i}.upsample.kernel", kernel)]
    for ours, theirs, noise_index in convs:
        pairs += [(f"{ours}.weight", f"{theirs}.conv.weight", squeeze0),
                  (f"{ours}.affine.weight", f"{theirs}.conv.modulation.weight", same),
                  (f"{ours}.affine.bias", f"{theirs}.conv.modulation.bias", same),
                  (f"{ours}.noise_strength", f"{theirs}.noise.weight", scalar),
                  (f"{ours}.noise_const", f"noises.noise_{noise_index}", plane),
                  (f"{ours}.bias", f"{theirs}.activate.bias", flat)]
    for ours, theirs in rgbs:
        pairs += [(f"{ours}.weight", f"{theirs}.conv.weight", squeeze0),
                  (f"{ours}.affine.weight", f"{theirs}.conv.modulation.weight", same),
                  (f"{ours}.affine.bias", f"{theirs}.conv.modulation.bias", same),
                  (f"{ours}.bias", f"{theirs}.bias", flat)]
    missing = [theirs for _, theirs, _ in pairs if theirs not in state]
    if missing:
        raise CheckpointError(f"{path}: rosinality state dict lacks {missing[:5]} (of "
                              f"{len(missing)}); expected a {resolution}x{resolution} generator")
    used = {theirs for _, theirs, _ in pairs}
    unexpected = sorted(set(state) - used)
    if unexpected:
        raise CheckpointError(f"{path}: unexpected keys {unexpected[:5]} for a rosinality "
                              f"{resolution}x{resolution} generator with {num_mlp} mapping layers")
    converted = {ours: fn(state[theirs]) for ours, theirs, fn in pairs}
    return config, converted


def _load_rosinality(path: str) -> Generator:
    checkpoint = _torch_load_weights(path)
    if not isinstance(checkpoint, dict):
        raise CheckpointError(f"{path}: unknown layout ({type(checkpoint).__name__}); expected a "
                              "dict with 'g_ema' (rosinality stylegan2-pytorch)")
    state = checkpoint.get("g_ema", checkpoint)
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: unknown layout (top-level keys {sorted(checkpoint)}); "
                              "expected 'g_ema' holding a state dict of tensors")
    config, converted = rosinality_to_ada(state, path)
    G = _build_generator(config, path)
    defaults = G.state_dict()
    for key, value in defaults.items():
        if key.endswith("resample_filter") and key not in converted:
            converted[key] = value
    latent_avg = checkpoint.get("latent_avg")
    if latent_avg is not None:
        if not isinstance(latent_avg, Tensor) or latent_avg.numel() != G.w_dim:
            raise CheckpointError(f"{path}: latent_avg must hold {G.w_dim} values, got "
                                  f"{getattr(latent_avg, 'shape', latent_avg)}")
        converted["mapping.w_avg"] = latent_avg.reshape(-1)
    else:
        converted["mapping.w_avg"] = defaults["mapping.w_avg"]
    _load_weights(G, converted, path)
    if latent_avg is None:
        G.mapping.w_avg.copy_(estimate_w_avg(G, ROSINALITY_W_AVG_SAMPLES, ROSINALITY_W_AVG_SEED))
    return G


# --------------------------------------------------------------------------------------------
# Our own safetensors + JSON format.


def state_dict_sha256(state: Mapping[str, Tensor]) -> str:
    """SHA-256 over names, dtypes, shapes and bytes of a state dict, in sorted key order.

    Device independent (tensors are read on the CPU).

    Example:
        >>> len(state_dict_sha256({"w": torch.zeros(2)}))
        64
    """
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().to("cpu").contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        if tensor.numel():
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The JSON file that accompanies ``name.safetensors``: ``name.json``."""
    return Path(path).with_suffix(".json")


def write_json_atomic(path: Path, payload: Mapping[str, Any]) -> None:
    """Write JSON (strict: no NaN) through a temporary file and an atomic rename."""
    text = json.dumps(payload, indent=2, sort_keys=True, allow_nan=False)
    write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` through a temporary file in the same folder and an atomic rename, with the
    mode the umask gives (:func:`physlit_aug.io.atomic_write_bytes`)."""
    from physlit_aug.io import atomic_write_bytes

    atomic_write_bytes(path, data)


def save_tensors_atomic(path: Path, tensors: Mapping[str, Tensor]) -> None:
    """Write a safetensors file through a temporary file and an atomic rename."""
    cpu = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    write_bytes_atomic(path, safetensors.torch.save(cpu))


def save_generator(G: Generator, path: str | os.PathLike[str],
                   training: Mapping[str, Any] | None = None,
                   metrics: Mapping[str, Any] | None = None) -> Path:
    """Write ``G`` as ``path`` (``.safetensors``) plus the sidecar ``.json`` config.

    Args:
        G: the generator.
        path: target ``name.safetensors``.
        training: optional JSON-serialisable description of how it was trained.
        metrics: optional JSON-serialisable evaluation results.

    Returns:
        The path of the JSON file.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"generator weights must be written to a .safetensors file, got {path}")
    state = G.state_dict()
    meta = {"format": GENERATOR_FORMAT, "format_version": GENERATOR_FORMAT_VERSION,
            "config": G.config, "num_ws": G.num_ws, "weights_sha256": state_dict_sha256(state),
            "training": dict(training or {}), "metrics": dict(metrics or {})}
    save_tensors_atomic(path, state)
    write_json_atomic(sidecar_path(path), meta)
    return sidecar_path(path)


def read_json(path: Path, what: str) -> dict[str, Any]:
    """Read a JSON object, raising :class:`CheckpointError` naming ``path`` and ``what``."""
    try:
        payload = json.loads(path.read_text())
    except FileNotFoundError as error:
        raise CheckpointError(f"{path}: missing; expected the JSON {what}") from error
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path}: unreadable or truncated JSON ({error}); expected the "
                              f"{what}") from error
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a JSON object ({what}), got "
                              f"{type(payload).__name__}")
    return payload


def check_keys(payload: Mapping[str, Any], required: set[str], optional: set[str],
               path: Path) -> None:
    """Unknown or missing top-level keys of a metadata file are errors naming ``path``."""
    missing = sorted(required - set(payload))
    unknown = sorted(set(payload) - required - optional)
    if missing or unknown:
        raise CheckpointError(f"{path}: metadata keys missing {missing}, unknown {unknown}; "
                              f"expected {sorted(required)} (+ optional {sorted(optional)})")


def load_tensors(path: Path, what: str) -> dict[str, Tensor]:
    """Read a safetensors file, raising :class:`CheckpointError` naming ``path``."""
    try:
        return safetensors.torch.load_file(str(path), device="cpu")
    except FileNotFoundError as error:
        raise CheckpointError(f"{path}: missing; expected the safetensors {what}") from error
    except (safetensors.SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: truncated or corrupt safetensors file ({error}); "
                              f"expected the {what}") from error


def _load_own(path: str) -> Generator:
    json_path = sidecar_path(path)
    meta = read_json(json_path, f"config of {Path(path).name}")
    check_keys(meta, {"format", "format_version", "config", "weights_sha256"},
               {"num_ws", "training", "metrics"}, json_path)
    if meta["format"] != GENERATOR_FORMAT or meta["format_version"] != GENERATOR_FORMAT_VERSION:
        raise CheckpointError(f"{json_path}: format {meta['format']!r} version "
                              f"{meta['format_version']!r}; expected {GENERATOR_FORMAT!r} "
                              f"version {GENERATOR_FORMAT_VERSION}")
    if not isinstance(meta["config"], dict):
        raise CheckpointError(f"{json_path}: 'config' must be an object of Generator arguments")
    G = _build_generator(meta["config"], str(json_path))
    if "num_ws" in meta and meta["num_ws"] != G.num_ws:
        raise CheckpointError(f"{json_path}: num_ws={meta['num_ws']} but the config "
                              f"(img_resolution={G.img_resolution}) implies num_ws={G.num_ws}")
    state = load_tensors(Path(path), "generator weights")
    if state_dict_sha256(state) != meta["weights_sha256"]:
        raise CheckpointError(f"{path}: weights hash {state_dict_sha256(state)[:12]}... differs "
                              f"from {meta['weights_sha256'][:12]}... recorded in {json_path}; "
                              "the two files do not belong together")
    _load_weights(G, state, path)
    return G


# --------------------------------------------------------------------------------------------
# Shared steps and the public entry point.


def _build_generator(config: Mapping[str, Any], path: str) -> Generator:
    try:
        return Generator(**config)
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: unsupported generator configuration ({error}); expected "
                              "a StyleGAN2 'skip' generator (see physlit_aug.latent.stylegan2)"
                              ) from error


def _load_weights(G: Generator, state: Mapping[str, Tensor], path: str) -> None:
    expected = {k: tuple(v.shape) for k, v in G.state_dict().items()}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [f"{k}: {tuple(state[k].shape)} != {expected[k]}" for k in sorted(expected)
             if k in state and tuple(state[k].shape) != expected[k]]
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: weights do not match a StyleGAN2 generator with "
            f"img_resolution={G.img_resolution}, num_ws={G.num_ws}, w_dim={G.w_dim}: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}, wrong shapes {wrong[:5]}")
    G.load_state_dict(dict(state), strict=True)


def detect_format(path: str | os.PathLike[str]) -> str:
    """``'ada_pickle'``, ``'rosinality'`` or ``'safetensors'`` from the first bytes and suffix.

    Raises:
        CheckpointError: the file is missing, empty or of none of these kinds.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(SNIFF_BYTES)
    except OSError as error:
        raise CheckpointError(f"{path}: cannot read ({error})") from error
    suffix = Path(path).suffix.lower()
    if head.startswith(ZIP_MAGIC):
        return "rosinality"
    if len(head) > 8 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") > 0:
        return "safetensors"
    if head[:1] == bytes([PICKLE_PROTO_OPCODE]):
        # Legacy (pre-1.6) torch.save files are pickles too; the suffix tells them apart.
        return "rosinality" if suffix in (".pt", ".pth", ".ckpt") else "ada_pickle"
    raise CheckpointError(f"{path}: unknown checkpoint layout (first bytes {head[:8]!r}); "
                          "expected a stylegan2-ada-pytorch .pkl, a rosinality .pt or our "
                          ".safetensors + .json")


def load_generator(path: str | os.PathLike[str] | None = None,
                   device: torch.device | str = "cpu") -> Generator:
    """Load a StyleGAN2 generator; no code from the file is ever executed.

    Args:
        path: a stylegan2-ada-pytorch ``.pkl`` snapshot (``G_ema`` is used), a rosinality ``.pt``
            (``g_ema``; ``w_avg`` from ``latent_avg`` or, when absent, estimated from 10,000
            seeded samples), or our ``.safetensors`` with its ``.json``. ``None``: the embedded
            generator ``physlit_aug/assets/generator.safetensors``.
        device: where to put it.

    Returns:
        The :class:`~physlit_aug.latent.stylegan2.Generator` in eval mode with
        ``requires_grad_(False)`` (gradients still flow to its inputs).

    Raises:
        FileNotFoundError: the file (or the embedded generator) does not exist.
        CheckpointError: unknown layout, truncated file, unsupported configuration, mismatched
            weights or ``num_ws``; :class:`UnsafeCheckpointError` when a pickle asks for a
            global outside the allow-list.
    """
    if path is None:
        if not DEFAULT_GENERATOR_PATH.exists() or not sidecar_path(DEFAULT_GENERATOR_PATH).exists():
            raise FileNotFoundError(
                f"the embedded generator {DEFAULT_GENERATOR_PATH} (with "
                f"{sidecar_path(DEFAULT_GENERATOR_PATH).name}) is not installed; train it with "
                f"`python {TRAIN_GENERATOR_SCRIPT}` or pass the path of a checkpoint")
        path = DEFAULT_GENERATOR_PATH
    path = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"generator checkpoint {path} does not exist")
    kind = detect_format(path)
    if kind == "ada_pickle":
        G = _load_ada_pickle(path)
    elif kind == "rosinality":
        G = _load_rosinality(path)
    else:
        G = _load_own(path)
    return G.eval().requires_grad_(False).to(device)
