"""What a relighting draw is: :class:`RelightParams` (per sample, in physical units) and the
constants of the prior.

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

import functools
import math
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from physlit_aug import checks
from physlit_aug.physics.cached import zonal_factors
from physlit_aug.physics.color import kelvin_to_rgb, luminance
from physlit_aug.physics.sh import sh_basis

NEUTRAL_KELVIN = 6504.0
NEUTRAL_MIRED = 1e6 / NEUTRAL_KELVIN
MIN_MIRED = 2.0
"""The bluest light a draw gives: 500,000 K, the blue end of the Planckian locus (whose tint
barely changes past it). A shift below ``MIN_MIRED - NEUTRAL_MIRED`` would be a negative
temperature, which no black body has."""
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


def _sphere_directions(count: int = 128) -> Tensor:
    """A Fibonacci lattice of ``count`` unit directions covering the sphere evenly."""
    i = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt(1.0 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


_SPHERE = _sphere_directions()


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
