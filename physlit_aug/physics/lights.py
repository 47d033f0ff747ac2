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

from dataclasses import dataclass

import torch
from torch import Tensor

from physlit_aug import checks

SH_COEFFICIENTS = 9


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
