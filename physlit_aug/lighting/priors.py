"""The lighting prior of the physics transform, in four parts (this module re-exports them):

* :mod:`~physlit_aug.lighting.parameters`: what a draw is (:class:`RelightParams`) and the
  prior's constants;
* :mod:`~physlit_aug.lighting.sampling`: drawing parameters at a severity level;
* :mod:`~physlit_aug.lighting.application`: applying a draw to an image's own lighting (and
  auto-exposure);
* :mod:`~physlit_aug.lighting.shadows`: the shadows of the draw's lamp and sun.

The fit of an image's own lighting and the ratio scene are :mod:`physlit_aug.physics.fitting`,
the exposure metering :mod:`physlit_aug.physics.exposure`.
"""

from physlit_aug.lighting.application import (
    ambient_floor,
    auto_expose,
    base_for_draw,
    lit_lights_only,
    mean_sh_basis,
    metered_environment,
    relit_lighting,
    rotation_matrix,
)
from physlit_aug.lighting.parameters import (
    LAMP_CLEARANCE,
    LAMP_DEPTH_FRACTION,
    LAMP_KELVIN,
    LAMP_LIFT,
    LAMP_PULL,
    MIN_LIT_FRACTION,
    MIN_SHADING_FRACTION,
    NEUTRAL_KELVIN,
    NEUTRAL_MIRED,
    SUN_ELEVATION_DEG,
    SUN_KELVIN,
    RelightParams,
    identity_params,
    scale_change,
    white_balanced_rgb,
)
from physlit_aug.lighting.sampling import (
    reference_irradiance,
    sample_relight_params,
    sun_direction_from_angles,
)
from physlit_aug.lighting.shadows import (
    SHADOW_MAX_SIDE,
    SHADOW_STEPS,
    ShadowGeometry,
    relight_visibility,
    shadow_geometry,
)
from physlit_aug.physics.exposure import METER_MAX_SIDE, MeterGrid, meter_grid, meter_luminance
from physlit_aug.physics.fitting import ratio_scene

__all__ = [
    "LAMP_CLEARANCE",
    "LAMP_DEPTH_FRACTION",
    "LAMP_KELVIN",
    "LAMP_LIFT",
    "LAMP_PULL",
    "METER_MAX_SIDE",
    "MIN_LIT_FRACTION",
    "MIN_SHADING_FRACTION",
    "NEUTRAL_KELVIN",
    "NEUTRAL_MIRED",
    "SHADOW_MAX_SIDE",
    "SHADOW_STEPS",
    "SUN_ELEVATION_DEG",
    "SUN_KELVIN",
    "MeterGrid",
    "RelightParams",
    "ShadowGeometry",
    "ambient_floor",
    "auto_expose",
    "base_for_draw",
    "identity_params",
    "lit_lights_only",
    "mean_sh_basis",
    "meter_grid",
    "meter_luminance",
    "metered_environment",
    "ratio_scene",
    "reference_irradiance",
    "relight_visibility",
    "relit_lighting",
    "rotation_matrix",
    "sample_relight_params",
    "scale_change",
    "shadow_geometry",
    "sun_direction_from_angles",
    "white_balanced_rgb",
]
