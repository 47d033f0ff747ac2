"""Known answers for physlit_aug.physics.lights.lighting_as_sh.

The reference is the closed form of the order-2 clamped cosine, typed here: a distant light of
irradiance ``E`` from direction ``u`` has band-limited irradiance ``E (1/4 + t/2 + 5/32 (3 t^2 -
1))`` on a normal ``n`` with ``t = n.u`` (Ramamoorthi & Hanrahan 2001, ``A_0 = pi``, ``A_1 =
2 pi / 3``, ``A_2 = pi / 4`` times the delta light's coefficients); a point light of intensity
``I`` at distance ``d`` delivers ``E = I / d^2``.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights, lighting_as_sh
from physlit_aug.physics.sh import sh_irradiance

F64 = torch.float64


def clamped_cosine(t: torch.Tensor) -> torch.Tensor:
    return 0.25 + 0.5 * t + 5.0 / 32.0 * (3.0 * t * t - 1.0)


def test_point_light_is_a_distant_light_of_inverse_square_irradiance() -> None:
    gen = torch.Generator().manual_seed(0)
    centre = torch.randn(4, 3, generator=gen, dtype=F64)
    offset = torch.randn(4, 3, generator=gen, dtype=F64)
    intensity = torch.rand(4, 1, 3, generator=gen, dtype=F64) + 0.5
    lamp = PointLights(position=(centre + offset)[:, None], intensity=intensity)
    sh = lighting_as_sh(Lighting(sh=torch.zeros(4, 9, 3, dtype=F64), point_lights=lamp), centre)
    normals = F.normalize(torch.randn(4, 3, 5, 7, generator=gen, dtype=F64), dim=1)
    u = F.normalize(offset, dim=1)
    t = (normals * u[:, :, None, None]).sum(1, keepdim=True)
    expected = (intensity[:, 0] / offset.square().sum(1, keepdim=True))[:, :, None, None] * (
        clamped_cosine(t))
    torch.testing.assert_close(sh_irradiance(normals, sh), expected, rtol=1e-12, atol=1e-12)


def test_environment_and_lights_add() -> None:
    gen = torch.Generator().manual_seed(1)
    env = torch.randn(2, 9, 3, generator=gen, dtype=F64)
    sun_dir = F.normalize(torch.randn(2, 2, 3, generator=gen, dtype=F64), dim=-1)
    sun_e = torch.rand(2, 2, 3, generator=gen, dtype=F64)
    light = Lighting(sh=env, directional_lights=DirectionalLights(sun_dir, sun_e),
                     point_lights=PointLights(torch.zeros(2, 0, 3, dtype=F64),
                                              torch.zeros(2, 0, 3, dtype=F64)))
    normals = F.normalize(torch.randn(2, 3, 4, 4, generator=gen, dtype=F64), dim=1)
    got = sh_irradiance(normals, lighting_as_sh(light, torch.zeros(2, 3, dtype=F64)))
    expected = sh_irradiance(normals, env)
    for m in range(2):
        t = (normals * sun_dir[:, m, :, None, None]).sum(1, keepdim=True)
        expected = expected + sun_e[:, m, :, None, None] * clamped_cosine(t)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def test_bad_point_is_refused() -> None:
    light = Lighting(sh=torch.zeros(2, 9, 3))
    with pytest.raises(ValueError, match="point"):
        lighting_as_sh(light, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="point"):
        lighting_as_sh(light, torch.full((2, 3), float("nan")))
