"""Lighting priors: sample a new, physically plausible lighting relative to an image's own."""

from physlit_aug.lighting.priors import (
    RelightParams,
    ShadowGeometry,
    ambient_floor,
    base_for_draw,
    identity_params,
    mean_sh_basis,
    metered_environment,
    ratio_scene,
    reference_irradiance,
    relight_visibility,
    relit_lighting,
    rotation_matrix,
    sample_relight_params,
    shadow_geometry,
)
from physlit_aug.lighting.severity import SEVERITY_LEVELS, SeverityLevel, severity_level

__all__ = [
    "SEVERITY_LEVELS",
    "RelightParams",
    "SeverityLevel",
    "ShadowGeometry",
    "ambient_floor",
    "base_for_draw",
    "identity_params",
    "mean_sh_basis",
    "metered_environment",
    "ratio_scene",
    "reference_irradiance",
    "relight_visibility",
    "relit_lighting",
    "rotation_matrix",
    "sample_relight_params",
    "severity_level",
    "shadow_geometry",
]
