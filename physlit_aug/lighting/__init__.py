"""Lighting priors: sample a new, physically plausible lighting relative to an image's own."""

from physlit_aug.lighting.priors import (
    RelightParams,
    ambient_floor,
    identity_params,
    mean_sh_basis,
    ratio_scene,
    reference_irradiance,
    relight_visibility,
    relit_lighting,
    rotation_matrix,
    sample_relight_params,
)
from physlit_aug.lighting.severity import SEVERITY_LEVELS, SeverityLevel, severity_level

__all__ = [
    "SEVERITY_LEVELS",
    "RelightParams",
    "SeverityLevel",
    "ambient_floor",
    "identity_params",
    "mean_sh_basis",
    "ratio_scene",
    "reference_irradiance",
    "relight_visibility",
    "relit_lighting",
    "rotation_matrix",
    "sample_relight_params",
    "severity_level",
]
