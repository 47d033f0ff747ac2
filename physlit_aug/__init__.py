"""physlit_aug: physically based relighting augmentation.

Same scene, same materials, new light that a real light source could have made.
"""

from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import fit_lighting, relight, render

__version__ = "0.1.0"

__all__ = [
    "DirectionalLights",
    "Lighting",
    "PointLights",
    "SceneEstimate",
    "__version__",
    "fit_lighting",
    "relight",
    "render",
]
