"""Known-answer tests for physlit_aug.physics.brdf.

References used as answers: closed forms (Lambert cosine law, Schlick endpoints, the GGX peak
``1 / (pi alpha^2)``, the white-furnace albedo ``1 - ln 2`` of GGX at ``alpha = 1`` seen along the
normal), fine quadrature of the GGX normalisation and of the Smith visible-normal identity
``G1(v) integral <v.h>+ D(h) dw_h = n.v`` (Heitz 2014, eq. 2), and Monte Carlo integration with
GGX importance sampling written here from the inverse CDF (Walter et al. 2007, eq. 35).
"""

from __future__ import annotations

import functools
import itertools
import math

import pytest
import torch
from torch import Tensor

from physlit_aug.physics.brdf import (
    MIN_ROUGHNESS,
    cook_torrance,
    f0_from_metallic,
    fresnel_schlick,
    ggx_distribution,
    half_vector,
    lambert,
    phong,
    smith_g1,
    smith_ggx,
    smith_ggx_correlated,
)

F64 = torch.float64
ROUGHNESSES = (0.1, 0.2, 0.35, 0.5, 0.75, 1.0)
VIEW_ANGLES_DEG = (0.0, 30.0, 60.0, 80.0)
WALL = torch.tensor([0.0, 0.0, -1.0], dtype=F64)  # camera-facing surface normal
TANGENT_X = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
TANGENT_Y = torch.tensor([0.0, 1.0, 0.0], dtype=F64)


def _unit(v: Tensor, dim: int = 1) -> Tensor:
    return v / v.norm(dim=dim, keepdim=True)


def _direction(theta: Tensor, phi: Tensor) -> Tensor:
    """Direction at polar angle theta from WALL and azimuth phi, components last."""
    return (
        torch.sin(theta)[..., None] * torch.cos(phi)[..., None] * TANGENT_X
        + torch.sin(theta)[..., None] * torch.sin(phi)[..., None] * TANGENT_Y
        + torch.cos(theta)[..., None] * WALL
    )


def _channel_first(v: Tensor) -> Tensor:
    """(N,3) -> (1,3,N,1)."""
    return v.T.reshape(1, 3, -1, 1)


# ----------------------------------------------------------------------------- Lambert


def test_lambert_at_45_degrees() -> None:
    albedo = torch.tensor([0.2, 0.5, 0.9], dtype=F64).view(1, 3, 1, 1)
    normal = WALL.view(1, 3, 1, 1)
    light = _unit(torch.tensor([1.0, 0.0, -1.0], dtype=F64), dim=0).view(1, 3, 1, 1)
    cos = (normal * light).sum(dim=1, keepdim=True)
    irradiance_normal = math.pi  # irradiance on a surface facing the light
    radiance = lambert(albedo) * irradiance_normal * cos
    torch.testing.assert_close(radiance, albedo / math.sqrt(2.0), rtol=1e-12, atol=0.0)


def test_lambert_white_furnace_by_monte_carlo() -> None:
    # integral (albedo/pi) cos dw over the hemisphere = albedo, uniform hemisphere sampling.
    gen = torch.Generator().manual_seed(0)
    n = 200_000
    cos = torch.rand(n, generator=gen, dtype=F64)  # uniform on the hemisphere: cos ~ U(0,1)
    albedo = torch.tensor(0.8, dtype=F64)
    estimate = (lambert(albedo) * cos * 2.0 * math.pi).mean()
    assert abs(float(estimate) - 0.8) < 0.01


# ----------------------------------------------------------------------------- Blinn-Phong


@pytest.mark.parametrize("shininess", [1.0, 8.0, 64.0])
def test_phong_peak_and_falloff(shininess: float) -> None:
    ks = 0.7
    assert float(phong(torch.tensor(1.0, dtype=F64), shininess, ks)) == pytest.approx(ks)
    theta = torch.linspace(0.0, math.pi / 2, 17, dtype=F64)
    expected = ks * torch.cos(theta).clamp_min(0.0) ** shininess
    torch.testing.assert_close(phong(torch.cos(theta), shininess, ks), expected)
    # half maximum at n.h = 2^(-1/shininess)
    half = torch.tensor(2.0 ** (-1.0 / shininess), dtype=F64)
    assert float(phong(half, shininess, ks)) == pytest.approx(ks / 2, rel=1e-12)


def test_phong_zero_for_back_facing_half_vector() -> None:
    n_dot_h = torch.tensor([-1.0, -0.3, 0.0], dtype=F64)
    assert torch.equal(phong(n_dot_h, 16.0, 1.0), torch.zeros(3, dtype=F64))


# ----------------------------------------------------------------------------- GGX D


@pytest.mark.parametrize("roughness", [0.1, 0.3, 0.6, 1.0])
def test_ggx_peak_closed_form(roughness: float) -> None:
    # D(n.h = 1) = 1 / (pi alpha^2) with alpha = roughness^2 (discriminates alpha = roughness)
    peak = ggx_distribution(torch.tensor(1.0, dtype=F64), roughness)
    assert float(peak) == pytest.approx(1.0 / (math.pi * roughness**4), rel=1e-12)


@pytest.mark.parametrize("roughness", ROUGHNESSES)
def test_ggx_normalisation_by_quadrature(roughness: float) -> None:
    # integral D(h) (n.h) dw_h = 2 pi integral_0^{pi/2} D(cos t) cos t sin t dt = 1
    n = 200_000
    step = (math.pi / 2) / n
    theta = (torch.arange(n, dtype=F64) + 0.5) * step
    integrand = ggx_distribution(torch.cos(theta), roughness) * torch.cos(theta) * torch.sin(theta)
    total = float(integrand.sum() * step * 2.0 * math.pi)
    assert total == pytest.approx(1.0, rel=0.01)


def test_ggx_zero_below_horizon() -> None:
    assert torch.equal(
        ggx_distribution(torch.tensor([-0.5, 0.0], dtype=F64), 0.5), torch.zeros(2, dtype=F64)
    )


# ----------------------------------------------------------------------------- Smith G


@pytest.mark.parametrize("roughness", ROUGHNESSES)
def test_smith_g1_range_and_normal_incidence(roughness: float) -> None:
    assert float(smith_g1(torch.tensor(1.0, dtype=F64), roughness)) == pytest.approx(1.0)
    cos = torch.linspace(-1.0, 1.0, 201, dtype=F64)
    g1 = smith_g1(cos, roughness)
    assert bool(((g1 >= 0.0) & (g1 <= 1.0 + 1e-12)).all())
    assert bool((g1[cos <= 0.0] == 0.0).all())
    assert bool((g1.diff() >= -1e-12).all())  # less masking toward the normal
    assert float(g1[cos > 0].min()) < 1.0 - 1e-3  # really masks near grazing


def test_smith_g1_closed_form_at_alpha_one() -> None:
    # alpha = 1: G1 = 2c / (c + 1)
    cos = torch.tensor([0.1, 0.5, 0.9], dtype=F64)
    torch.testing.assert_close(smith_g1(cos, 1.0), 2 * cos / (cos + 1))


@pytest.mark.parametrize("roughness", [0.1, 0.35, 0.75, 1.0])
@pytest.mark.parametrize("view_deg", VIEW_ANGLES_DEG)
def test_smith_g1_visible_normal_identity(roughness: float, view_deg: float) -> None:
    # G1(v) integral <v.h>+ D(h) dw_h = n.v: D and G1 must share the same alpha and the same
    # microsurface (Heitz 2014, eq. 2). 2D midpoint quadrature in (theta_h, phi_h).
    n_theta, n_phi = 20_000, 128
    d_theta = (math.pi / 2) / n_theta
    theta = (torch.arange(n_theta, dtype=F64) + 0.5) * d_theta
    phi = (torch.arange(n_phi, dtype=F64) + 0.5) * (2 * math.pi / n_phi)
    view = math.radians(view_deg)
    v_dot_h = (
        math.sin(view) * torch.sin(theta)[:, None] * torch.cos(phi)[None, :]
        + math.cos(view) * torch.cos(theta)[:, None]
    )
    projected = v_dot_h.clamp_min(0.0).mean(dim=1) * 2 * math.pi  # integral over phi
    integral = (
        ggx_distribution(torch.cos(theta), roughness) * projected * torch.sin(theta)
    ).sum() * d_theta
    n_dot_v = torch.tensor(math.cos(view), dtype=F64)
    lhs = float(smith_g1(n_dot_v, roughness) * integral)
    assert lhs == pytest.approx(math.cos(view), rel=0.01)


def test_smith_forms_agree_at_normal_view_and_order() -> None:
    cos = torch.linspace(0.05, 1.0, 20, dtype=F64)
    one = torch.ones_like(cos)
    for roughness in ROUGHNESSES:
        separable = smith_ggx(cos, one, roughness)
        correlated = smith_ggx_correlated(cos, one, roughness)
        torch.testing.assert_close(separable, correlated)  # equal when one direction is n
        grid_l, grid_v = torch.meshgrid(cos, cos, indexing="ij")
        separable = smith_ggx(grid_l, grid_v, roughness)
        correlated = smith_ggx_correlated(grid_l, grid_v, roughness)
        assert bool((correlated >= separable - 1e-12).all())
        assert bool((correlated <= 1.0 + 1e-12).all())


# ----------------------------------------------------------------------------- Fresnel


def test_fresnel_schlick_endpoints() -> None:
    f0 = torch.tensor([0.04, 0.5, 0.95], dtype=F64)
    torch.testing.assert_close(fresnel_schlick(torch.ones(3, dtype=F64), f0), f0)
    ones = torch.ones(3, dtype=F64)
    torch.testing.assert_close(fresnel_schlick(0 * ones, f0), ones)
    # cos = 0.5: f0 + (1 - f0) / 32
    torch.testing.assert_close(fresnel_schlick(0.5 * ones, f0), f0 + (1 - f0) / 32)


def test_f0_from_metallic_endpoints() -> None:
    albedo = torch.tensor([0.9, 0.6, 0.2], dtype=F64).view(1, 3, 1, 1)
    dielectric = f0_from_metallic(albedo, torch.zeros(1, 1, 1, 1, dtype=F64))
    torch.testing.assert_close(dielectric, torch.full((1, 3, 1, 1), 0.04, dtype=F64))
    torch.testing.assert_close(f0_from_metallic(albedo, torch.ones(1, 1, 1, 1, dtype=F64)), albedo)
    half = f0_from_metallic(albedo, 0.5, f0_dielectric=0.02)
    torch.testing.assert_close(half, (albedo + 0.02) / 2)


# ----------------------------------------------------------------------------- Cook-Torrance


def _ggx_sample(alpha: Tensor, view: Tensor, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Importance-sample light directions for GGX: returns l (C,N,3) and pdf(l) (C,N).

    h from the inverse CDF of D(h)(n.h) (Walter 2007, eq. 35), l = reflect(v, h),
    pdf(l) = D(h) (n.h) / (4 |v.h|), with D written here in closed form.
    """
    u1 = torch.rand(alpha.shape[0], n, generator=gen, dtype=F64)
    u2 = torch.rand(alpha.shape[0], n, generator=gen, dtype=F64)
    a2 = alpha[:, None] ** 2
    cos_h = torch.sqrt((1 - u1) / (1 + (a2 - 1) * u1))
    h = _direction(torch.acos(cos_h), 2 * math.pi * u2)
    v_dot_h = (h * view[:, None, :]).sum(-1)
    light = 2 * v_dot_h[..., None] * h - view[:, None, :]
    d = a2 / (math.pi * (cos_h**2 * (a2 - 1) + 1) ** 2)
    pdf = d * cos_h / (4 * v_dot_h.abs().clamp_min(1e-300))
    return light, pdf


@functools.cache
def _directional_albedo(
    height_correlated: bool,
) -> tuple[Tensor, Tensor, list[tuple[float, float]]]:
    """Monte Carlo ``E(v) = integral f(l, v) (n.l) dw_l`` with f0 = 1.

    Returns the estimates and their standard errors, (C,), and the (roughness, view_deg) configs.
    """
    gen = torch.Generator().manual_seed(1234)
    configs = [(r, a) for r in ROUGHNESSES for a in VIEW_ANGLES_DEG]
    roughness = torch.tensor([c[0] for c in configs], dtype=F64)
    view_theta = torch.tensor([math.radians(c[1]) for c in configs], dtype=F64)
    view = _direction(view_theta, torch.zeros_like(view_theta))  # (C,3)
    n = 1 << 16
    light, pdf = _ggx_sample(roughness**2, view, n, gen)
    c = len(configs)
    f = cook_torrance(
        WALL.view(1, 3, 1, 1),
        light.permute(0, 2, 1).reshape(c, 3, n, 1),
        view.view(c, 3, 1, 1),
        roughness.view(c, 1, 1, 1),
        torch.ones(c, 3, 1, 1, dtype=F64),
        height_correlated=height_correlated,
    )[:, 0, :, 0]
    n_dot_l = (light * WALL).sum(-1)
    weight = torch.where(pdf > 0, f * n_dot_l.clamp_min(0) / pdf.clamp_min(1e-300), 0.0)
    return weight.mean(1), weight.std(1) / math.sqrt(n), configs


@pytest.mark.parametrize("height_correlated", [False, True])
def test_cook_torrance_white_furnace(height_correlated: bool) -> None:
    albedo, stderr, configs = _directional_albedo(height_correlated)
    # single scattering never gains energy
    assert bool((albedo <= 1.0 + 4 * stderr + 1e-3).all()), albedo
    table = {cfg: (float(a), float(s)) for cfg, a, s in zip(configs, albedo, stderr, strict=True)}
    # a smooth surface seen away from grazing reflects almost everything
    for view_deg in (0.0, 30.0, 60.0):
        assert table[(0.1, view_deg)][0] > 0.97
    # alpha = 1 seen along the normal: D = 1/pi and G = 2 mu / (1 + mu) for both Smith forms, so
    # E = (1 / 4 pi) integral 2 mu / (1 + mu) dw = 1 - ln 2
    mean, err = table[(1.0, 0.0)]
    assert abs(mean - (1.0 - math.log(2.0))) < 4 * err + 2e-3
    # energy loss grows with roughness at normal view
    normal_view = [table[(r, 0.0)][0] for r in ROUGHNESSES]
    assert all(a > b for a, b in itertools.pairwise(normal_view))


def test_cook_torrance_height_correlated_keeps_more_energy() -> None:
    separable, _, configs = _directional_albedo(False)
    correlated, _, _ = _directional_albedo(True)
    # same samples, and G_correlated >= G_separable pointwise
    assert bool((correlated >= separable - 1e-12).all())
    # rough and grazing: the two forms differ clearly (measured 0.519 vs 0.663 with these samples;
    # the paired difference has a noise far below the margin)
    idx = configs.index((1.0, 80.0))
    assert float(correlated[idx] - separable[idx]) > 0.05


def _random_hemisphere(n: int, gen: torch.Generator, normal: Tensor) -> Tensor:
    v = torch.randn(n, 3, generator=gen, dtype=F64)
    v = v / v.norm(dim=1, keepdim=True)
    return torch.where((v * normal).sum(1, keepdim=True) < 0, -v, v)


def test_cook_torrance_reciprocity() -> None:
    gen = torch.Generator().manual_seed(7)
    n = 512
    normals = _unit(WALL + 0.3 * torch.randn(n, 3, generator=gen, dtype=F64), dim=1)
    light = _unit(torch.randn(n, 3, generator=gen, dtype=F64), dim=1)
    view = _unit(torch.randn(n, 3, generator=gen, dtype=F64), dim=1)
    roughness = torch.rand(1, 1, n, 1, generator=gen, dtype=F64)
    f0 = torch.rand(1, 3, n, 1, generator=gen, dtype=F64)
    for correlated in (False, True):
        forward = cook_torrance(
            _channel_first(normals),
            _channel_first(light),
            _channel_first(view),
            roughness,
            f0,
            height_correlated=correlated,
        )
        backward = cook_torrance(
            _channel_first(normals),
            _channel_first(view),
            _channel_first(light),
            roughness,
            f0,
            height_correlated=correlated,
        )
        torch.testing.assert_close(forward, backward, rtol=1e-10, atol=0.0)
        assert float((forward > 0).double().mean()) > 0.15  # not trivially zero


def test_cook_torrance_zero_when_back_facing() -> None:
    gen = torch.Generator().manual_seed(3)
    n = 256
    front = _random_hemisphere(n, gen, WALL)
    back = -_random_hemisphere(n, gen, WALL)
    normals = WALL.view(1, 3, 1, 1)
    roughness = torch.full((1, 1, 1, 1), 0.5, dtype=F64)
    f0 = torch.ones(1, 3, 1, 1, dtype=F64)
    for light, view in ((back, front), (front, back), (back, back)):
        f = cook_torrance(normals, _channel_first(light), _channel_first(view), roughness, f0)
        assert torch.equal(f, torch.zeros_like(f))
    f = cook_torrance(normals, _channel_first(front), _channel_first(front), roughness, f0)
    assert bool((f > 0).all())


def test_cook_torrance_normal_incidence_closed_form() -> None:
    # l = v = n: D = 1/(pi alpha^2), G = 1, F = f0 -> f = f0 / (4 pi alpha^2)
    normals = WALL.view(1, 3, 1, 1)
    f0 = torch.tensor([0.04, 0.5, 1.0], dtype=F64).view(1, 3, 1, 1)
    for r in (0.2, 0.5, 1.0):
        roughness = torch.full((1, 1, 1, 1), r, dtype=F64)
        f = cook_torrance(normals, normals, normals, roughness, f0)
        torch.testing.assert_close(f, f0 / (4 * math.pi * r**4))
    # roughness below MIN_ROUGHNESS is clamped
    f = cook_torrance(normals, normals, normals, torch.zeros(1, 1, 1, 1, dtype=F64), f0)
    torch.testing.assert_close(f, f0 / (4 * math.pi * MIN_ROUGHNESS**4))


def test_half_vector_is_unit_bisector() -> None:
    light = _unit(torch.tensor([[1.0, 0.0, -1.0]], dtype=F64))
    view = WALL.view(1, 3)
    h = half_vector(light, view)
    torch.testing.assert_close(h.norm(dim=1), torch.ones(1, dtype=F64))
    torch.testing.assert_close((h * light).sum(1), (h * view).sum(1))
    torch.testing.assert_close((h * view).sum(1), torch.tensor([math.cos(math.pi / 8)], dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_preserved(dtype: torch.dtype) -> None:
    normals = WALL.to(dtype).view(1, 3, 1, 1).expand(1, 3, 2, 2)
    light = _unit(torch.tensor([0.3, -0.2, -1.0], dtype=dtype), dim=0).view(1, 3, 1, 1)
    f = cook_torrance(
        normals,
        light,
        normals,
        torch.full((1, 1, 2, 2), 0.4, dtype=dtype),
        torch.full((1, 3, 2, 2), 0.04, dtype=dtype),
    )
    assert f.dtype == dtype and f.shape == (1, 3, 2, 2)
    assert bool(torch.isfinite(f).all())
    assert ggx_distribution(torch.tensor(0.5, dtype=dtype), 0.5).dtype == dtype
    assert smith_g1(torch.tensor(0.5, dtype=dtype), 0.5).dtype == dtype


# ----------------------------------------------------------------------------- gradients


def test_gradcheck_ggx_distribution() -> None:
    gen = torch.Generator().manual_seed(11)
    n_dot_h = (0.2 + 0.7 * torch.rand(6, generator=gen, dtype=F64)).requires_grad_()
    roughness = (0.3 + 0.6 * torch.rand(6, generator=gen, dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(ggx_distribution, (n_dot_h, roughness))


@pytest.mark.parametrize("height_correlated", [False, True])
def test_gradcheck_cook_torrance(height_correlated: bool) -> None:
    gen = torch.Generator().manual_seed(5)
    shape = (1, 3, 2, 2)
    normals = _unit(WALL.view(1, 3, 1, 1) + 0.2 * torch.randn(shape, generator=gen, dtype=F64))
    light = _unit(normals + 0.4 * torch.randn(shape, generator=gen, dtype=F64))
    view = _unit(normals + 0.4 * torch.randn(shape, generator=gen, dtype=F64))
    assert bool(((normals * light).sum(1) > 0.2).all() and ((normals * view).sum(1) > 0.2).all())
    roughness = 0.3 + 0.6 * torch.rand(1, 1, 2, 2, generator=gen, dtype=F64)
    f0 = 0.1 + 0.8 * torch.rand(shape, generator=gen, dtype=F64)
    inputs = tuple(t.clone().requires_grad_() for t in (normals, light, view, roughness, f0))

    def fn(n: Tensor, l_: Tensor, v: Tensor, r: Tensor, f: Tensor) -> Tensor:
        return cook_torrance(n, l_, v, r, f, height_correlated=height_correlated)

    assert torch.autograd.gradcheck(fn, inputs)
