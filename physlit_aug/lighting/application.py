"""Applying a draw to an image's own lighting: rotation, exposure, colour, ambient and the
added lamp and sun (:func:`relit_lighting`), the ambient floor, the metered environment of a
direction bank, and auto-exposure (the metering itself is
:mod:`physlit_aug.physics.exposure`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from physlit_aug.lighting.parameters import (
    MIN_LIT_FRACTION,
    MIN_MIRED,
    MIN_SHADING_FRACTION,
    NEUTRAL_MIRED,
    RelightParams,
    _constant,
    white_balanced_rgb,
)
from physlit_aug.physics.cached import zonal_factors
from physlit_aug.physics.color import luminance, mired_to_kelvin
from physlit_aug.physics.exposure import MeterGrid, meter_luminance, scale_to_luminance
from physlit_aug.physics.fitting import row_strips, scene_rows, sh_basis_maps
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import SH_C00, sh_rotate


def rotation_matrix(azimuth_deg: Tensor, elevation_deg: Tensor) -> Tensor:
    """``R = R_x(elevation) R_y(azimuth)`` in the camera frame, ``(B,3,3)``.

    ``R_y`` turns about the vertical axis (y, down), ``R_x`` about the horizontal axis (x).
    """
    angles = torch.deg2rad(torch.stack([azimuth_deg, elevation_deg]))
    (ca, ce), (sa, se) = torch.cos(angles), torch.sin(angles)
    # R_x(e) R_y(a) multiplied out: R_y = [[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]],
    # R_x = [[1, 0, 0], [0, ce, -se], [0, se, ce]].
    return torch.stack([ca, torch.zeros_like(ca), sa,
                        se * sa, ce, -se * ca,
                        -ce * sa, se, ce * ca], dim=-1).view(-1, 3, 3)


def mean_sh_basis(scene: SceneEstimate, basis: Tensor | None = None,
                  max_pixels: int | None = None) -> Tensor:
    """Mean over each image's valid pixels of the SH basis at its normals, ``(B,9)``.

    The mean diffuse shading of any SH lighting ``L`` over the image is then
    ``sum_lm (A_l / pi) L_lm mean(Y_lm)``: exposure can be metered without rendering.

    Args:
        scene: the images' scene estimates.
        basis: ``sh_basis_maps(scene.normals)`` ``(B,9,H*W)`` if already computed.
        max_pixels: sum over strips of rows with at most this many pixels (bounds the memory of
            huge images; not with ``basis``); None: in one pass.
    """
    if basis is not None and max_pixels is not None:
        raise ValueError("mean_sh_basis: give basis or max_pixels, not both")
    batch, _, height, width = scene.normals.shape
    total = count = None
    for rows in row_strips(height, batch * width, max_pixels):
        part = scene if max_pixels is None else scene_rows(scene, rows)
        values = sh_basis_maps(part.normals) if basis is None else basis  # (B,9,N)
        if part.mask is None:
            terms = values.sum(dim=2), torch.full_like(values[:, :1, 0], values.shape[2])
        else:  # a matrix product: a masked sum over (B,9,N) is several times slower
            weights = part.mask.flatten(2).to(values.dtype)  # (B,1,N)
            terms = torch.bmm(values, weights.transpose(1, 2))[..., 0], weights.sum(dim=2)
        if total is None or count is None:
            total, count = terms
        else:
            total, count = total + terms[0], count + terms[1]
    assert total is not None and count is not None
    return total / count.clamp_min(1.0)


def _mean_shading(sh: Tensor, mean_basis: Tensor) -> Tensor:
    """Mean shading ``(B,3)`` of SH lighting ``sh`` (B,9,3) given :func:`mean_sh_basis`."""
    weights = (mean_basis.to(sh.dtype) * zonal_factors(sh.dtype, sh.device))[:, None, :]
    return torch.matmul(weights, sh)[:, 0]


def _min_shading(sh: Tensor) -> Tensor:
    """Smallest luminance of the shading ``E(n)/pi`` over all normal directions, ``(B,)``."""
    shading = torch.matmul(_constant("sphere", sh.dtype, sh.device), sh)  # (B,D,3)
    return luminance(shading, dim=-1)[..., 0].amin(dim=1)


def ambient_floor(lighting: Lighting, mean_basis: Tensor,
                  fraction: float = MIN_SHADING_FRACTION) -> Lighting:
    """Add uniform ambient light until no surface orientation gets less than ``fraction`` of the
    image's mean shading.

    An order-2 fit can have negative lobes (ringing) toward directions the image does not show;
    a rotation would bring them into view as black regions. Indoors, interreflections never leave
    a surface fully unlit, so the fitted environment is given that floor. The minimum over all
    orientations is invariant under rotation, so the floor holds for every rotated draw, and
    applying it twice changes nothing.
    """
    mean = luminance(_mean_shading(lighting.sh, mean_basis), dim=-1)[:, 0]
    # min + d = fraction * (mean + d): the added ambient raises the mean as well.
    lift = (fraction * mean.clamp_min(0.0) - _min_shading(lighting.sh)).clamp_min(0.0)
    lift = lift / (1.0 - fraction) / SH_C00
    sh = torch.cat([lighting.sh[:, :1] + lift[:, None, None], lighting.sh[:, 1:]], dim=1)
    return Lighting.trusted(sh, lighting.point_lights, lighting.directional_lights)


def metered_environment(environment: Tensor, base: Lighting, mean_basis: Tensor) -> Lighting:
    """An SH environment ``(B,9,3)`` scaled to the mean brightness ``base`` gives the view (an
    auto-exposing camera) and floored like the image's own (:func:`ambient_floor`).

    Used where a lighting prior (a direction bank's) proposes whole environments: the image's
    exposure is kept, the direction and colour of the light come from the prior.
    """
    environment = environment.to(base.sh)
    before = luminance(_mean_shading(base.sh, mean_basis), dim=-1)[:, 0]
    after = luminance(_mean_shading(environment, mean_basis), dim=-1)[:, 0]
    scaled = environment * (before / after.clamp_min(1e-8))[:, None, None]
    return ambient_floor(Lighting.trusted(scaled), mean_basis)


def base_for_draw(base: Lighting, params: RelightParams, mean_basis: Tensor) -> Lighting:
    """The lighting a draw starts from: the image's own, or ``params.environment`` metered to
    it (:func:`metered_environment`) where the draw carries one."""
    if params.environment is None:
        return base
    return metered_environment(params.environment, base, mean_basis)


def relit_lighting(base: Lighting, params: RelightParams,
                   mean_basis: Tensor | None = None) -> Lighting:
    """Apply ``params`` to the images' own lighting ``base`` (SH part; its lights are dropped).

    With ``mean_basis`` (:func:`mean_sh_basis` of the scene) the camera re-meters after the
    rotation, as an auto-exposing camera would: the rotated environment is scaled back to the
    image's original mean brightness (and, where rotation left the view almost unlit, topped up
    with ambient light to at least :data:`MIN_LIT_FRACTION` of it) before the exposure change in
    stops. Rotation then moves light across the scene instead of switching it off (pass a base
    through :func:`ambient_floor` first so that no orientation it can turn into view is unlit).

    The new lighting always carries one point light and one directional light (zero where the
    draw has none), so batches keep one shape.

    Raises:
        ValueError: ``params`` fails :meth:`RelightParams.check`.
    """
    params.check()
    dtype = base.sh.dtype
    rotation = rotation_matrix(params.azimuth_deg, params.elevation_deg).to(dtype)
    sh = sh_rotate(base.sh, rotation)
    if mean_basis is not None:
        before = luminance(_mean_shading(base.sh, mean_basis), dim=-1)[:, 0]
        after = luminance(_mean_shading(sh, mean_basis), dim=-1)[:, 0]
        floor = MIN_LIT_FRACTION * before
        lift = (floor - after).clamp_min(0.0) / SH_C00  # band-0 radiance adding `lift` shading
        sh = torch.cat([sh[:, :1] + lift[:, None, None], sh[:, 1:]], dim=1)
        after = torch.maximum(after, floor)
        sh = sh * (before / after.clamp_min(1e-8))[:, None, None]
    scale = torch.exp2(params.stops)[:, None, None]
    ambient = torch.exp2(params.ambient_stops)
    kelvin = mired_to_kelvin((NEUTRAL_MIRED + params.mired_shift).clamp_min(MIN_MIRED))
    tint = white_balanced_rgb(kelvin.to(dtype)).to(base.sh.device)
    sh = sh * scale * tint[:, None, :]
    sh = torch.cat([sh[:, :1] * ambient[:, None, None], sh[:, 1:]], dim=1)
    if mean_basis is not None:  # less ambient must not leave orientations unlit either
        sh = ambient_floor(Lighting.trusted(sh), mean_basis).sh
    lamp = params.lamp_on.to(dtype)[:, None] * params.lamp_intensity * scale[:, :, 0]
    sun = params.sun_on.to(dtype)[:, None] * params.sun_irradiance * scale[:, :, 0]
    return Lighting.trusted(  # from checked parameters and a checked base
        sh,
        PointLights.trusted(position=params.lamp_position[:, None], intensity=lamp[:, None]),
        DirectionalLights.trusted(direction=params.sun_direction[:, None],
                                  irradiance=sun[:, None]),
    )


def auto_expose(lighting: Lighting, base: Lighting, params: RelightParams,
                grid: MeterGrid, base_luminance: Tensor | None = None) -> Lighting:
    """Scale the whole new ``lighting`` (environment, lamp and sun) so that the view's mean
    luminance is ``2^stops`` times what it is under ``base``, the lighting it was drawn from.

    A camera with auto-exposure meters the total light: a lamp or sun added to a room makes it
    brighter only as far as ``stops`` says, and the rest of the room darkens relative to it, as
    in a photograph. Both means are of the diffuse radiance (albedo times shading clamped at 0,
    unshadowed) on ``grid``, a regular subsample of the view (:func:`meter_grid`);
    ``base_luminance`` is :func:`meter_luminance` of ``base`` if already computed (it does not
    depend on the draw).
    """
    if base_luminance is None:
        base_luminance = meter_luminance(base, grid)
    dtype = lighting.sh.dtype
    target = base_luminance.to(dtype) * torch.exp2(params.stops.to(dtype))
    return scale_to_luminance(lighting, target, grid)


def lit_lights_only(lighting: Lighting, params: RelightParams) -> tuple[Lighting, list[int]]:
    """Drop the lamp and/or the sun of :func:`relit_lighting` where no sample of the batch has
    it on; returns the lighting and the indices of the lights kept (0 lamp, 1 sun: the channels
    of :func:`relight_visibility` that go with it).

    A light that is off has zero intensity and adds exactly nothing, so the shading is the same;
    skipping it saves its per-pixel geometry (most of the cost of the discrete lights).

    Example:
        >>> from physlit_aug.lighting import identity_params
        >>> sh = torch.zeros(1, 9, 3)
        >>> light = relit_lighting(Lighting(sh=sh), identity_params(1))
        >>> kept, channels = lit_lights_only(light, identity_params(1))
        >>> kept.num_point_lights, kept.num_directional_lights, channels
        (0, 0, [])
    """
    lamp, sun = bool(params.lamp_on.any()), bool(params.sun_on.any())
    channels = [index for index, on in enumerate((lamp, sun)) if on]
    if lamp and sun:
        return lighting, channels
    kept = Lighting.trusted(lighting.sh, point_lights=lighting.point_lights if lamp else None,
                    directional_lights=lighting.directional_lights if sun else None)
    return kept, channels
