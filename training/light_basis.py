"""How much of an image no lighting of a known scene explains: the physics residual's fit.

Light transport is linear in the lights' intensities, so every lighting of a scene with known
normals, depth and albedo ``A`` makes a shading that is a combination of per-light shading maps:
for the environment the 9 order-2 SH irradiance maps (any sign: an environment is not a sum of
positive lobes in this basis), for each discrete light its unit-intensity diffuse shading with
its shadows (non-negative: a light cannot be dimmer than off). :func:`light_basis` builds such
maps for the SH environment and a fixed set of candidate lamps (the product's placement rule on a
grid of anchor pixels) and suns (a grid of directions above the horizon), plus any lights the
caller knows of (a rendered scene's own); :func:`lighting_residual` fits ``lin J / A`` with them
(non-negative where required, by accelerated projected gradient) and returns the mean absolute
radiance the best fit leaves, ``mean |lin J - A S_fit|``. A change of light leaves little; paint
(a change that follows the albedo, not the geometry) leaves it all.

References: light transport is linear in the sources (e.g. Debevec et al., "Acquiring the
Reflectance Field of a Human Face", SIGGRAPH 2000); FISTA: Beck & Teboulle, SIAM J. Imaging
Sciences 2(1), 2009.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from physlit_aug.lighting.priors import sun_direction_from_angles
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.shading import diffuse_shading
from physlit_aug.physics.shadows import screen_space_visibility

SH_MAPS = 9
LAMP_ROWS, LAMP_COLS = 3, 4
"""Candidate lamps: anchors on this grid of pixels (upper 70% of the view, as the product's)."""
LAMP_FRACTIONS = (0.5, 0.8)
"""Each lamp sits at this fraction of its anchor's distance from the camera."""
SUN_ELEVATIONS_DEG = (20.0, 45.0, 70.0)
SUN_AZIMUTHS = 8
RIDGE = 1e-6
"""Tikhonov weight of the fit, relative to the mean diagonal of the normal equations."""
ITERATIONS = 400
ALBEDO_MIN = 0.02
"""Pixels whose albedo is this dark in a channel are left out of the fit and the residual."""


def sun_directions(dtype: torch.dtype = torch.float32) -> Tensor:
    """``(S,3)`` unit directions toward candidate suns, camera frame (up is ``-y``), every
    elevation of :data:`SUN_ELEVATIONS_DEG` at :data:`SUN_AZIMUTHS` azimuths."""
    elevation = torch.tensor(SUN_ELEVATIONS_DEG, dtype=torch.float64).deg2rad()
    azimuth = torch.arange(SUN_AZIMUTHS, dtype=torch.float64) * (2.0 * math.pi / SUN_AZIMUTHS)
    grid_e, grid_a = torch.meshgrid(elevation, azimuth, indexing="ij")
    return sun_direction_from_angles(grid_e.flatten(), grid_a.flatten()).to(dtype)


def lamp_positions(points: Tensor) -> Tensor:
    """``(B,L,3)`` candidate lamp positions in front of a grid of the visible surface."""
    _, _, height, width = points.shape
    rows = torch.linspace(0, 0.7 * (height - 1), LAMP_ROWS).round().long()
    cols = torch.linspace(0, width - 1, LAMP_COLS + 2)[1:-1].round().long()
    anchors = points[:, :, rows][:, :, :, cols].flatten(2).transpose(1, 2)  # (B,R*C,3)
    return torch.cat([anchors * f for f in LAMP_FRACTIONS], dim=1)


def light_basis(normals: Tensor, depth: Tensor, K: Tensor, lighting: Lighting | None = None,
                visibility: Tensor | None = None) -> Tensor:
    """``(B, J, H, W)`` white diffuse shading maps: the :data:`SH_MAPS` SH irradiance maps, then
    (non-negative) the discrete lights of ``lighting`` with their ``visibility`` ``(B,N+M,H,W)``
    (a render's own lights and shadows; screen-space shadows when not given), candidate lamps
    and candidate suns (unit intensity, screen-space shadows from ``depth``)."""
    batch = normals.shape[0]
    dtype, device = normals.dtype, normals.device
    points = depth_to_points(depth, K)
    maps = []
    for i in range(SH_MAPS):
        sh = torch.zeros(batch, 9, 3, dtype=dtype, device=device)
        sh[:, i] = 1.0
        maps.append(diffuse_shading(normals, Lighting(sh=sh))[:, :1])
    zero_sh = torch.zeros(batch, 9, 3, dtype=dtype, device=device)
    white = torch.ones(batch, 1, 3, dtype=dtype, device=device)
    if lighting is not None and visibility is not None:
        own = lighting.num_point_lights + lighting.num_directional_lights
        for j in range(own):
            unit = _unit_light(lighting, j, white)
            maps.append(diffuse_shading(normals, unit, points=points,
                                        visibility=visibility[:, j:j + 1])[:, :1])
    lamps = lamp_positions(points)
    suns = sun_directions(dtype).to(device)[None].expand(batch, -1, -1)
    if lighting is not None and visibility is None:
        if lighting.point_lights is not None:
            lamps = torch.cat([lamps, lighting.point_lights.position.to(dtype)], dim=1)
        if lighting.directional_lights is not None:
            suns = torch.cat([suns, lighting.directional_lights.direction.to(dtype)], dim=1)
    extent = 4.0 * depth.flatten(1).amax(1).view(-1, 1, 1, 1)
    for j in range(lamps.shape[1]):
        position = lamps[:, j]
        to_lamp = position[:, :, None, None] - points
        distance = to_lamp.norm(dim=1, keepdim=True).clamp_min(1e-6)
        visible = screen_space_visibility(points, depth, K, to_lamp / distance, distance)
        light = Lighting(sh=zero_sh, point_lights=PointLights(position=position[:, None],
                                                              intensity=white))
        maps.append(diffuse_shading(normals, light, points=points, visibility=visible)[:, :1])
    for j in range(suns.shape[1]):
        direction = suns[:, j]
        visible = screen_space_visibility(points, depth, K, direction[:, :, None, None], extent)
        light = Lighting(sh=zero_sh, directional_lights=DirectionalLights(
            direction=direction[:, None], irradiance=white * math.pi))
        maps.append(diffuse_shading(normals, light, visibility=visible)[:, :1])
    return torch.cat(maps, dim=1)


def _unit_light(lighting: Lighting, index: int, white: Tensor) -> Lighting:
    """Discrete light ``index`` of ``lighting`` (point lights first) alone, at unit intensity."""
    zero_sh = torch.zeros_like(lighting.sh)
    points = lighting.num_point_lights
    if index < points:
        assert lighting.point_lights is not None
        position = lighting.point_lights.position[:, index:index + 1]
        return Lighting(sh=zero_sh, point_lights=PointLights(position=position, intensity=white))
    assert lighting.directional_lights is not None
    direction = lighting.directional_lights.direction[:, index - points:index - points + 1]
    return Lighting(sh=zero_sh, directional_lights=DirectionalLights(
        direction=direction, irradiance=white * math.pi))


def fit_shading(basis: Tensor, target: Tensor, weight: Tensor, free: int = SH_MAPS,
                iterations: int = ITERATIONS) -> Tensor:
    """Coefficients ``(B,C,J)`` minimising ``sum weight (basis c - target)^2`` per image and
    channel, with ``c[j] >= 0`` for ``j >= free`` (FISTA on the normal equations, columns
    scaled to unit norm first).

    Args:
        basis: ``(B,J,H,W)`` maps.
        target: ``(B,C,H,W)`` values to explain.
        weight: ``(B,C,H,W)`` per-pixel weights (0 leaves a pixel out).
        free: how many leading maps take any sign.
        iterations: FISTA steps.
    """
    X = basis.flatten(2).double()  # (B,J,N)
    y = target.flatten(2).double()  # (B,C,N)
    w = weight.flatten(2).double()
    gram = torch.einsum("bjn,bcn,bkn->bcjk", X, w, X)  # (B,C,J,J)
    rhs = torch.einsum("bjn,bcn->bcj", X, w * y)
    scale = gram.diagonal(dim1=-2, dim2=-1).clamp_min(1e-12).rsqrt()  # unit columns
    gram = gram * scale[..., :, None] * scale[..., None, :]
    rhs = rhs * scale
    J = gram.shape[-1]
    gram = gram + RIDGE * torch.eye(J, dtype=gram.dtype, device=gram.device)
    step = 1.0 / torch.linalg.eigvalsh(gram)[..., -1:].clamp_min(1e-12)  # 1 / Lipschitz
    lower = torch.full((J,), -math.inf, dtype=gram.dtype, device=gram.device)
    lower[free:] = 0.0
    c = torch.zeros_like(rhs)
    momentum, t = c.clone(), 1.0
    for _ in range(iterations):
        gradient = torch.einsum("bcjk,bck->bcj", gram, momentum) - rhs
        updated = torch.maximum(momentum - step * gradient, lower)
        t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        momentum = updated + ((t - 1.0) / t_next) * (updated - c)
        c, t = updated, t_next
    return (c * scale).to(basis.dtype)


def lighting_residual(linear: Tensor, albedo: Tensor, basis: Tensor,
                      free: int = SH_MAPS) -> Tensor:
    """``mean |linear - A S_fit|`` per image ``(B,)``, ``S_fit`` the best non-negative-light
    combination of ``basis`` for ``linear / A`` (pixels with albedo > :data:`ALBEDO_MIN`; the
    fit weighs each pixel by ``A^2``, i.e. it fits the radiance).

    Example:
        >>> basis = torch.rand(1, 12, 8, 8, generator=torch.Generator().manual_seed(0))
        >>> albedo = torch.full((1, 3, 8, 8), 0.5)
        >>> lit = albedo * (basis[:, 10:11] * 2.0 + basis[:, :1])  # a light and some SH
        >>> float(lighting_residual(lit, albedo, basis)) < 1e-3 * float(lit.mean())
        True
    """
    valid = (albedo > ALBEDO_MIN).to(linear.dtype)
    coefficients = fit_shading(basis, linear / albedo.clamp_min(ALBEDO_MIN),
                               valid * albedo.square(), free=free)
    shading = torch.einsum("bcj,bjhw->bchw", coefficients, basis)
    error = (linear - albedo * shading).abs() * valid
    return error.flatten(1).sum(1) / valid.flatten(1).sum(1).clamp_min(1.0)
