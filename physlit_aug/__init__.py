"""physlit_aug: physically based relighting augmentation.

Same scene, same materials, new light that a real light source could have made.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# albumentations asks PyPI for a newer release when it is first imported; this library never
# touches the network, so that check is off unless the user has set the variable themselves.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")

from physlit_aug._version import __version__
from physlit_aug.datasets import RelitDataset
from physlit_aug.estimators.api import estimate
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import fit_lighting, relight, render
from physlit_aug.transforms import PhysicsRelight

if TYPE_CHECKING:
    from physlit_aug import bench

__all__ = [
    "DirectionalLights",
    "Lighting",
    "PhysicsRelight",
    "PointLights",
    "RelitDataset",
    "SceneEstimate",
    "__version__",
    "bench",
    "estimate",
    "fit_lighting",
    "relight",
    "render",
]

_LAZY_SUBMODULES = ("bench",)
"""Subpackages loaded on first access (``pa.bench``), not by ``import physlit_aug``."""


def __getattr__(name: str) -> Any:
    if name in _LAZY_SUBMODULES:
        return importlib.import_module(f"physlit_aug.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
