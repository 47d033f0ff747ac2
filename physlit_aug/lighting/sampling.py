"""Drawing a :class:`~physlit_aug.lighting.parameters.RelightParams` at a severity level for
the images of a scene: the environment's rotation, exposure, colour temperature, ambient, and
optionally a lamp placed in front of a visible surface and a sun.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from physlit_aug.lighting.parameters import (
    LAMP_CLEARANCE,
    LAMP_DEPTH_FRACTION,
    LAMP_KELVIN,
    LAMP_LIFT,
    LAMP_PULL,
    SUN_ELEVATION_DEG,
    SUN_KELVIN,
    RelightParams,
    white_balanced_rgb,
)
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION, severity_level
from physlit_aug.physics.color import luminance
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.vectors import length

_DRAWS = 22
"""Uniform numbers one :func:`sample_relight_params` call takes from the generator per sample."""
DRAWS = _DRAWS


def _scaled(uniform: Tensor, low: float, high: float) -> Tensor:
    """``uniform`` in [0, 1) mapped to [low, high)."""
    return low + (high - low) * uniform


def reference_irradiance(scene: SceneEstimate) -> Tensor:
    """Mean irradiance ``pi * mean(luminance(S))`` of each image, ``(B,)``: the scale new lights
    are sized against, so that a 'lamp share' means the same in any exposure."""
    shading = scene.shading
    if shading.shape[1] == 3:
        shading = luminance(shading, dim=1)
    if scene.mask is not None:
        weights = scene.mask.to(shading.dtype)
        mean = (shading * weights).sum(dim=(1, 2, 3)) / weights.sum(dim=(1, 2, 3)).clamp_min(1.0)
    else:
        mean = shading.mean(dim=(1, 2, 3))
    return math.pi * mean.clamp_min(1e-4)


def sample_relight_params(scene: SceneEstimate, severity: int, generator: torch.Generator | None,
                          p: float = 1.0, points: Tensor | None = None,
                          reference: Tensor | None = None,
                          uniforms: Tensor | None = None,
                          scale: int = SEVERITY_SCALE_VERSION) -> RelightParams:
    """Draw relighting parameters for every image of ``scene`` at ``severity`` (1..5).

    Random numbers come only from ``generator`` (CPU), in a fixed order, so a seed reproduces a
    draw on any device. Lamp placement and light magnitudes depend on the scene's geometry and
    brightness (:func:`reference_irradiance`).

    Args:
        scene: the images' scene estimates.
        severity: 1..5, see :mod:`physlit_aug.lighting.severity`.
        generator: a CPU ``torch.Generator``.
        p: probability that each sample is relit at all.
        points: the scene's camera-frame points (``depth_to_points``), if already computed.
        reference: :func:`reference_irradiance` of ``scene``, if already computed.
        uniforms: ``(B, DRAWS)`` numbers in ``[0, 1)`` to use instead of drawing from
            ``generator`` (one row per sample; the kornia adapter draws them in its
            ``generate_parameters``); ``uniforms[i]`` gives sample ``i`` what a draw of the
            one-image batch ``i`` would give with the same numbers.
        scale: the severity table's version (:data:`~physlit_aug.lighting.severity.
            SEVERITY_SCALES`; default the current one).

    Returns:
        :class:`RelightParams` on the scene's device.
    """
    level = severity_level(severity, scale)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p must be in [0, 1], got {p}")
    batch = scene.batch_size
    height, width = scene.size
    # All uniforms of the draw in one call, one row per quantity (the generator hands them out
    # in order: the same numbers as one call per row).
    if uniforms is None:
        draws = torch.rand(_DRAWS, batch, generator=generator)
    else:
        if tuple(uniforms.shape) != (batch, _DRAWS):
            raise ValueError(f"uniforms must have shape ({batch}, {_DRAWS}), got "
                             f"{tuple(uniforms.shape)}")
        draws = uniforms.detach().to("cpu", torch.float32).T
    applied = draws[0] < p
    # Rotation, elevation, stops, mireds, ambient: magnitude in [0.5, 1] x bound, random sign.
    bounds = torch.tensor([level.rotation_deg, level.elevation_deg, level.stops, level.mireds,
                           level.ambient_stops])[:, None]
    signed = (0.5 + 0.5 * draws[1:11:2]) * bounds * torch.where(draws[2:11:2] < 0.5, -1.0, 1.0)
    azimuth, elevation, stops, mired, ambient = signed
    lamp_on = draws[11] < level.lamp_probability
    lamp_u = draws[12] * (width - 1)
    lamp_v = draws[13] * 0.7 * (height - 1)  # upper 70% of view
    lamp_fraction = _scaled(draws[14], *LAMP_DEPTH_FRACTION)
    lamp_kelvin = _scaled(draws[15], *LAMP_KELVIN)
    lamp_share = (0.5 + 0.5 * draws[16]) * level.lamp_share
    sun_on = draws[17] < level.sun_probability
    sun_elevation = torch.deg2rad(_scaled(draws[18], *SUN_ELEVATION_DEG))
    sun_azimuth = torch.deg2rad(_scaled(draws[19], -180.0, 180.0))
    sun_kelvin = _scaled(draws[20], *SUN_KELVIN)
    sun_share = (0.5 + 0.5 * draws[21]) * level.sun_share

    device, dtype = scene.device, scene.depth.dtype
    e_ref = (reference_irradiance(scene) if reference is None else reference).to(dtype)
    # Lamp: in front of the surface seen at a random pixel, lifted toward the ceiling.
    rows = lamp_v.round().long().clamp(0, height - 1).to(device)
    cols = lamp_u.round().long().clamp(0, width - 1).to(device)
    batch_index = torch.arange(batch, device=device)
    points = depth_to_points(scene.depth, scene.K) if points is None else points
    anchor = points[batch_index, :, rows, cols]  # (B,3)
    lamp_position = anchor * lamp_fraction.to(device, dtype)[:, None]
    lamp_position[:, 1] -= LAMP_LIFT * anchor[:, 2]
    lamp_position[:, 2] = lamp_position[:, 2].clamp_min(0.1 * anchor[:, 2])
    # Distances over a regular subsample of pixels (every 4th row and column).
    sparse = points[:, :, ::4, ::4].flatten(2)  # (B,3,P)
    lamp_position, median_distance = _clear_lamp(lamp_position, sparse)
    median_distance2 = median_distance**2
    # One black-body evaluation for both lights' colours (each integrates Planck's law).
    colours = white_balanced_rgb(torch.cat([lamp_kelvin, sun_kelvin]).to(dtype)).to(device)
    lamp_colour, sun_colour = colours[:batch], colours[batch:]
    lamp_power = lamp_share.to(device, dtype) * e_ref * median_distance2
    lamp_intensity = lamp_power[:, None] * lamp_colour
    # Sun: elevation above the horizon (camera up is -y), any azimuth (0 = behind the camera).
    sun_direction = sun_direction_from_angles(sun_elevation, sun_azimuth).to(device, dtype)
    sun_irradiance = (sun_share.to(device, dtype) * e_ref)[:, None] * sun_colour
    return RelightParams(
        applied=applied.to(device), azimuth_deg=azimuth.to(device, dtype),
        elevation_deg=elevation.to(device, dtype), stops=stops.to(device, dtype),
        mired_shift=mired.to(device, dtype), ambient_stops=ambient.to(device, dtype),
        lamp_on=lamp_on.to(device), lamp_position=lamp_position, lamp_intensity=lamp_intensity,
        sun_on=sun_on.to(device), sun_direction=sun_direction, sun_irradiance=sun_irradiance,
        shadow_strength=torch.full((batch,), level.shadow_strength, device=device, dtype=dtype),
    )


def sun_direction_from_angles(elevation_rad: Tensor, azimuth_rad: Tensor) -> Tensor:
    """Unit directions toward a sun ``(...,3)`` in the camera frame: ``elevation`` above the
    horizon (camera up is ``-y``), ``azimuth`` about the vertical (0: behind the camera).

    Example:
        >>> sun_direction_from_angles(torch.tensor([0.0]), torch.tensor([0.0])).tolist()
        [[0.0, -0.0, -1.0]]
    """
    cos_e = torch.cos(elevation_rad)
    return torch.stack([cos_e * torch.sin(azimuth_rad), -torch.sin(elevation_rad),
                        -cos_e * torch.cos(azimuth_rad)], dim=-1)


def _clear_lamp(position: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Pull each lamp ``(B,3)`` toward the camera (along its ray from the origin, by the first
    factor of :data:`LAMP_PULL` that works) until no surface point ``(B,3,P)`` is closer than
    :data:`LAMP_CLEARANCE` of the median distance; returns the positions and their median
    distances ``(B,)`` to the points. A lamp almost touching a wall would otherwise burn a white
    blob into it (inverse-square falloff), which no room lamp does."""
    # Most draws keep the first candidate: try it alone before measuring all of them.
    distance = length(points - position[:, :, None], dim=1, keepdim=False)  # (B,P)
    median = distance.median(dim=1).values
    if bool((distance.amin(dim=1) >= LAMP_CLEARANCE * median).all()):
        return position * LAMP_PULL[0], median
    pull = torch.tensor(LAMP_PULL, dtype=position.dtype, device=position.device)
    candidates = position[:, None, :] * pull[None, :, None]  # (B,C,3)
    distance = length(points[:, None] - candidates[..., None], dim=2, keepdim=False)  # (B,C,P)
    median = distance.median(dim=2).values  # (B,C)
    clear = distance.amin(dim=2) >= LAMP_CLEARANCE * median
    clear[:, -1] = True  # the nearest candidate to the camera when none is clear
    choice = clear.to(torch.int64).argmax(dim=1)  # the first clear candidate
    index = torch.arange(position.shape[0], device=position.device)
    return candidates[index, choice], median[index, choice]
