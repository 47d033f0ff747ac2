"""The validated arguments of :class:`~physlit_aug.transforms.PhysicsRelight` and its adapters.

:class:`RelightConfig` holds the arguments the core transform and the torchvision,
albumentations and kornia adapters share, checked once, here, so that each of them refuses a bad
argument with the same message. Errors are :class:`ConfigError`, which is both a ``ValueError``
and a ``TypeError``: a wrong type and a wrong value are both "a bad argument", and code written
against either built-in keeps working.

A frozen dataclass rather than a pydantic model: the checks are a dozen plain comparisons, the
messages name the argument and the value in the library's own words, and the core transform
does not depend on pydantic (albumentations brings it, the core does not need it).

Example:
    >>> RelightConfig(severity=2).severity
    2
    >>> RelightConfig(severity=6)
    Traceback (most recent call last):
    ...
    physlit_aug.config.ConfigError: severity must be an integer in 1..5, got 6
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from physlit_aug.estimators.depth import HOLE_POLICIES
from physlit_aug.lighting.severity import SEVERITIES, SEVERITY_SCALE_VERSION, SEVERITY_SCALES
from physlit_aug.physics.fitting import FIT_SMOOTHNESS

MIN_MAX_SIDE = 16
"""Smallest working resolution of the estimators (their nets need at least 16 pixels a side)."""


class ConfigError(TypeError, ValueError):
    """A bad argument of :class:`RelightConfig` (an argument of the wrong type or value)."""


def _is_number(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float))


def _check_bool(name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} must be a bool, got {value!r}")


def _check_estimator(name: str, value: object) -> None:
    """An estimator argument: None, a name, or an object with ``__call__`` (checked fully when
    it is resolved, :func:`~physlit_aug.estimators.base.get_depth_estimator`)."""
    if value is None or isinstance(value, str):
        return
    if hasattr(value, "shape") and hasattr(value, "dtype"):  # a tensor or an array
        raise ConfigError(
            f"{name}= takes an estimator name, an estimator object or None, not an array: pass "
            "per-image depth with the image instead (t(image, depth=...); torchvision: a Depth "
            "in the sample; albumentations: the 'depth' target with additional_targets="
            "{'depth': 'mask'})")
    if not callable(value):
        raise ConfigError(f"{name}: expected an estimator name (str), an estimator object or "
                          f"None, got {type(value).__name__}")


@dataclass(frozen=True)
class RelightConfig:
    """Arguments shared by :class:`~physlit_aug.transforms.PhysicsRelight` and its adapters,
    validated on construction (see the class docs of the transform for what each one does).

    Attributes:
        severity: 1..5.
        severity_scale: the severity table's version
            (:data:`~physlit_aug.lighting.severity.SEVERITY_SCALES`; default the current one).
        p: probability that each sample is relit, in ``[0, 1]``.
        seed: the generator's seed, an int, or None (the transform draws one).
        depth, intrinsics: estimator names, estimator objects or None (the defaults).
        fov_deg: horizontal field of view assumed when the camera is unknown, in ``[1, 179]``
            degrees, or None.
        shadows: cast screen-space shadows from the added lamp and sun.
        max_side: working resolution of the estimators, an int >= :data:`MIN_MAX_SIDE`.
        auto_exposure: meter each new lighting to the draw's exposure change.
        fit_smoothness: smoothness prior of the fit of the image's own lighting, finite, >= 0.
        compiled: run the ``torch.compile``'d stages.
        depth_holes: what a given depth pixel ``<= 0`` means (adapters' ``Depth`` / ``depth``
            targets): ``"fill"`` or ``"error"``.
    """

    severity: int = 3
    severity_scale: int = SEVERITY_SCALE_VERSION
    p: float = 1.0
    seed: int | None = None
    depth: Any = None
    intrinsics: Any = None
    fov_deg: float | None = None
    shadows: bool = True
    max_side: int = 512
    auto_exposure: bool = True
    fit_smoothness: float = FIT_SMOOTHNESS
    compiled: bool = False
    depth_holes: str = "fill"

    def __post_init__(self) -> None:
        severity = self.severity
        if isinstance(severity, bool) or not isinstance(severity, int) or (
                severity not in SEVERITIES):
            raise ConfigError(f"severity must be an integer in 1..5, got {severity!r}")
        scale = self.severity_scale
        if isinstance(scale, bool) or not isinstance(scale, int) or scale not in SEVERITY_SCALES:
            raise ConfigError(f"severity_scale must be one of {sorted(SEVERITY_SCALES)}, got "
                              f"{scale!r}")
        if not _is_number(self.p) or not 0.0 <= self.p <= 1.0:
            raise ConfigError(f"p must be a number in [0, 1], got {self.p!r}")
        if self.seed is not None and (isinstance(self.seed, bool)
                                      or not isinstance(self.seed, int)):
            raise ConfigError(f"seed must be an int or None, got {type(self.seed).__name__}")
        _check_estimator("depth", self.depth)
        _check_estimator("intrinsics", self.intrinsics)
        if self.fov_deg is not None and (not _is_number(self.fov_deg)
                                         or not 1.0 <= self.fov_deg <= 179.0):
            raise ConfigError(f"fov_deg must be in [1, 179] degrees, got {self.fov_deg!r}")
        _check_bool("shadows", self.shadows)
        if (isinstance(self.max_side, bool) or not isinstance(self.max_side, int)
                or self.max_side < MIN_MAX_SIDE):
            raise ConfigError(f"max_side must be an integer >= {MIN_MAX_SIDE}, got "
                              f"{self.max_side!r}")
        _check_bool("auto_exposure", self.auto_exposure)
        if not _is_number(self.fit_smoothness) or not 0.0 <= self.fit_smoothness < math.inf:
            raise ConfigError(f"fit_smoothness must be a finite number >= 0, got "
                              f"{self.fit_smoothness!r}")
        _check_bool("compiled", self.compiled)
        if self.depth_holes not in HOLE_POLICIES:
            raise ConfigError(f"depth_holes must be one of {HOLE_POLICIES}, got "
                              f"{self.depth_holes!r}")
        # Numbers in one type whatever was passed (an int p or fit_smoothness is a float).
        object.__setattr__(self, "p", float(self.p))
        object.__setattr__(self, "fit_smoothness", float(self.fit_smoothness))
        if self.fov_deg is not None:
            object.__setattr__(self, "fov_deg", float(self.fov_deg))

    def replace(self, **changes: Any) -> RelightConfig:
        """A copy with ``changes``, validated again."""
        return dataclasses.replace(self, **changes)

    def transform_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :class:`~physlit_aug.transforms.PhysicsRelight` (all but
        ``depth_holes``, which belongs to the adapters' depth inputs)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values.pop("depth_holes")
        return values
