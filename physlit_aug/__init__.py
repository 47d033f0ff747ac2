"""physlit_aug: physically based relighting augmentation.

Same scene, same materials, new light that a real light source could have made.
"""

from physlit_aug import bench
from physlit_aug._version import __version__
from physlit_aug.datasets import RelitDataset
from physlit_aug.estimators.api import estimate
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import fit_lighting, relight, render
from physlit_aug.transforms import PhysicsRelight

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
