"""The lighting model: an SH environment plus optional point and directional lights.

Everything lives in the OpenCV camera frame (x right, y down, z forward). Units are relative
radiometric units in linear RGB, chosen so that a white Lambertian surface facing a light that
delivers irradiance ``E = pi`` reflects radiance 1 (an sRGB value of 1):

* ``Lighting.sh``: incident radiance ``L(w)`` projected on the real order-2 SH basis, ``(B,9,3)``.
  Irradiance is ``E(n) = sum_l A_l sum_m L_lm Y_lm(n)`` (Ramamoorthi & Hanrahan 2001).
* ``PointLights.intensity``: radiant intensity, ``(B,N,3)``. A surface at distance ``r`` whose
  normal makes angle ``theta`` with the light direction receives ``E = I cos(theta) / r^2``.
  Positions are in the same (metric) units as depth.
* ``DirectionalLights.irradiance``: irradiance on a surface facing the light, ``(B,M,3)``;
  ``direction`` is a unit vector pointing from the surface toward the light.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import torch
from torch import Tensor

from physlit_aug import checks
from physlit_aug.physics.sh import SH_COEFFICIENTS, sh_project_directional

_T = TypeVar("_T")


def _unchecked(cls: type[_T], values: dict[str, Any]) -> _T:
    """An instance of the frozen dataclass ``cls`` built without ``__post_init__``: every field
    from ``values`` or its default."""
    instance = object.__new__(cls)
    for item in fields(cls):  # type: ignore[arg-type]
        object.__setattr__(instance, item.name, values.get(item.name, item.default))
    return instance


def _check_light_pair(kind: str, where_name: str, where: Tensor, power_name: str, power: Tensor,
                      unit: bool) -> None:
    for name, value in ((where_name, where), (power_name, power)):
        checks.check_tensor(f"{kind}.{name}", value)
        checks.check_floating(f"{kind}.{name}", value)
        checks.check_shape(f"{kind}.{name}", value, ("B", "N", 3))
        checks.check_finite(f"{kind}.{name}", value)
    if where.shape[:2] != power.shape[:2]:
        raise ValueError(
            f"{kind}.{where_name} {tuple(where.shape)} and {kind}.{power_name} "
            f"{tuple(power.shape)} must agree on (B, N)"
        )
    checks.check_range(f"{kind}.{power_name}", power, 0.0, None)
    if unit:
        checks.check_unit_vectors(f"{kind}.{where_name}", where, dim=-1)


@dataclass(frozen=True)
class PointLights:
    """Isotropic point lights in the camera frame.

    Args:
        position: ``(B,N,3)`` light positions in the camera frame (units of depth).
        intensity: ``(B,N,3)`` non-negative radiant intensity in linear RGB.
    """

    position: Tensor
    intensity: Tensor

    def __post_init__(self) -> None:
        _check_light_pair("PointLights", "position", self.position, "intensity", self.intensity,
                          unit=False)

    @classmethod
    def trusted(cls, position: Tensor, intensity: Tensor) -> PointLights:
        """Build without the checks, for values the library derived from checked ones
        (see :meth:`Lighting.trusted`)."""
        return _unchecked(cls, {"position": position, "intensity": intensity})

    @property
    def count(self) -> int:
        return int(self.position.shape[1])


@dataclass(frozen=True)
class DirectionalLights:
    """Distant lights (sun, window) in the camera frame.

    Args:
        direction: ``(B,M,3)`` unit vectors from the surface toward each light.
        irradiance: ``(B,M,3)`` non-negative irradiance on a surface facing the light.
    """

    direction: Tensor
    irradiance: Tensor

    def __post_init__(self) -> None:
        _check_light_pair("DirectionalLights", "direction", self.direction, "irradiance",
                          self.irradiance, unit=True)

    @classmethod
    def trusted(cls, direction: Tensor, irradiance: Tensor) -> DirectionalLights:
        """Build without the checks (see :meth:`Lighting.trusted`)."""
        return _unchecked(cls, {"direction": direction, "irradiance": irradiance})

    @property
    def count(self) -> int:
        return int(self.direction.shape[1])


@dataclass(frozen=True)
class Lighting:
    """A batch of lighting conditions: SH environment plus optional discrete lights.

    Args:
        sh: ``(B,9,3)`` SH coefficients of incident radiance (DESIGN ordering, linear RGB).
        point_lights: optional :class:`PointLights` with the same batch size.
        directional_lights: optional :class:`DirectionalLights` with the same batch size.

    Example:
        >>> light = Lighting(sh=torch.zeros(2, 9, 3))
        >>> light.batch_size
        2
    """

    sh: Tensor
    point_lights: PointLights | None = None
    directional_lights: DirectionalLights | None = None

    def __post_init__(self) -> None:
        checks.check_tensor("Lighting.sh", self.sh)
        checks.check_floating("Lighting.sh", self.sh)
        checks.check_shape("Lighting.sh", self.sh, ("B", SH_COEFFICIENTS, 3))
        checks.check_finite("Lighting.sh", self.sh)
        batch = self.batch_size
        if self.point_lights is not None:
            if not isinstance(self.point_lights, PointLights):
                raise TypeError("Lighting.point_lights must be PointLights or None, got "
                                f"{type(self.point_lights).__name__}")
            if self.point_lights.position.shape[0] != batch:
                raise ValueError(f"Lighting.point_lights has batch size "
                                 f"{self.point_lights.position.shape[0]}, Lighting.sh has {batch}")
        if self.directional_lights is not None:
            if not isinstance(self.directional_lights, DirectionalLights):
                raise TypeError("Lighting.directional_lights must be DirectionalLights or None, "
                                f"got {type(self.directional_lights).__name__}")
            if self.directional_lights.direction.shape[0] != batch:
                raise ValueError(f"Lighting.directional_lights has batch size "
                                 f"{self.directional_lights.direction.shape[0]}, "
                                 f"Lighting.sh has {batch}")

    @classmethod
    def trusted(cls, sh: Tensor, point_lights: PointLights | None = None,
                directional_lights: DirectionalLights | None = None) -> Lighting:
        """Build without the checks, for lightings the library derives from checked values
        (each check is a pass over the tensor and a device sync, together more than the maths
        of a relight's per-draw stage): the caller guarantees shapes, finiteness, non-negative
        light powers and unit directions."""
        return _unchecked(cls, {"sh": sh, "point_lights": point_lights,
                                "directional_lights": directional_lights})

    @property
    def batch_size(self) -> int:
        return int(self.sh.shape[0])

    @property
    def num_point_lights(self) -> int:
        return 0 if self.point_lights is None else self.point_lights.count

    @property
    def num_directional_lights(self) -> int:
        return 0 if self.directional_lights is None else self.directional_lights.count

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> Lighting:
        """Return a copy with every tensor moved to ``device``/``dtype``."""
        points = self.point_lights
        suns = self.directional_lights
        return Lighting(
            sh=self.sh.to(device=device, dtype=dtype),
            point_lights=None if points is None else PointLights(
                position=points.position.to(device=device, dtype=dtype),
                intensity=points.intensity.to(device=device, dtype=dtype)),
            directional_lights=None if suns is None else DirectionalLights(
                direction=suns.direction.to(device=device, dtype=dtype),
                irradiance=suns.irradiance.to(device=device, dtype=dtype)),
        )


def lighting_as_sh(lighting: Lighting, point: Tensor) -> Tensor:
    """The whole lighting seen from one point as SH radiance: the environment plus every light
    projected as a distant (delta) light, :func:`~physlit_aug.physics.sh.sh_project_directional`.

    A point light at ``p`` delivers ``I / |p - x|^2`` from direction ``(p - x) / |p - x|`` at
    ``x = point``; a directional light delivers its irradiance from its direction. Order-2 SH
    blur each light to a smooth lobe (the band limit of ``sh_project_directional``), so this is
    a summary of where light comes from, not a shading model.

    Args:
        lighting: a :class:`Lighting` of batch ``B``.
        point: ``(B,3)`` camera-frame points (e.g. the centre of each scene).

    Returns:
        ``(B,9,3)`` SH radiance coefficients.

    Example:
        >>> lamp = PointLights(position=torch.tensor([[[0.0, 0.0, 1.0]]]),
        ...                    intensity=torch.ones(1, 1, 3))
        >>> light = Lighting(sh=torch.zeros(1, 9, 3), point_lights=lamp)
        >>> round(lighting_as_sh(light, torch.tensor([[0.0, 0.0, 3.0]]))[0, 0, 0].item(), 6)
        0.070524
    """
    batch = lighting.batch_size
    point = checks.check_tensor("point", point)
    checks.check_floating("point", point)
    checks.check_shape("point", point, (batch, 3))
    checks.check_finite("point", point)
    sh = lighting.sh
    points = lighting.point_lights
    if points is not None and points.count:
        offset = points.position - point.to(points.position)[:, None, :]
        distance2 = (offset * offset).sum(-1, keepdim=True).clamp_min(1e-12)
        direction = offset * distance2.rsqrt()
        sh = sh + sh_project_directional(direction, points.intensity / distance2).sum(1)
    suns = lighting.directional_lights
    if suns is not None and suns.count:
        sh = sh + sh_project_directional(suns.direction, suns.irradiance).sum(1)
    return sh


def match_lighting(lighting: object, batch: int, device: torch.device,
                   dtype: torch.dtype) -> Lighting:
    """Check ``lighting`` and expand a batch-1 lighting to ``batch`` (explicitly, not silently)."""
    if not isinstance(lighting, Lighting):
        raise TypeError(f"lighting must be a physlit_aug.Lighting, got {type(lighting).__name__}")
    lighting = lighting.to(device=device, dtype=dtype)
    if lighting.batch_size == batch:
        return lighting
    if lighting.batch_size != 1:
        raise ValueError(
            f"lighting has batch size {lighting.batch_size}; expected {batch} or 1 (shared)"
        )
    points = lighting.point_lights
    suns = lighting.directional_lights
    return Lighting(
        sh=lighting.sh.expand(batch, -1, -1),
        point_lights=None if points is None else PointLights(
            points.position.expand(batch, -1, -1), points.intensity.expand(batch, -1, -1)),
        directional_lights=None if suns is None else DirectionalLights(
            suns.direction.expand(batch, -1, -1), suns.irradiance.expand(batch, -1, -1)),
    )


LAMP_SLOTS = 1
SUN_SLOTS = 1
"""Point and directional lights a compiled shading graph is built for: a lighting with fewer is
padded with lights that are off (zero power), so the presence of a lamp or a sun never changes
the graph (what :func:`~physlit_aug.lighting.relit_lighting` returns always has one of each)."""

OFF_LAMP_POSITION = (0.0, 0.0, -1.0)
"""Where a padding lamp sits: behind the camera, so its distance to every visible point
(``z > 0``) is at least 1 and its zero power stays an exact zero."""


def with_light_slots(lighting: Lighting, visibility: Tensor | None, channels: Sequence[int],
                     pixels: int, lamps: int = LAMP_SLOTS, suns: int = SUN_SLOTS
                     ) -> tuple[Lighting, Tensor]:
    """``lighting`` with at least ``lamps`` point lights and ``suns`` directional lights (the
    missing ones off), and the visibility of all its lights as one flat tensor.

    Args:
        lighting: a :class:`Lighting` of batch ``B``.
        visibility: ``(B, len(channels), H, W)`` visibility of the lights ``channels`` (indices
            into ``lighting``'s lights, point lights first), or None.
        channels: which lights ``visibility`` holds (the others are fully visible).
        pixels: ``H*W``.
        lamps, suns: slots to fill.

    Returns:
        The padded lighting (the caller's lights first in each kind) and its visibility
        ``(B, N+M, H*W)``, 1 where not given.
    """
    sh = lighting.sh
    batch, dtype, device = sh.shape[0], sh.dtype, sh.device
    points, suns_now = lighting.point_lights, lighting.directional_lights
    have_lamps = 0 if points is None else points.count
    have_suns = 0 if suns_now is None else suns_now.count
    if have_lamps < lamps:
        pad = lamps - have_lamps
        position = torch.tensor(OFF_LAMP_POSITION, dtype=dtype, device=device).expand(
            batch, pad, 3)
        zeros = torch.zeros(batch, pad, 3, dtype=dtype, device=device)
        points = PointLights.trusted(
            position=position if points is None else torch.cat([points.position, position], 1),
            intensity=zeros if points is None else torch.cat([points.intensity, zeros], 1))
    if have_suns < suns:
        pad = suns - have_suns
        direction = torch.tensor((0.0, 0.0, -1.0), dtype=dtype, device=device).expand(
            batch, pad, 3)
        zeros = torch.zeros(batch, pad, 3, dtype=dtype, device=device)
        suns_now = DirectionalLights.trusted(
            direction=direction if suns_now is None
            else torch.cat([suns_now.direction, direction], 1),
            irradiance=zeros if suns_now is None
            else torch.cat([suns_now.irradiance, zeros], 1))
    # Lights the caller had keep their indices: its lamps come first, then the padding lamps,
    # whose visibility channels are shifted in past the caller's lamps.
    total_lamps, total_suns = max(lamps, have_lamps), max(suns, have_suns)
    remap = [index if index < have_lamps else index - have_lamps + total_lamps
             for index in channels]
    flat = torch.ones(batch, total_lamps + total_suns, pixels, dtype=dtype, device=device)
    if visibility is not None and remap:
        flat[:, remap] = visibility.flatten(2).to(dtype)
    return Lighting.trusted(sh, points, suns_now), flat
