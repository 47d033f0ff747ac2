"""Severity levels 1..5 of a relighting, in physical units.

Each level bounds how far a sampled lighting may move from the image's own (fitted) lighting.
A magnitude is drawn uniformly in ``[0.5, 1] x`` the level's bound with a random sign, so levels
are distinct on average and still varied within a level.

========  ========  =========  ======  ======  =======  ======  ======  ========
severity  rotate    elevation  stops   mireds  ambient  lamp p  sun p   shadow
========  ========  =========  ======  ======  =======  ======  ======  ========
1         15 deg    5 deg      0.25    15      0.25     0.15    0.10    0.30
2         30 deg    10 deg     0.50    30      0.50     0.30    0.20    0.50
3         60 deg    20 deg     1.00    60      0.75     0.50    0.30    0.70
4         90 deg    30 deg     1.50    100     1.00     0.65    0.40    0.85
5         135 deg   40 deg     2.00    150     1.50     0.80    0.50    1.00
========  ========  =========  ======  ======  =======  ======  ======  ========

* rotate / elevation: rotation of the environment (and of the dominant light with it) about the
  camera's vertical axis, then about its horizontal axis;
* stops: exposure change, ``x 2^stops`` of the mean shading (the camera auto-exposes after the
  lamp and sun are added, :func:`physlit_aug.lighting.auto_expose`);
* mireds: shift of the colour temperature of the light away from 6504 K (D65), applied as the
  ratio of black-body white points (Planck's law; 1e6 / K);
* ambient: extra change in stops of the uniform (band-0) part of the environment;
* lamp p / sun p: probability of adding a point lamp inside the room / a sun through a window;
* shadow: strength of their shadows (1 = fully dark behind an occluder).
"""

from __future__ import annotations

from dataclasses import dataclass

SEVERITIES = (1, 2, 3, 4, 5)


@dataclass(frozen=True)
class SeverityLevel:
    """Bounds of one severity level (see the module table)."""

    rotation_deg: float
    elevation_deg: float
    stops: float
    mireds: float
    ambient_stops: float
    lamp_probability: float
    sun_probability: float
    shadow_strength: float
    # Share of the scene's mean irradiance a new lamp / sun contributes at the scene's median
    # distance; scales with severity so that stronger levels add more dominant lights.
    lamp_share: float
    sun_share: float


SEVERITY_LEVELS: dict[int, SeverityLevel] = {
    1: SeverityLevel(15.0, 5.0, 0.25, 15.0, 0.25, 0.15, 0.10, 0.30, 0.3, 0.3),
    2: SeverityLevel(30.0, 10.0, 0.50, 30.0, 0.50, 0.30, 0.20, 0.50, 0.5, 0.5),
    3: SeverityLevel(60.0, 20.0, 1.00, 60.0, 0.75, 0.50, 0.30, 0.70, 0.8, 0.8),
    4: SeverityLevel(90.0, 30.0, 1.50, 100.0, 1.00, 0.65, 0.40, 0.85, 1.2, 1.2),
    5: SeverityLevel(135.0, 40.0, 2.00, 150.0, 1.50, 0.80, 0.50, 1.00, 1.6, 1.6),
}


def severity_level(severity: int) -> SeverityLevel:
    """The :class:`SeverityLevel` for ``severity`` in 1..5; a clear error otherwise."""
    if isinstance(severity, bool) or not isinstance(severity, int) or severity not in SEVERITIES:
        raise ValueError(f"severity must be an integer in 1..5, got {severity!r}")
    return SEVERITY_LEVELS[severity]
