"""Severity levels 1..5 of a relighting, in physical units.

Each level bounds how far a sampled lighting may move from the image's own (fitted) lighting.
A magnitude is drawn uniformly in ``[0.5, 1] x`` the level's bound with a random sign, so levels
are distinct on average and still varied within a level.

========  ========  =========  ======  ======  =======  ======  ======  ========
severity  rotate    elevation  stops   mireds  ambient  lamp p  sun p   shadow
========  ========  =========  ======  ======  =======  ======  ======  ========
1         30 deg    10 deg     0.50    30      0.50     0.30    0.20    0.50
2         75 deg    25 deg     1.25    80      0.90     0.60    0.35    0.80
3         135 deg   40 deg     2.00    150     1.50     0.80    0.50    1.00
4         180 deg   55 deg     2.75    240     2.25     0.95    0.65    1.00
5         180 deg   70 deg     3.50    350     3.00     1.00    0.80    1.00
========  ========  =========  ======  ======  =======  ======  ======  ========

* rotate / elevation: rotation of the environment (and of the dominant light with it) about the
  camera's vertical axis, then about its horizontal axis;
* stops: exposure change, ``x 2^stops`` of the mean shading (the camera auto-exposes after the
  lamp and sun are added, :func:`physlit_aug.lighting.auto_expose`);
* mireds: shift of the colour temperature of the light away from 6504 K (D65), applied as the
  ratio of black-body white points (Planck's law; 1e6 / K), no bluer than the locus' end
  (:data:`~physlit_aug.lighting.parameters.MIN_MIRED`);
* ambient: extra change in stops of the uniform (band-0) part of the environment;
* lamp p / sun p: probability of adding a point lamp inside the room / a sun through a window;
* shadow: strength of their shadows (1 = fully dark behind an occluder).

The scale is calibrated against real lighting changes (version :data:`SEVERITY_SCALE_VERSION`;
``docs/value_study.md``): on path-traced scenes under unseen lightings (sun, coloured lamps,
night, a grazing lamp) the first scale (version 1, whose 5 is this 3) shifted test sets far
less than the real lightings did, so relit test sets ranked segmentation models poorly, and
models trained at its default severity lost to 2D lighting transforms. Level 3 is version 1's
5, level 1 its 2; levels 4 and 5 continue each column past it.
"""

from __future__ import annotations

from dataclasses import dataclass

SEVERITIES = (1, 2, 3, 4, 5)

SEVERITY_SCALE_VERSION = 2
"""Version of :data:`SEVERITY_LEVELS` (1: the first table, whose 5 is this 3); relit sets,
caches and manifests made at one version are not comparable with another's."""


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


SEVERITY_SCALES: dict[int, dict[int, SeverityLevel]] = {
    1: {
        1: SeverityLevel(15.0, 5.0, 0.25, 15.0, 0.25, 0.15, 0.10, 0.30, 0.3, 0.3),
        2: SeverityLevel(30.0, 10.0, 0.50, 30.0, 0.50, 0.30, 0.20, 0.50, 0.5, 0.5),
        3: SeverityLevel(60.0, 20.0, 1.00, 60.0, 0.75, 0.50, 0.30, 0.70, 0.8, 0.8),
        4: SeverityLevel(90.0, 30.0, 1.50, 100.0, 1.00, 0.65, 0.40, 0.85, 1.2, 1.2),
        5: SeverityLevel(135.0, 40.0, 2.00, 150.0, 1.50, 0.80, 0.50, 1.00, 1.6, 1.6),
    },
    2: {
        1: SeverityLevel(30.0, 10.0, 0.50, 30.0, 0.50, 0.30, 0.20, 0.50, 0.5, 0.5),
        2: SeverityLevel(75.0, 25.0, 1.25, 80.0, 0.90, 0.60, 0.35, 0.80, 1.0, 1.0),
        3: SeverityLevel(135.0, 40.0, 2.00, 150.0, 1.50, 0.80, 0.50, 1.00, 1.6, 1.6),
        4: SeverityLevel(180.0, 55.0, 2.75, 240.0, 2.25, 0.95, 0.65, 1.00, 2.6, 2.6),
        5: SeverityLevel(180.0, 70.0, 3.50, 350.0, 3.00, 1.00, 0.80, 1.00, 4.0, 4.0),
    },
}
"""Every version of the table, by version: what a relight, a benchmark build or a direction
bank made at an earlier version draws with (``severity_scale=``)."""

SEVERITY_LEVELS: dict[int, SeverityLevel] = SEVERITY_SCALES[SEVERITY_SCALE_VERSION]
"""The current table (the module's)."""


def check_severity_scale(scale: int) -> int:
    """``scale`` if it is a version of :data:`SEVERITY_SCALES`; a clear error otherwise."""
    if isinstance(scale, bool) or not isinstance(scale, int) or scale not in SEVERITY_SCALES:
        raise ValueError(f"severity_scale must be one of {sorted(SEVERITY_SCALES)}, got "
                         f"{scale!r}")
    return scale


def severity_level(severity: int, scale: int = SEVERITY_SCALE_VERSION) -> SeverityLevel:
    """The :class:`SeverityLevel` for ``severity`` in 1..5 of the table's version ``scale``; a
    clear error otherwise."""
    if isinstance(severity, bool) or not isinstance(severity, int) or severity not in SEVERITIES:
        raise ValueError(f"severity must be an integer in 1..5, got {severity!r}")
    return SEVERITY_SCALES[check_severity_scale(scale)][severity]
