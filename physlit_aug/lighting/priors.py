"""Sampling a new lighting relative to an image's own: sample the parameters, then apply them.

The image's lighting is first explained by an SH environment (:func:`physlit_aug.fit_lighting`).
A :class:`RelightParams` then describes, per sample and in physical units, how the new light
differs: rotation of the environment (azimuth about the camera's vertical axis, elevation about
its horizontal axis), exposure in stops, colour temperature shift in mireds (black-body white
points), ambient change, and optionally a lamp inside the room (a point light with inverse-square
falloff, placed in front of a visible surface) and a sun (a directional light), both with shadows
from screen-space rays through the depth map. Sampling and applying are separate so that a draw
can be replayed exactly (``PhysicsRelight(params=...)``).
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug import checks
from physlit_aug.lighting.severity import severity_level
from physlit_aug.physics.cached import (
    PreparedRelight,
    prepare_diffuse,
    prepare_relight,
    relight_prepared,
    zonal_factors,
)
from physlit_aug.physics.color import kelvin_to_rgb, luminance, mired_to_kelvin, srgb_to_linear
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import SH_C00, sh_basis, sh_rotate
from physlit_aug.physics.shading import diffuse_shading
from physlit_aug.physics.shadows import screen_space_visibility
from physlit_aug.physics.vectors import length
from physlit_aug.relighting import row_strips, scene_rows, sh_basis_maps

NEUTRAL_KELVIN = 6504.0
NEUTRAL_MIRED = 1e6 / NEUTRAL_KELVIN
LAMP_KELVIN = (2700.0, 4000.0)
SUN_KELVIN = (4500.0, 6500.0)
SUN_ELEVATION_DEG = (20.0, 65.0)
# A lamp sits at this fraction of the way from the camera to a visible surface point...
LAMP_DEPTH_FRACTION = (0.35, 0.8)
# ...raised by this fraction of that point's depth (camera up is -y).
LAMP_LIFT = 0.15
# A lamp keeps at least this fraction of the scene's median distance from every visible surface
# (else it is pulled toward the camera): its irradiance never exceeds ~1/0.3^2 = 11x its share.
LAMP_CLEARANCE = 0.3
LAMP_PULL = (1.0, 0.85, 0.7, 0.55, 0.4, 0.25)
# Auto-exposure meters the discrete lights on a grid whose longer side is at most this.
METER_MAX_SIDE = 64
SHADOW_STEPS = 16
SHADOW_MAX_SIDE = 128
# After a rotation the view keeps at least this fraction of its mean brightness (ambient fill).
MIN_LIT_FRACTION = 0.35
# ...and no surface orientation gets less than this fraction of the mean shading (ambient floor).
MIN_SHADING_FRACTION = 0.1


_BOOL_FIELDS = ("applied", "lamp_on", "sun_on")


@dataclass(frozen=True)
class RelightParams:
    """One draw of relighting parameters for a batch; every field is a ``(B,...)`` tensor.

    Fields: ``applied`` (B,) bool (the per-sample ``p`` decision), ``azimuth_deg``,
    ``elevation_deg``, ``stops``, ``mired_shift``, ``ambient_stops`` (B,), ``lamp_on`` (B,) bool,
    ``lamp_position`` (B,3) camera frame, ``lamp_intensity`` (B,3) radiant intensity, ``sun_on``
    (B,) bool, ``sun_direction`` (B,3) unit toward the sun, ``sun_irradiance`` (B,3),
    ``shadow_strength`` (B,) in [0, 1]; optional ``environment`` (B,9,3): an SH environment that
    replaces the image's own before the rest applies (drawn from a direction bank's lighting
    prior, see :func:`metered_environment`; None: the image's own, rotated).
    """

    applied: Tensor
    azimuth_deg: Tensor
    elevation_deg: Tensor
    stops: Tensor
    mired_shift: Tensor
    ambient_stops: Tensor
    lamp_on: Tensor
    lamp_position: Tensor
    lamp_intensity: Tensor
    sun_on: Tensor
    sun_direction: Tensor
    sun_irradiance: Tensor
    shadow_strength: Tensor
    environment: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.applied.shape[0])

    def _present(self) -> list[str]:
        return [f.name for f in fields(self) if getattr(self, f.name) is not None]

    def check(self) -> None:
        """Raise ``ValueError`` naming the field at fault unless every value is finite, light
        powers are non-negative, sun directions are unit vectors (within 1e-2) and shadow
        strengths lie in [0, 1]. One pass and one device sync when all is well (it runs on every
        relight: the lightings built from the parameters are not checked again)."""
        present = self._present()
        values = [getattr(self, name).reshape(-1) for name in present
                  if name not in _BOOL_FIELDS]
        powers = torch.cat([self.lamp_intensity.reshape(-1), self.sun_irradiance.reshape(-1)])
        norm = (self.sun_direction * self.sun_direction).sum(dim=-1).sqrt()
        strength = self.shadow_strength
        good = (torch.isfinite(torch.cat(values)).all() & (powers >= 0.0).all()
                & ((norm - 1.0).abs() <= 1e-2).all() & (strength >= 0.0).all()
                & (strength <= 1.0).all())
        if bool(good):
            return
        for name in present:
            if name not in _BOOL_FIELDS:
                checks.check_finite(f"RelightParams.{name}", getattr(self, name))
        for name in ("lamp_intensity", "sun_irradiance"):
            checks.check_range(f"RelightParams.{name}", getattr(self, name), 0.0, None)
        checks.check_unit_vectors("RelightParams.sun_direction", self.sun_direction, dim=-1)
        checks.check_range("RelightParams.shadow_strength", strength, 0.0, 1.0)

    def to(self, device: torch.device | str) -> RelightParams:
        return RelightParams(**{name: getattr(self, name).to(device) for name in self._present()})

    def select(self, index: int | Tensor) -> RelightParams:
        """The parameters of one sample (an int: batch size 1) or of the samples a 1-d index
        tensor picks, in its order (repeats allowed)."""
        rows = slice(index, index + 1) if isinstance(index, int) else index
        return RelightParams(**{name: getattr(self, name)[rows] for name in self._present()})

    def as_dict(self) -> dict[str, list[object]]:
        """Plain Python values (for manifests and logs); :meth:`from_dict` inverts it."""
        return {name: getattr(self, name).tolist() for name in self._present()}

    @classmethod
    def from_dict(cls, values: dict[str, list[object]],
                  dtype: torch.dtype = torch.float32) -> RelightParams:
        """Rebuild parameters from :meth:`as_dict` output (booleans stay booleans)."""
        names = {f.name for f in fields(cls)}
        optional = {"environment"}
        if not names - optional <= set(values) <= names:
            raise ValueError(f"RelightParams.from_dict: expected keys {sorted(names)} "
                             f"({sorted(optional)} optional), got {sorted(values)}")
        return cls(**{name: torch.tensor(values[name], dtype=torch.bool
                                         if name in _BOOL_FIELDS else dtype)
                      for name in names if name in values})


def identity_params(batch: int, device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32) -> RelightParams:
    """Parameters that change nothing (no rotation, 0 stops, no lamp, no sun)."""
    def zeros(*shape: int) -> Tensor:
        return torch.zeros(batch, *shape, device=device, dtype=dtype)

    off = torch.zeros(batch, dtype=torch.bool, device=device)
    up = zeros(3)
    up[:, 1] = -1.0
    return RelightParams(applied=torch.ones(batch, dtype=torch.bool, device=device),
                         azimuth_deg=zeros(), elevation_deg=zeros(), stops=zeros(),
                         mired_shift=zeros(), ambient_stops=zeros(), lamp_on=off,
                         lamp_position=zeros(3), lamp_intensity=zeros(3), sun_on=off.clone(),
                         sun_direction=up, sun_irradiance=zeros(3), shadow_strength=zeros())


def scale_change(params: RelightParams, strength: Tensor | float) -> RelightParams:
    """The same lighting change at ``strength`` times its size (a float or per sample ``(B,)``).

    Rotation angles, stops, mireds and ambient stops scale linearly and the lamp's and sun's
    intensities in proportion, so ``strength`` 0 changes nothing and 1 gives ``params`` back; the
    lamp's position, the sun's direction, the colours and the shadow strength are kept. Used to
    pair a latent edit of strength ``alpha`` with the physics change it should make. A draw that
    carries an absolute ``environment`` has no size to scale and is refused.

    Example:
        >>> half = scale_change(identity_params(2), 0.5)
        >>> half.stops.tolist(), half.applied.tolist()
        ([0.0, 0.0], [True, True])
    """
    if params.environment is not None:
        raise ValueError("scale_change: params carry an absolute environment, which has no "
                         "size to scale")
    s = torch.as_tensor(strength, dtype=params.stops.dtype, device=params.stops.device)
    if s.dim() == 0:
        s = s.expand(params.batch_size)
    if s.shape != (params.batch_size,):
        raise ValueError(f"scale_change: strength must be a float or have shape "
                         f"({params.batch_size},), got {tuple(s.shape)}")
    if not bool(torch.isfinite(s).all()):
        raise ValueError("scale_change: strength has NaN or Inf values")
    return replace(params, azimuth_deg=params.azimuth_deg * s,
                   elevation_deg=params.elevation_deg * s, stops=params.stops * s,
                   mired_shift=params.mired_shift * s, ambient_stops=params.ambient_stops * s,
                   lamp_intensity=params.lamp_intensity * s[:, None],
                   sun_irradiance=params.sun_irradiance * s[:, None])


_DRAWS = 22
"""Uniform numbers one :func:`sample_relight_params` call takes from the generator per sample."""


def _scaled(uniform: Tensor, low: float, high: float) -> Tensor:
    """``uniform`` in [0, 1) mapped to [low, high)."""
    return low + (high - low) * uniform


@functools.lru_cache(maxsize=8)
def _constant(name: str, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Constants of this module, built once per dtype and device as normal tensors (outside
    ``torch.inference_mode`` even when first asked for inside it, so autograd can use them
    later, as :func:`physlit_aug.physics.color._cmf_quadrature` does): ``"neutral"`` the colour
    of the neutral black body, ``"sphere"`` the shading weights at :data:`_SPHERE` ``(D,9)``."""
    with torch.inference_mode(False), torch.no_grad():
        if name == "neutral":
            return kelvin_to_rgb(torch.tensor(NEUTRAL_KELVIN, dtype=dtype, device=device))
        assert name == "sphere", name
        return sh_basis(_SPHERE.to(device=device, dtype=dtype)) * zonal_factors(dtype, device)


def white_balanced_rgb(temperature_k: Tensor) -> Tensor:
    """``kelvin_to_rgb(temperature_k, white_balance_k=NEUTRAL_KELVIN)``, ``(..., 3)``.

    The colour of the neutral black body is computed once per dtype and device: von Kries
    balancing divides by it and the luminance is normalised again, so its scale does not matter
    and the result equals :func:`~physlit_aug.physics.color.kelvin_to_rgb` to float rounding.

    Example:
        >>> white_balanced_rgb(torch.tensor([NEUTRAL_KELVIN])).round(decimals=5)
        tensor([[1., 1., 1.]])
    """
    neutral = _constant("neutral", temperature_k.dtype, temperature_k.device)
    rgb = kelvin_to_rgb(temperature_k) / neutral
    return rgb / luminance(rgb, dim=-1)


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


def sample_relight_params(scene: SceneEstimate, severity: int, generator: torch.Generator,
                          p: float = 1.0, points: Tensor | None = None,
                          reference: Tensor | None = None) -> RelightParams:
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

    Returns:
        :class:`RelightParams` on the scene's device.
    """
    level = severity_level(severity)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p must be in [0, 1], got {p}")
    batch = scene.batch_size
    height, width = scene.size
    # All uniforms of the draw in one call, one row per quantity (the generator hands them out
    # in order: the same numbers as one call per row).
    draws = torch.rand(_DRAWS, batch, generator=generator)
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


def _sphere_directions(count: int = 128) -> Tensor:
    """A Fibonacci lattice of ``count`` unit directions covering the sphere evenly."""
    i = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt(1.0 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


_SPHERE = _sphere_directions()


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
    kelvin = mired_to_kelvin(NEUTRAL_MIRED + params.mired_shift)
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


@dataclass(frozen=True)
class MeterGrid:
    """A regular subsample of a scene's pixels, where auto-exposure meters the view:
    ``normals``, camera-frame ``points`` and ``albedo``, all ``(B,3,h,w)``; ``prepared`` their
    :func:`~physlit_aug.physics.cached.prepare_diffuse` buffers (built here when not given)."""

    normals: Tensor
    points: Tensor
    albedo: Tensor
    prepared: PreparedRelight | None = None

    def __post_init__(self) -> None:
        if self.prepared is None:
            object.__setattr__(self, "prepared",
                               prepare_diffuse(self.normals, self.points, self.albedo))


def meter_grid(scene: SceneEstimate, image: Tensor, base: Lighting, srgb: bool = False,
               max_side: int = METER_MAX_SIDE,
               effective_albedo: Tensor | None = None) -> MeterGrid:
    """Every ``s``-th pixel of ``scene`` in both directions, ``s`` the smallest stride that keeps
    the longer side at most ``max_side``, with the reflectance the relit image is formed with
    there: the ratio form's effective albedo of ``image`` (linear RGB, or sRGB with ``srgb``;
    converted after subsampling) under ``base`` (the floored
    fitted lighting, :func:`ratio_scene` and :func:`~physlit_aug.physics.cached.prepare_relight`),
    so that the meter sees what the output will show. Per pixel, hence the same for a whole
    image and for its strips; ``effective_albedo`` ``(B,3,H,W)``, where the caller has it at full
    resolution (:class:`~physlit_aug.physics.cached.PreparedRelight`), is subsampled instead of
    computed again (``image`` and ``base`` are then not needed)."""
    stride = max(1, math.ceil(max(scene.size) / max_side))
    grid = copy.copy(scene)
    for item in fields(scene):
        value = getattr(scene, item.name)
        if value is not None and item.name != "K":
            object.__setattr__(grid, item.name, value[:, :, ::stride, ::stride])
    K = scene.K.clone()  # pixel (s u, s v) of the full image is pixel (u, v) of the grid
    K[:, :2, :] = K[:, :2, :] / stride
    object.__setattr__(grid, "K", K)
    if effective_albedo is not None:
        albedo = effective_albedo[:, :, ::stride, ::stride]
    else:
        image = image[:, :, ::stride, ::stride]
        image = srgb_to_linear(image) if srgb else image
        albedo = prepare_relight(image, ratio_scene(grid, base)).effective_albedo.view_as(
            grid.normals)
    return MeterGrid(normals=grid.normals, points=depth_to_points(grid.depth, K), albedo=albedo)


def meter_luminance(lighting: Lighting, grid: MeterGrid) -> Tensor:
    """Mean luminance ``(B,)`` of the view under ``lighting`` as :func:`auto_expose` meters it:
    the diffuse radiance (albedo times shading clamped at 0, unshadowed) on ``grid``."""
    assert grid.prepared is not None
    radiance = relight_prepared(grid.prepared, lighting)  # albedo * diffuse shading
    return luminance(radiance, dim=1).mean(dim=(1, 2, 3)).to(lighting.sh.dtype)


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
    gain = (target / meter_luminance(lighting, grid).clamp_min(1e-8))[:, None, None]
    point, sun = lighting.point_lights, lighting.directional_lights
    return Lighting.trusted(  # a positive gain keeps every property of the lighting
        lighting.sh * gain,
        None if point is None else PointLights.trusted(point.position, point.intensity * gain),
        None if sun is None else DirectionalLights.trusted(sun.direction, sun.irradiance * gain))


def lit_lights_only(lighting: Lighting, params: RelightParams) -> tuple[Lighting, list[int]]:
    """Drop the lamp and/or the sun of :func:`relit_lighting` where no sample of the batch has
    it on; returns the lighting and the indices of the lights kept (0 lamp, 1 sun: the channels
    of :func:`relight_visibility` that go with it).

    A light that is off has zero intensity and adds exactly nothing, so the shading is the same;
    skipping it saves its per-pixel geometry (most of the cost of the discrete lights).

    Example:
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


def _with_shading(scene: SceneEstimate, shading: Tensor) -> SceneEstimate:
    """``scene`` with ``shading`` replaced, skipping the dataclass's validation (which costs more
    than the whole shading pass): every field comes from a validated scene, and ``shading`` is a
    clamped render of its normals, finite and of the right shape by construction."""
    updated = copy.copy(scene)
    object.__setattr__(updated, "shading", shading)
    return updated


def ratio_scene(scene: SceneEstimate, base: Lighting, basis: Tensor | None = None
                ) -> SceneEstimate:
    """``scene`` with its shading replaced by the shading of its fitted lighting ``base``.

    Relighting by the ratio ``S'(L') / S(L)`` of two renders of the same smooth lighting model (the
    quotient-image idea, Shashua & Riklin-Raviv 2001) changes only what the lighting change
    explains: parameters that change nothing give back the input exactly, and detail the model
    cannot represent (contact shadows, interreflections, estimation errors) is carried over instead
    of being re-shaded wrongly.

    Args:
        scene: the images' scene estimates.
        base: their lighting (an SH environment; discrete lights are rendered too).
        basis: ``sh_basis_maps(scene.normals)`` ``(B,9,H*W)`` if already computed; an SH-only
            ``base`` is then shaded by one small matrix product against it.
    """
    has_lights = base.num_point_lights + base.num_directional_lights > 0
    if basis is None or has_lights:
        points = depth_to_points(scene.depth, scene.K)
        shading = diffuse_shading(scene.normals, base, points)
    else:
        zonal = zonal_factors(basis.dtype, basis.device)[:, None]
        coefficients = (base.sh.to(basis.dtype) * zonal).transpose(1, 2)
        shading = torch.bmm(coefficients, basis).clamp_min_(0.0).view_as(scene.albedo)
    return _with_shading(scene, shading)


@dataclass(frozen=True)
class ShadowGeometry:
    """The depth buffer shadows are traced against, at the shadow working resolution.

    ``depth`` ``(B,1,h,w)``, ``K`` ``(B,3,3)`` and ``points`` ``(B,3,h,w)`` at that resolution;
    ``extent`` ``(B,1,1,1)`` the largest depth (how far rays toward the sun march); ``size`` the
    full ``(H, W)`` the visibility is returned at.
    """

    depth: Tensor
    K: Tensor
    points: Tensor
    extent: Tensor
    size: tuple[int, int]

    @property
    def scaled(self) -> bool:
        """Whether shadows are traced below the full resolution."""
        return tuple(self.depth.shape[-2:]) != self.size


def shadow_geometry(scene: SceneEstimate, max_side: int = SHADOW_MAX_SIDE) -> ShadowGeometry:
    """The draw-independent part of :func:`relight_visibility` (compute it once per scene).

    The depth map is resampled (nearest) so that its longer side is at most ``max_side``, with
    the intrinsics scaled to match (pixel centres at integer coordinates).
    """
    height, width = scene.size
    depth, K = scene.depth, scene.K
    scale = min(1.0, max_side / max(height, width))
    if scale < 1.0:
        size = (max(2, round(height * scale)), max(2, round(width * scale)))
        depth = F.interpolate(depth, size=size, mode="nearest")
        K = K.clone()
        K[:, 0, :] = K[:, 0, :] * (size[1] / width)
        K[:, 1, :] = K[:, 1, :] * (size[0] / height)
        # pixel centres at integer coordinates: c' = (c + 0.5) s - 0.5
        K[:, 0, 2] = (scene.K[:, 0, 2] + 0.5) * (size[1] / width) - 0.5
        K[:, 1, 2] = (scene.K[:, 1, 2] + 0.5) * (size[0] / height) - 0.5
    extent = depth.flatten(1).max(dim=1).values.view(-1, 1, 1, 1)
    return ShadowGeometry(depth=depth, K=K, points=depth_to_points(depth, K), extent=extent,
                          size=(height, width))


def relight_visibility(scene: SceneEstimate, params: RelightParams,
                       steps: int = SHADOW_STEPS, max_side: int = SHADOW_MAX_SIDE,
                       geometry: ShadowGeometry | None = None,
                       lights: Sequence[int] = (0, 1),
                       trace: Callable[..., Tensor] = screen_space_visibility) -> Tensor:
    """Per-light visibility ``(B,L,H,W)`` with the draw's shadow strength, for the ``lights``
    (0 the lamp, 1 the sun; by default both, ``(B,2,H,W)``).

    Shadows come from :func:`physlit_aug.physics.shadows.screen_space_visibility`, traced at a
    working resolution whose longer side is at most ``max_side`` (shadow edges from a depth map
    are soft anyway) and upsampled bilinearly. A light that is off gets visibility 1 (it
    contributes nothing) and costs nothing: only the (image, light) pairs that are on are traced,
    all in one batch.

    Args:
        scene: the images' scene estimates.
        params: the draw (lamp position, sun direction, which lights are on, shadow strength).
        steps: ray-marching samples per ray.
        max_side: longer side of the shadow working resolution.
        geometry: :func:`shadow_geometry` of ``scene`` at ``max_side``, if already computed.
        lights: the channels wanted, in this order (e.g. :func:`lit_lights_only`'s).
        trace: ``screen_space_visibility`` or the same function under ``torch.compile`` (what
            ``PhysicsRelight(compiled=True)`` passes).
    """
    batch = scene.batch_size
    height, width = scene.size
    dtype, device = scene.depth.dtype, scene.device
    on = torch.stack([params.lamp_on, params.sun_on], dim=1)[:, list(lights)]  # (B,L)
    if not bool(on.any()):
        return torch.ones(batch, len(lights), height, width, dtype=dtype, device=device)
    if geometry is None:
        geometry = shadow_geometry(scene, max_side)
    pairs = on.nonzero()  # (P,2): image, channel, image-major
    image, light = pairs[:, 0], torch.tensor(list(lights), device=device)[pairs[:, 1]]
    points = geometry.points[image]
    to_sun = params.sun_direction[image][:, :, None, None]  # one direction per image
    lamps = int((light == 0).sum())
    if lamps == 0:  # suns only: no per-pixel directions
        to_light, reach = to_sun, geometry.extent[image]
    else:
        to_lamp = params.lamp_position[image][:, :, None, None] - points
        lamp_distance = length(to_lamp).clamp_min(1e-6)
        to_light, reach = to_lamp / lamp_distance, lamp_distance
        if lamps < len(light):
            is_lamp = (light == 0).view(-1, 1, 1, 1)
            to_light = torch.where(is_lamp, to_light, to_sun)
            reach = torch.where(is_lamp, reach, geometry.extent[image])
    traced = trace(points, geometry.depth[image], geometry.K[image], to_light, reach, steps=steps)
    # 1 - strength (1 - traced), in place and before upsampling (the blend is affine, bilinear
    # upsampling linear and exact on constants): (traced - 1) = -(1 - traced) exactly.
    strength = params.shadow_strength[image].view(-1, 1, 1, 1).to(dtype)
    traced = traced.sub_(1.0).mul_(strength).add_(1.0)
    if geometry.scaled:
        traced = F.interpolate(traced, size=(height, width), mode="bilinear",
                               align_corners=False)
    if len(pairs) == on.numel():  # every light wanted is on in every image: no 1s to fill in
        return traced.view(batch, len(lights), height, width)
    visibility = torch.ones(batch, len(lights), height, width, dtype=dtype, device=device)
    visibility[pairs[:, 0], pairs[:, 1]] = traced[:, 0]
    return visibility
