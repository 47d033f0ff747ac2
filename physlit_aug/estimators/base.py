"""What a depth estimator and an intrinsic decomposer are, and how they are found by name.

Two protocols (structural: any object with the right ``__call__`` and ``identity`` qualifies, no
base class needed):

* :class:`DepthEstimator`: ``estimator(image) -> DepthPrediction`` for an sRGB batch
  ``(B,3,H,W)`` in ``[0, 1]``; the prediction has the input's spatial size.
* :class:`IntrinsicDecomposer`: ``decomposer(image, normals) -> (albedo, shading)`` with
  ``albedo * shading ~ srgb_to_linear(image)``.

Both carry ``identity``: a string that changes whenever the output could (name, version of the
code path, hash of the weights and of the settings). A cache of scene estimates keys on it.

Registry: :func:`get_depth_estimator` and :func:`get_decomposer` accept an object (returned as
is), a registered name (``"retinex"``) or ``"name:argument"`` (``"midas:/path/to/MiDaS"``,
``"hf:/path/to/model_dir"``), the argument becoming the factory's first positional argument.
Factories are registered as ``"module:attribute"`` strings and imported on first use, so
registering costs nothing and optional dependencies stay optional; a network that is not part of
this version yet (``"bundled"``) resolves to a clear error that says what to pass instead.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import inspect
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from physlit_aug import checks

HASH_CHUNK_BYTES = 1 << 20
"""Read size when hashing weight files."""

IDENTITY_HASH_CHARS = 16
"""Hex characters of a SHA-256 kept in an identity string (64 bits)."""


@dataclass(frozen=True)
class DepthPrediction:
    """Output of a :class:`DepthEstimator` for a batch of ``B`` images of size ``(H, W)``.

    Attributes:
        depth: z-depth ``(B,1,H,W)``, > 0 where valid. Metric (metres) when ``is_metric``,
            otherwise in arbitrary scene units (relative estimators map their affine-invariant
            output to a fixed depth range, see :func:`physlit_aug.physics.geometry.
            inverse_depth_to_depth`).
        K: intrinsics ``(B,3,3)`` at ``(H, W)`` if the estimator knows or predicts them, else
            ``None`` (the caller then assumes a field of view).
        normals: unit normals ``(B,3,H,W)`` facing the camera if the estimator predicts them,
            else ``None`` (the caller derives them from ``depth``).
        is_metric: whether ``depth`` is in metres.
        mask: optional bool ``(B,1,H,W)``, ``False`` where the depth is not valid (holes).

    Example:
        >>> pred = DepthPrediction(depth=torch.ones(2, 1, 4, 5))
        >>> pred.depth.shape, pred.K, pred.is_metric
        (torch.Size([2, 1, 4, 5]), None, False)
    """

    depth: Tensor
    K: Tensor | None = None
    normals: Tensor | None = None
    is_metric: bool = False
    mask: Tensor | None = None


@runtime_checkable
class DepthEstimator(Protocol):
    """Monocular depth from an sRGB batch; see :class:`DepthPrediction`.

    ``resolution_free`` (optional attribute, default ``False``): the estimator's cost and memory
    do not grow with the image (e.g. user-given depth), so :func:`physlit_aug.estimators.estimate`
    calls it at full resolution instead of the bounded working resolution.

    ``takes_camera`` (optional attribute, default ``False``): ``__call__(image, K=...)`` accepts
    the intrinsics ``(B,3,3)`` of ``image``; ``estimate`` passes them when its caller gives ``K``
    or ``fov_deg`` (a known camera), and calls ``__call__(image)`` otherwise.
    """

    @property
    def identity(self) -> str:
        """Name, code version and weights/settings hash; equal identities give equal outputs."""
        ...

    def __call__(self, image: Tensor) -> DepthPrediction:
        """``image`` ``(B,3,H,W)`` sRGB in ``[0, 1]`` -> prediction at ``(H, W)``."""
        ...


@runtime_checkable
class IntrinsicDecomposer(Protocol):
    """Intrinsic images ``I ~ A * S`` of an sRGB batch, in linear RGB.

    ``__call__(image, normals)``: ``image`` ``(B,3,H,W)`` sRGB in ``[0, 1]``, ``normals``
    ``(B,3,H,W)`` unit facing the camera or ``None`` -> ``albedo`` ``(B,3,H,W)`` in ``[0, 1]`` and
    ``shading`` ``(B,1,H,W)`` (or ``(B,3,H,W)`` for tinted shading), ``>= 0``, linear RGB.
    """

    @property
    def identity(self) -> str:
        """Name, code version and weights/settings hash; equal identities give equal outputs."""
        ...

    def __call__(self, image: Tensor, normals: Tensor | None) -> tuple[Tensor, Tensor]:
        ...


class EstimatorNotAvailableError(RuntimeError):
    """A registered estimator whose implementation is not part of this installation."""


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks (weight files can be gigabytes).

    Example:
        >>> import tempfile, os
        >>> with tempfile.NamedTemporaryFile(delete=False) as f:
        ...     _ = f.write(b"abc")
        >>> sha256_file(f.name)[:12]; os.unlink(f.name)
        'ba7816bf8f01'
    """
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(HASH_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def settings_hash(settings: Mapping[str, Any]) -> str:
    """Short stable hash of a JSON-able settings dict (keys sorted), for identity strings.

    Example:
        >>> settings_hash({"b": 1, "a": 2.0}) == settings_hash({"a": 2.0, "b": 1})
        True
    """
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:IDENTITY_HASH_CHARS]


def tensor_hash(*tensors: Tensor | None) -> str:
    """Short hash of tensor contents (dtype, shape and bytes), for user-supplied data.

    Example:
        >>> a, b = tensor_hash(torch.zeros(2)), tensor_hash(torch.zeros(2))
        >>> a == b, a == tensor_hash(torch.ones(2))
        (True, False)
    """
    digest = hashlib.sha256()
    for tensor in tensors:
        if tensor is None:
            digest.update(b"none")
            continue
        flat = tensor.detach().cpu().contiguous()
        digest.update(f"{flat.dtype}{tuple(flat.shape)}".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    return digest.hexdigest()[:IDENTITY_HASH_CHARS]


def check_intrinsics(name: str, K: object, batch: int | None = None) -> Tensor:
    """Validate a pinhole matrix: ``(3,3)`` or ``(B,3,3)``, finite, positive focal lengths.

    Returns ``(B,3,3)`` (a ``(3,3)`` input gets a batch dim of 1).
    """
    K = checks.check_tensor(name, K)
    checks.check_floating(name, K)
    if K.ndim == 2:
        K = K[None]
    checks.check_shape(name, K, ("B", 3, 3))
    checks.check_finite(name, K)
    if bool((K[:, 0, 0] <= 0).any()) or bool((K[:, 1, 1] <= 0).any()):
        raise ValueError(f"{name} must have positive focal lengths K[0,0], K[1,1]")
    bottom = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not bool(torch.allclose(K[:, 2], bottom.expand_as(K[:, 2]))):
        raise ValueError(f"{name} must have last row (0, 0, 1), got {K[0, 2].tolist()}")
    if batch is not None and K.shape[0] not in (1, batch):
        raise ValueError(f"{name} has batch size {K.shape[0]}, expected {batch} or 1 (shared)")
    return K


def check_depth_prediction(name: str, prediction: object, batch: int, height: int,
                           width: int) -> DepthPrediction:
    """Validate what a (possibly third-party) estimator returned for a ``(B,3,H,W)`` input."""
    if not isinstance(prediction, DepthPrediction):
        raise TypeError(f"{name} must return a DepthPrediction, got {type(prediction).__name__}")
    depth = checks.check_tensor(f"{name}.depth", prediction.depth)
    checks.check_floating(f"{name}.depth", depth)
    checks.check_shape(f"{name}.depth", depth, (batch, 1, height, width))
    valid = prediction.mask
    if valid is not None:
        checks.check_shape(f"{name}.mask", valid, (batch, 1, height, width))
        if valid.dtype != torch.bool:
            raise TypeError(f"{name}.mask must be bool, got {valid.dtype}")
    good = torch.isfinite(depth) & (depth > 0)
    bad = ~good if valid is None else (~good & valid)
    if bool(bad.any()):
        raise ValueError(f"{name}.depth has {int(bad.sum())} non-finite or non-positive values "
                         "where it is marked valid")
    if prediction.K is not None:
        check_intrinsics(f"{name}.K", prediction.K, batch)
    if prediction.normals is not None:
        normals = checks.check_tensor(f"{name}.normals", prediction.normals)
        checks.check_shape(f"{name}.normals", normals, (batch, 3, height, width))
        checks.check_finite(f"{name}.normals", normals)
        checks.check_unit_vectors(f"{name}.normals", normals, dim=1,
                                  mask=None if valid is None else valid[:, 0])
    return prediction


def check_decomposition(name: str, albedo: object, shading: object, batch: int, height: int,
                        width: int) -> tuple[Tensor, Tensor]:
    """Validate what a (possibly third-party) decomposer returned for a ``(B,3,H,W)`` input."""
    albedo = checks.check_tensor(f"{name} albedo", albedo)
    shading = checks.check_tensor(f"{name} shading", shading)
    checks.check_shape(f"{name} albedo", albedo, (batch, 3, height, width))
    checks.check_shape(f"{name} shading", shading, (batch, None, height, width))
    checks.check_channels(f"{name} shading", shading, (1, 3))
    for label, value in ((f"{name} albedo", albedo), (f"{name} shading", shading)):
        checks.check_floating(label, value)
        checks.check_finite_in_range(label, value, 0.0)
    return albedo, shading


# --- registry ------------------------------------------------------------------------------------

Factory = Callable[..., Any]

_DEPTH_ESTIMATORS: dict[str, str | Factory] = {
    "bundled": "physlit_aug.estimators.bundled:BundledDepth",
    "given": "physlit_aug.estimators.depth:GivenDepth",
    "midas": "physlit_aug.estimators.midas:MiDaSDepth",
    "hf": "physlit_aug.estimators.hf:HFDepth",
}
_DECOMPOSERS: dict[str, str | Factory] = {
    "bundled": "physlit_aug.estimators.bundled:BundledIntrinsics",
    "retinex": "physlit_aug.estimators.retinex:RetinexDecomposer",
}

_ALTERNATIVES = {
    "depth estimator": (
        "pass depth= a (B,1,H,W) depth tensor or GivenDepth(depth, K=... or fov_deg=...), "
        "'midas:/path/to/MiDaS-repo' (torch.hub local repo with weights/<checkpoint>.pt), "
        "or 'hf:/path/to/model_dir' (a local transformers depth model, extra 'hf')"),
    "intrinsic decomposer": "pass intrinsics='retinex' (optimisation, no weights needed)",
}


def register_depth_estimator(name: str, factory: str | Factory) -> None:
    """Register a depth estimator factory under ``name`` (``"module:attribute"`` or callable)."""
    _DEPTH_ESTIMATORS[_check_name(name)] = factory
    named_depth_estimator.cache_clear()


def register_decomposer(name: str, factory: str | Factory) -> None:
    """Register an intrinsic decomposer factory under ``name`` (``"module:attribute"`` or
    callable)."""
    _DECOMPOSERS[_check_name(name)] = factory
    named_decomposer.cache_clear()


def available_depth_estimators() -> list[str]:
    """Registered depth estimator names (some may need weights or extras to construct)."""
    return sorted(_DEPTH_ESTIMATORS)


def available_decomposers() -> list[str]:
    """Registered intrinsic decomposer names."""
    return sorted(_DECOMPOSERS)


def _satisfies(obj: object) -> bool:
    """Callable with an ``identity``, checked statically: a lazily computed identity (a weights
    hash) is not evaluated, unlike ``isinstance`` against the protocol on Python < 3.12."""
    return callable(obj) and _has_attribute(obj, "identity")


def _has_attribute(obj: object, name: str) -> bool:
    try:
        inspect.getattr_static(obj, name)
    except AttributeError:
        return False
    return True


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not name.isidentifier() or name != name.lower():
        raise ValueError(f"estimator names are lower-case identifiers, got {name!r}")
    return name


def _resolve(kind: str, name: str, factory: str | Factory) -> Factory:
    if callable(factory):
        return factory
    module_name, _, attribute = factory.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name != module_name:
            raise
        raise EstimatorNotAvailableError(
            f"the {kind} '{name}' is not available in this version of physlit_aug "
            f"(module {module_name} is missing); {_ALTERNATIVES[kind]}") from None
    resolved = getattr(module, attribute, None)
    if resolved is None:
        raise EstimatorNotAvailableError(
            f"the {kind} '{name}' is not available: {module_name} has no {attribute}; "
            f"{_ALTERNATIVES[kind]}")
    return resolved


def _lookup(kind: str, registry: Mapping[str, str | Factory], spec: str,
            kwargs: Mapping[str, Any]) -> Any:
    name, sep, argument = spec.partition(":")
    if name not in registry:
        raise ValueError(f"unknown {kind} {spec!r}; registered: {', '.join(sorted(registry))}")
    factory = _resolve(kind, name, registry[name])
    return factory(argument, **kwargs) if sep else factory(**kwargs)


def get_depth_estimator(name_or_obj: str | DepthEstimator, **kwargs: Any) -> DepthEstimator:
    """A depth estimator from a name, ``"name:argument"``, or an object (returned as is).

    Args:
        name_or_obj: e.g. ``"midas:/opt/MiDaS"``, ``"hf:/models/depth-anything-v2-small"``, or an
            object satisfying :class:`DepthEstimator`.
        **kwargs: passed to the factory (only with a name).

    Raises:
        ValueError: unknown name. TypeError: an object without ``__call__``/``identity``.
        EstimatorNotAvailableError: the name is registered but its implementation is missing.

    Example:
        >>> get_depth_estimator("nope")
        Traceback (most recent call last):
        ...
        ValueError: unknown depth estimator 'nope'; registered: ...bundled, given, hf, midas...
    """
    if isinstance(name_or_obj, str):
        estimator = _lookup("depth estimator", _DEPTH_ESTIMATORS, name_or_obj, kwargs)
    else:
        if kwargs:
            raise TypeError("keyword arguments are only accepted with an estimator name")
        estimator = name_or_obj
    if not _satisfies(estimator):
        raise TypeError("a depth estimator needs __call__(image) -> DepthPrediction and an "
                        f"identity string, got {type(estimator).__name__}")
    return estimator


def get_decomposer(name_or_obj: str | IntrinsicDecomposer, **kwargs: Any) -> IntrinsicDecomposer:
    """An intrinsic decomposer from a name, ``"name:argument"``, or an object (returned as is).

    Example:
        >>> get_decomposer("retinex").identity.startswith("retinex")
        True
    """
    if isinstance(name_or_obj, str):
        decomposer = _lookup("intrinsic decomposer", _DECOMPOSERS, name_or_obj, kwargs)
    else:
        if kwargs:
            raise TypeError("keyword arguments are only accepted with a decomposer name")
        decomposer = name_or_obj
    if not _satisfies(decomposer):
        raise TypeError("an intrinsic decomposer needs __call__(image, normals) -> (albedo, "
                        f"shading) and an identity string, got {type(decomposer).__name__}")
    return decomposer


NAMED_ESTIMATORS_KEPT = 4
"""Estimators given by name that a process keeps built (least recently used dropped first)."""


@functools.lru_cache(maxsize=NAMED_ESTIMATORS_KEPT)
def named_depth_estimator(name: str) -> DepthEstimator:
    """The depth estimator registered as ``name`` (``"name:argument"``), built once per process.

    Building one builds its nets and reads its weights (the bundled ones: about as long as
    estimating a 256x256 image; a third-party model: seconds), which ``estimate()`` given a
    name would otherwise pay on every call. A weights file changed on disk is read again only
    after ``named_depth_estimator.cache_clear()`` (registering a name clears it too).
    """
    return get_depth_estimator(name)


@functools.lru_cache(maxsize=NAMED_ESTIMATORS_KEPT)
def named_decomposer(name: str) -> IntrinsicDecomposer:
    """The intrinsic decomposer registered as ``name``, built once per process (see
    :func:`named_depth_estimator`)."""
    return get_decomposer(name)
