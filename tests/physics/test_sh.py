"""Known-answer tests for physlit_aug.physics.sh.

References are independent of the module: Sloan's literal 6-digit constants typed here, Gauss-
Legendre quadrature and Monte Carlo integration over the sphere, closed forms of the order-2
clamped cosine and of cone integrals, and rotations built from random quaternions.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from torch import Tensor

from physlit_aug.physics.sh import (
    SH_ZONAL_A,
    sh_basis,
    sh_fit,
    sh_fit_regulariser,
    sh_irradiance,
    sh_project_directional,
    sh_project_disk,
    sh_project_equirect,
    sh_rotate,
    sh_rotation_matrix,
)

F64 = torch.float64
BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)
ZONAL_A = torch.tensor([math.pi, 2 * math.pi / 3, math.pi / 4], dtype=F64)[list(BAND)]


def literal_sloan_basis(d: Tensor) -> Tensor:
    """DESIGN.md / Sloan 2008 basis with the literal published constants."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return torch.stack(
        [
            torch.full_like(x, 0.282095),
            0.488603 * y,
            0.488603 * z,
            0.488603 * x,
            1.092548 * x * y,
            1.092548 * y * z,
            0.315392 * (3 * z * z - 1),
            1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        dim=-1,
    )


def literal_irradiance(normals: Tensor, sh: Tensor) -> Tensor:
    """``sum_k A_k L_k Y_k(n)`` with literal constants; normals ``(N,3)``, sh ``(9,C)`` -> (N,C)."""
    return literal_sloan_basis(normals) @ (ZONAL_A.to(sh.dtype)[:, None] * sh)


def unit_vectors(n: int, generator: torch.Generator, dtype: torch.dtype = F64) -> Tensor:
    v = torch.randn(n, 3, generator=generator, dtype=dtype)
    return v / v.norm(dim=-1, keepdim=True)


def random_rotations(n: int, generator: torch.Generator, dtype: torch.dtype = F64) -> Tensor:
    """Rotation matrices of random unit quaternions (w, x, y, z)."""
    q = torch.randn(n, 4, generator=generator, dtype=F64)
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2).to(dtype)


def sphere_quadrature(n_theta: int = 12, n_phi: int = 24) -> tuple[Tensor, Tensor]:
    """Gauss-Legendre in cos(theta) x uniform phi: exact for polynomials of degree < 2 n_theta."""
    nodes, weights = np.polynomial.legendre.leggauss(n_theta)
    cos_t = torch.tensor(nodes, dtype=F64)[:, None]
    w_t = torch.tensor(weights, dtype=F64)[:, None]
    phi = (torch.arange(n_phi, dtype=F64) + 0.5) * (2 * math.pi / n_phi)
    sin_t = torch.sqrt(1 - cos_t**2)
    dirs = torch.stack(
        [sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t.expand(-1, n_phi)], dim=-1
    )
    dw = (w_t * (2 * math.pi / n_phi)).expand(-1, n_phi)
    return dirs.reshape(-1, 3), dw.reshape(-1)


def local_frame(n: Tensor) -> Tensor:
    """``(N,3,3)`` orthonormal frames whose third column is ``n``."""
    helper = torch.where(
        n[:, :1].abs() < 0.9,
        torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype),
        torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype),
    )
    t = torch.linalg.cross(helper, n)
    t = t / t.norm(dim=-1, keepdim=True)
    b = torch.linalg.cross(n, t)
    return torch.stack([t, b, n], dim=-1)


def as_image(vectors: Tensor) -> Tensor:
    """``(N,3)`` -> ``(1,3,1,N)``."""
    return vectors.T[None, :, None, :]


def random_band_limited_sh(generator: torch.Generator, channels: int = 3,
                           dc: float = 3.0) -> Tensor:
    sh = torch.rand(9, channels, generator=generator, dtype=F64) - 0.5
    sh[0] += dc
    return sh


# ----------------------------------------------------------------------------- basis


def test_basis_matches_literal_sloan_constants() -> None:
    gen = torch.Generator().manual_seed(0)
    dirs = torch.cat([torch.eye(3, dtype=F64), -torch.eye(3, dtype=F64), unit_vectors(20, gen)])
    assert torch.allclose(sh_basis(dirs), literal_sloan_basis(dirs), rtol=2e-6, atol=1e-6)


def test_basis_known_values_on_axes() -> None:
    s = 1 / math.sqrt(3)
    values = sh_basis(torch.tensor([[0.0, 0.0, 1.0], [s, s, s]], dtype=F64))
    # +z: Y00, Y10 and Y20 = 0.315392 * 2 only
    expected_z = torch.tensor([0.282095, 0, 0.488603, 0, 0, 0, 0.630784, 0, 0], dtype=F64)
    assert torch.allclose(values[0], expected_z, atol=1e-6)
    # diagonal: Y2m for xy, yz, xz all 1.092548 / 3, Y20 = 0 and Y22 = 0
    assert torch.allclose(values[1, [4, 5, 7]], torch.full((3,), 1.092548 / 3, dtype=F64),
                          atol=1e-6)
    assert abs(float(values[1, 6])) < 1e-12 and abs(float(values[1, 8])) < 1e-12


def test_basis_is_orthonormal_by_quadrature() -> None:
    dirs, dw = sphere_quadrature()
    y = literal_sloan_basis(dirs)
    # the implementation's basis, integrated exactly: the Gram matrix is the identity
    ours = sh_basis(dirs)
    gram = (ours * dw[:, None]).T @ ours
    assert torch.allclose(gram, torch.eye(9, dtype=F64), atol=1e-10)
    # and the literal constants are orthonormal to their rounding (guards the reference itself)
    assert torch.allclose((y * dw[:, None]).T @ y, torch.eye(9, dtype=F64), atol=1e-5)


def test_basis_is_orthonormal_by_monte_carlo() -> None:
    gen = torch.Generator().manual_seed(1)
    dirs = unit_vectors(400_000, gen)
    y = sh_basis(dirs)
    gram = 4 * math.pi * (y.T @ y) / dirs.shape[0]
    assert torch.allclose(gram, torch.eye(9, dtype=F64), atol=1e-2)


def test_basis_keeps_dtype_and_shape() -> None:
    d = torch.zeros(2, 4, 5, 3, dtype=torch.float32)
    d[..., 2] = 1
    out = sh_basis(d)
    assert out.shape == (2, 4, 5, 9) and out.dtype == torch.float32


# ----------------------------------------------------------------------------- irradiance


def test_irradiance_of_random_environment_against_monte_carlo() -> None:
    gen = torch.Generator().manual_seed(2)
    sh = random_band_limited_sh(gen)
    normals = unit_vectors(12, gen)
    samples = unit_vectors(2**19, gen)
    radiance = literal_sloan_basis(samples) @ sh  # (S, 3)
    cosine = (normals @ samples.T).clamp_min(0)  # (N, S)
    reference = 4 * math.pi * cosine @ radiance / samples.shape[0]
    ours = sh_irradiance(as_image(normals), sh[None])[0, :, 0].T
    assert torch.allclose(ours, reference, rtol=1e-2)


def test_irradiance_of_random_environment_against_hemisphere_quadrature() -> None:
    # integrate L(w) (n.w) over the hemisphere around n exactly: Gauss-Legendre in cos(theta')
    gen = torch.Generator().manual_seed(3)
    sh = random_band_limited_sh(gen, dc=0.5)  # not positive everywhere: linearity still holds
    normals = unit_vectors(16, gen)
    nodes, weights = np.polynomial.legendre.leggauss(6)
    cos_t = torch.tensor((nodes + 1) / 2, dtype=F64)[:, None]  # map [-1, 1] -> [0, 1]
    w_t = torch.tensor(weights / 2, dtype=F64)[:, None]
    phi = torch.arange(16, dtype=F64) * (2 * math.pi / 16)
    sin_t = torch.sqrt(1 - cos_t**2)
    local = torch.stack([sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t.expand(-1, 16)], -1)
    weight = (w_t * cos_t * (2 * math.pi / 16)).expand(-1, 16).reshape(-1)
    world = torch.einsum("nij,kj->nki", local_frame(normals), local.reshape(-1, 3))
    reference = torch.einsum("nkc,k->nc", literal_sloan_basis(world) @ sh, weight)
    ours = sh_irradiance(as_image(normals), sh[None])[0, :, 0].T
    assert torch.allclose(ours, reference, rtol=1e-5, atol=1e-6)


def test_constant_environment_gives_uniform_pi_l() -> None:
    gen = torch.Generator().manual_seed(4)
    radiance = torch.tensor([0.5, 1.0, 2.0], dtype=F64)
    sh = torch.zeros(2, 9, 3, dtype=F64)
    sh[:, 0] = radiance * 4 * math.pi * 0.282095  # integral of L * Y00 over the sphere
    normals = unit_vectors(2 * 30, gen).reshape(2, 5, 6, 3).permute(0, 3, 1, 2)
    irradiance = sh_irradiance(normals, sh)
    assert irradiance.shape == (2, 3, 5, 6)
    expected = (math.pi * radiance)[None, :, None, None].expand_as(irradiance)
    assert torch.allclose(irradiance, expected, rtol=1e-5)


def test_irradiance_broadcasts_sh_batch_and_keeps_dtype() -> None:
    normals = torch.zeros(3, 3, 2, 4)
    normals[:, 2] = -1
    sh = torch.rand(1, 9, 1, generator=torch.Generator().manual_seed(5))
    out = sh_irradiance(normals, sh)
    assert out.shape == (3, 1, 2, 4) and out.dtype == torch.float32


def test_irradiance_gradcheck() -> None:
    gen = torch.Generator().manual_seed(6)
    normals = unit_vectors(4, gen).T.reshape(1, 3, 2, 2).clone().requires_grad_(True)
    sh = torch.randn(1, 9, 2, generator=gen, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(sh_irradiance, (normals, sh))


# ----------------------------------------------------------------------------- directional


def order2_clamped_cosine(t: Tensor) -> Tensor:
    """Bands 0-2 of max(0, t): sum_l A_l (2l+1)/(4pi) P_l(t) = 1/4 + t/2 + 5/16 P_2(t)."""
    return 0.25 + t / 2 + 5 / 16 * (3 * t * t - 1) / 2


def test_directional_light_gives_order2_clamped_cosine() -> None:
    gen = torch.Generator().manual_seed(7)
    direction = unit_vectors(1, gen)
    irradiance = torch.tensor([[1.0, 2.0, 0.5]], dtype=F64)
    sh = sh_project_directional(direction, irradiance)
    assert sh.shape == (1, 9, 3)
    normals = unit_vectors(200, gen)
    # include n = d, n = -d and n perpendicular to d
    perpendicular = local_frame(direction)[:, :, 0]
    normals = torch.cat([normals, direction, -direction, perpendicular])
    ours = sh_irradiance(as_image(normals), sh)[0, :, 0].T  # (N, 3)
    t = normals @ direction[0]
    assert torch.allclose(ours, order2_clamped_cosine(t)[:, None] * irradiance, atol=1e-10)
    # the known error of the order-2 approximation: at most 3/32 of the irradiance, at n.d = 0
    error = (ours - t.clamp_min(0)[:, None] * irradiance) / irradiance
    assert float(error.abs().max()) == pytest.approx(3 / 32, abs=1e-9)
    assert float(error[-1].abs().max()) == pytest.approx(3 / 32, abs=1e-9)
    assert float(error[-3:-1].abs().max()) == pytest.approx(1 / 16, abs=1e-9)


def test_directional_projection_is_basis_times_irradiance() -> None:
    direction = torch.tensor([[0.0, -1.0, 0.0]], dtype=F64)  # straight up in the camera frame
    sh = sh_project_directional(direction, torch.tensor([[2.0]], dtype=F64))[0, :, 0]
    expected = 2 * torch.tensor([0.282095, -0.488603, 0, 0, 0, 0, -0.315392, 0, -0.546274],
                                dtype=F64)
    assert torch.allclose(sh, expected, atol=2e-6)


# ----------------------------------------------------------------------------- disk


def cone_monte_carlo(direction: Tensor, half_angle: float, n: int,
                     generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """MC projection of the cone indicator on the sphere: mean and standard error, ``(9,)``."""
    samples = unit_vectors(n, generator)
    inside = (samples @ direction >= math.cos(half_angle)).to(F64)
    values = 4 * math.pi * inside[:, None] * literal_sloan_basis(samples)
    return values.mean(0), values.std(0) / math.sqrt(n)


@pytest.mark.parametrize("half_angle", [0.3, 0.9, 1.6, 2.5])
def test_disk_against_monte_carlo_of_cone_indicator(half_angle: float) -> None:
    gen = torch.Generator().manual_seed(8)
    direction = unit_vectors(1, gen)
    sh = sh_project_disk(direction, torch.tensor([half_angle], dtype=F64),
                         torch.tensor([[1.0]], dtype=F64))[0, :, 0]
    mean, stderr = cone_monte_carlo(direction[0], half_angle, 2**20, gen)
    assert float(stderr.max()) < 5e-3  # the test has resolving power
    assert bool(((sh - mean).abs() < 5 * stderr + 1e-6).all()), (sh, mean, stderr)


def test_disk_against_exact_cone_quadrature() -> None:
    # Gauss-Legendre in cos(theta) over [cos(alpha), 1] around d is exact for these polynomials
    gen = torch.Generator().manual_seed(9)
    directions = unit_vectors(3, gen)
    half_angles = torch.tensor([0.2, 1.0, 2.0], dtype=F64)
    radiance = torch.tensor([[1.0, 2.0], [0.5, 0.1], [3.0, 1.0]], dtype=F64)
    sh = sh_project_disk(directions, half_angles, radiance)
    assert sh.shape == (3, 9, 2)
    nodes, weights = np.polynomial.legendre.leggauss(4)
    phi = torch.arange(12, dtype=F64) * (2 * math.pi / 12)
    frames = local_frame(directions)
    for i in range(3):
        c = math.cos(float(half_angles[i]))
        cos_t = torch.tensor(c + (1 - c) * (nodes + 1) / 2, dtype=F64)[:, None]
        w_t = torch.tensor(weights * (1 - c) / 2, dtype=F64)[:, None]
        sin_t = torch.sqrt(1 - cos_t**2)
        local = torch.stack([sin_t * torch.cos(phi), sin_t * torch.sin(phi),
                             cos_t.expand(-1, 12)], -1).reshape(-1, 3)
        dw = (w_t * (2 * math.pi / 12)).expand(-1, 12).reshape(-1)
        world = local @ frames[i].T
        coefficients = (literal_sloan_basis(world) * dw[:, None]).sum(0)
        expected = coefficients[:, None] * radiance[i]
        assert torch.allclose(sh[i], expected, rtol=2e-6, atol=1e-6)


def test_small_disk_equals_directional_with_solid_angle() -> None:
    gen = torch.Generator().manual_seed(10)
    direction = unit_vectors(2, gen)
    half_angle = torch.tensor([1e-3, 2e-3], dtype=F64)
    radiance = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], dtype=F64)
    solid_angle = 2 * math.pi * (1 - torch.cos(half_angle))
    disk = sh_project_disk(direction, half_angle, radiance)
    directional = sh_project_directional(direction, radiance * solid_angle[:, None])
    assert torch.allclose(disk, directional, rtol=1e-5, atol=1e-12)


def test_sky_hemisphere_irradiance_is_exact() -> None:
    # a uniform upper hemisphere of radiance 1: E(up) = pi, E(down) = 0, E(horizontal) = pi/2
    up = torch.tensor([[0.0, -1.0, 0.0]], dtype=F64)
    sh = sh_project_disk(up, torch.tensor([math.pi / 2], dtype=F64), torch.ones(1, 1, dtype=F64))
    normals = torch.tensor([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64)
    irradiance = sh_irradiance(as_image(normals), sh)[0, 0, 0]
    assert torch.allclose(irradiance, torch.tensor([math.pi, 0.0, math.pi / 2], dtype=F64),
                          atol=1e-12)


def test_full_sphere_disk_is_constant_environment() -> None:
    sh = sh_project_disk(torch.tensor([[0.6, 0.0, 0.8]], dtype=F64),
                         torch.tensor([math.pi], dtype=F64), torch.ones(1, 1, dtype=F64))[0, :, 0]
    expected = torch.zeros(9, dtype=F64)
    expected[0] = 4 * math.pi * 0.282095
    assert torch.allclose(sh, expected, atol=1e-5)


def test_disk_gradcheck() -> None:
    gen = torch.Generator().manual_seed(11)
    direction = unit_vectors(2, gen).requires_grad_(True)
    half_angle = torch.tensor([0.4, 1.1], dtype=F64, requires_grad=True)
    radiance = torch.rand(2, 3, generator=gen, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(sh_project_disk, (direction, half_angle, radiance))


# ----------------------------------------------------------------------------- equirect


def equirect_grid(height: int, width: int) -> tuple[Tensor, Tensor]:
    """Pixel-centre directions ``(He,We,3)`` and pixel solid angles ``(He,We)``, documented
    convention: theta from up (-y), phi from +z toward +x."""
    theta = (torch.arange(height, dtype=F64) + 0.5) / height * math.pi
    phi = (torch.arange(width, dtype=F64) + 0.5) / width * 2 * math.pi
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    dirs = torch.stack(
        [torch.sin(t) * torch.sin(p), -torch.cos(t), torch.sin(t) * torch.cos(p)], dim=-1
    )
    edges = torch.arange(height + 1, dtype=F64) / height * math.pi
    band = torch.cos(edges[:-1]) - torch.cos(edges[1:])
    return dirs, (band[:, None] * (2 * math.pi / width)).expand(height, width)


def test_equirect_recovers_band_limited_coefficients() -> None:
    gen = torch.Generator().manual_seed(12)
    sh = torch.randn(2, 9, 3, generator=gen, dtype=F64)
    dirs, _ = equirect_grid(64, 128)
    env = torch.einsum("hwk,bkc->bchw", literal_sloan_basis(dirs), sh)
    recovered = sh_project_equirect(env)
    assert recovered.shape == (2, 9, 3)
    assert torch.allclose(recovered, sh, atol=1e-3)


def test_equirect_sky_above() -> None:
    height, width = 64, 128
    env = torch.zeros(1, 1, height, width, dtype=F64)
    env[:, :, : height // 2] = 1.0  # rows above the horizon (theta < pi/2) are the sky
    sh = sh_project_equirect(env)[0, :, 0]
    # integral over the upper hemisphere: Y00 -> 2 pi Y00, Y1-1 (y = -cos theta) -> -pi 0.488603
    expected = torch.zeros(9, dtype=F64)
    expected[0] = 2 * math.pi * 0.282095
    expected[1] = -math.pi * 0.488603
    assert torch.allclose(sh, expected, atol=1e-3)
    disk = sh_project_disk(torch.tensor([[0.0, -1.0, 0.0]], dtype=F64),
                           torch.tensor([math.pi / 2], dtype=F64), torch.ones(1, 1, dtype=F64))
    assert torch.allclose(sh, disk[0, :, 0], atol=1e-3)


def test_equirect_single_pixel_is_a_directional_light_in_the_documented_direction() -> None:
    height, width = 16, 32
    dirs, solid_angle = equirect_grid(height, width)
    env = torch.zeros(1, 1, height, width, dtype=F64)
    row, col = 5, 8  # col 8 of 32 is phi = 2 pi (8.5/32), just past +x
    env[0, 0, row, col] = 3.0
    sh = sh_project_equirect(env)
    expected = sh_project_directional(dirs[row, col][None],
                                      torch.tensor([[3.0 * float(solid_angle[row, col])]],
                                                   dtype=F64))
    assert torch.allclose(sh, expected, atol=1e-12)
    assert float(dirs[row, col, 0]) > 0.5 and float(dirs[row, col, 1]) < 0  # right and up


def test_equirect_constant_map_irradiance_is_pi_l() -> None:
    env = torch.full((1, 3, 32, 64), 0.7, dtype=torch.float32)
    sh = sh_project_equirect(env)
    assert sh.dtype == torch.float32
    normals = torch.zeros(1, 3, 2, 2)
    normals[:, 1] = -1
    normals[:, :, 1, 1] = torch.tensor([0.0, 0.6, -0.8])
    irradiance = sh_irradiance(normals, sh)
    assert torch.allclose(irradiance, torch.full_like(irradiance, 0.7 * math.pi), rtol=1e-3)


# ----------------------------------------------------------------------------- fit


def normals_image(batch: int, height: int, width: int, gen: torch.Generator,
                  facing_camera: bool = False) -> Tensor:
    n = unit_vectors(batch * height * width, gen)
    if facing_camera:
        n[:, 2] = -n[:, 2].abs()
    return n.reshape(batch, height, width, 3).permute(0, 3, 1, 2).contiguous()


def shading_of(normals: Tensor, sh: Tensor) -> Tensor:
    """Literal-constant irradiance / pi, ``(B,3,H,W)``, ``(B,9,C)`` -> ``(B,C,H,W)``."""
    b, _, h, w = normals.shape
    flat = normals.permute(0, 2, 3, 1).reshape(b, -1, 3)
    out = torch.stack([literal_irradiance(flat[i], sh[i]) for i in range(b)])
    return (out / math.pi).transpose(1, 2).reshape(b, -1, h, w)


def test_fit_recovers_known_coefficients() -> None:
    gen = torch.Generator().manual_seed(13)
    sh = torch.randn(3, 9, 3, generator=gen, dtype=F64)
    normals = normals_image(3, 16, 16, gen)
    fitted = sh_fit(normals, shading_of(normals, sh), ridge=1e-10)
    assert fitted.shape == (3, 9, 3)
    assert torch.allclose(fitted, sh, atol=1e-5)


def test_fit_recovers_coefficients_from_camera_facing_normals() -> None:
    gen = torch.Generator().manual_seed(14)
    sh = torch.randn(2, 9, 1, generator=gen, dtype=F64)
    normals = normals_image(2, 24, 24, gen, facing_camera=True)
    fitted = sh_fit(normals, shading_of(normals, sh), ridge=1e-12)
    assert torch.allclose(fitted, sh, atol=1e-4)


def test_fit_with_mask_ignores_other_pixels() -> None:
    gen = torch.Generator().manual_seed(15)
    sh = torch.randn(2, 9, 3, generator=gen, dtype=F64)
    normals = normals_image(2, 16, 16, gen)
    shading = shading_of(normals, sh)
    mask = torch.rand(2, 1, 16, 16, generator=gen) < 0.4
    shading = torch.where(mask, shading, torch.full_like(shading, float("nan")))
    normals = torch.where(mask, normals, torch.zeros_like(normals))
    fitted = sh_fit(normals, shading, mask=mask, ridge=1e-10)
    assert torch.allclose(fitted, sh, atol=1e-5)
    # the ridge is weighed against the mean over the selected pixels only: a masked fit equals
    # the fit of an image made of the selected pixels alone
    regularised = sh_fit(normals, shading, mask=mask, ridge=0.05)
    for b in range(2):
        keep = mask[b, 0]
        alone = sh_fit(normals[b][:, keep][None, :, None], shading[b][:, keep][None, :, None],
                       ridge=0.05)
        assert torch.allclose(regularised[b], alone[0], atol=1e-10)
    assert not torch.allclose(regularised, fitted, atol=1e-3)


def test_fit_with_noise_matches_ridge_least_squares_reference() -> None:
    gen = torch.Generator().manual_seed(16)
    sh = torch.randn(1, 9, 3, generator=gen, dtype=F64)
    normals = normals_image(1, 32, 32, gen)
    shading = shading_of(normals, sh)
    noisy = shading + 0.01 * torch.randn(shading.shape, generator=gen, dtype=F64)
    ridge = 1e-3
    fitted = sh_fit(normals, noisy, ridge=ridge)
    # reference: the documented objective on the shading coefficients c = A L / pi, solved as the
    # augmented least-squares problem [Y / sqrt(n); sqrt(ridge) I] c = [s / sqrt(n); 0] by QR
    n = 32 * 32
    flat = normals[0].reshape(3, -1).T
    lhs = torch.cat([literal_sloan_basis(flat) / math.sqrt(n),
                     math.sqrt(ridge) * torch.eye(9, dtype=F64)])
    rhs = torch.cat([noisy[0].reshape(3, -1).T / math.sqrt(n), torch.zeros(9, 3, dtype=F64)])
    reference = torch.linalg.lstsq(lhs, rhs).solution * (math.pi / ZONAL_A[:, None])
    assert torch.allclose(fitted[0], reference, atol=1e-4)
    # and still close to the truth
    assert float((fitted - sh).abs().max()) < 0.1
    residual = shading_of(normals, fitted) - shading
    assert float(residual.pow(2).mean().sqrt()) < 0.01


def test_fit_ridge_shrinks_and_regularises_few_pixels() -> None:
    gen = torch.Generator().manual_seed(17)
    sh = torch.randn(1, 9, 1, generator=gen, dtype=F64)
    normals = normals_image(1, 16, 16, gen)
    shading = shading_of(normals, sh)
    ridges = (1e-6, 1e-2, 1e-1, 1, 1e3)
    norms = [float((sh_fit(normals, shading, ridge=r) * ZONAL_A[:, None]).norm()) for r in ridges]
    assert all(a > b for a, b in itertools.pairwise(norms))
    assert norms[-1] < 1e-2 * float((sh * ZONAL_A[:, None]).norm())
    # four selected pixels (fewer than 9 unknowns): finite, and interpolates them
    mask = torch.zeros(1, 1, 16, 16, dtype=torch.bool)
    mask[0, 0, 3, [1, 5, 9, 13]] = True
    fitted = sh_fit(normals, shading, mask=mask, ridge=1e-8)
    assert bool(torch.isfinite(fitted).all())
    reproduced = shading_of(normals, fitted)
    assert torch.allclose(reproduced[mask[:, :1]], shading[mask[:, :1]], atol=1e-4)
    # an empty mask gives the zero environment
    empty = sh_fit(normals, shading, mask=torch.zeros_like(mask))
    assert torch.equal(empty, torch.zeros_like(empty))


def spherical_design_normals(gen: torch.Generator) -> Tensor:
    """The 12 icosahedron vertices, randomly rotated, as a ``(1,3,3,4)`` normal map: they average
    polynomials of degree 4 exactly, so the mean of ``Y_a Y_b`` over them is
    ``delta_ab / (4 pi)``."""
    golden = (1 + math.sqrt(5)) / 2
    base = [(0.0, s1, s2 * golden) for s1 in (1.0, -1.0) for s2 in (1.0, -1.0)]
    vertices = torch.tensor([v[k:] + v[:k] for v in base for k in range(3)], dtype=F64)
    vertices = vertices / vertices.norm(dim=-1, keepdim=True)
    return (vertices @ random_rotations(1, gen)[0].T).T.reshape(1, 3, 3, 4)


def test_fit_ridge_shrinkage_is_uniform_on_a_spherical_design() -> None:
    # on the design the ridge solution is L / (1 + 4 pi ridge)
    gen = torch.Generator().manual_seed(25)
    normals = spherical_design_normals(gen)
    sh = torch.randn(1, 9, 3, generator=gen, dtype=F64)
    shading = shading_of(normals, sh)
    for ridge in (0.0, 1e-3, 0.05):
        fitted = sh_fit(normals, shading, ridge=ridge)
        assert torch.allclose(fitted, sh / (1 + 4 * math.pi * ridge), atol=2e-5)


def test_smoothness_penalty_is_the_mean_squared_surface_gradient() -> None:
    # Monte Carlo over uniform directions: the tangential gradient of S(x / |x|) by autograd (the
    # radial part of the gradient of a function of x / |x| is zero), against c^T P c
    gen = torch.Generator().manual_seed(26)
    coefficients = torch.randn(4, 9, generator=gen, dtype=F64)
    directions = unit_vectors(200_000, gen).requires_grad_(True)
    basis = literal_sloan_basis(directions / directions.norm(dim=-1, keepdim=True))
    penalty = sh_fit_regulariser(0.0, 1.0, coefficients)
    for c in coefficients:
        (gradient,) = torch.autograd.grad((basis @ c).sum(), directions, retain_graph=True)
        monte_carlo = float(gradient.pow(2).sum(dim=-1).mean())
        assert float(c @ penalty @ c) == pytest.approx(monte_carlo, rel=0.02)
    assert torch.equal(sh_fit_regulariser(0.5, 0.0, coefficients), 0.5 * torch.eye(9, dtype=F64))
    with pytest.raises(ValueError, match="smoothness must be >= 0"):
        sh_fit_regulariser(1e-3, -1.0, coefficients)


def test_fit_smoothness_shrinks_band_l_by_its_dirichlet_eigenvalue() -> None:
    # on the spherical design the data term is |c - c_true|^2 / (4 pi), so the solution is
    # c_true / (1 + 4 pi ridge + smoothness l (l + 1)): band 0 untouched
    gen = torch.Generator().manual_seed(27)
    normals = spherical_design_normals(gen)
    sh = torch.randn(1, 9, 3, generator=gen, dtype=F64)
    shading = shading_of(normals, sh)
    laplace = torch.tensor([band * (band + 1) for band in BAND], dtype=F64)[:, None]
    for ridge, smoothness in ((0.0, 0.05), (1e-3, 0.3)):
        fitted = sh_fit(normals, shading, ridge=ridge, smoothness=smoothness)
        expected = sh / (1 + 4 * math.pi * ridge + smoothness * laplace)
        assert torch.allclose(fitted, expected, atol=2e-5)


def test_fit_float32_and_gradcheck() -> None:
    gen = torch.Generator().manual_seed(18)
    normals = normals_image(1, 8, 8, gen)
    sh = torch.randn(1, 9, 3, generator=gen, dtype=F64)
    fitted32 = sh_fit(normals.float(), shading_of(normals, sh).float(), ridge=1e-6)
    assert fitted32.dtype == torch.float32
    assert torch.allclose(fitted32.double(), sh, atol=1e-2)
    small = normals_image(1, 3, 4, gen)
    shading = torch.rand(1, 1, 3, 4, generator=gen, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s: sh_fit(small, s, ridge=1e-2), (shading,))


# ----------------------------------------------------------------------------- rotation


@pytest.mark.parametrize(("dtype", "tolerance"), [(F64, 1e-10), (torch.float32, 1e-5)])
def test_rotation_commutes_with_irradiance(dtype: torch.dtype, tolerance: float) -> None:
    gen = torch.Generator().manual_seed(19)
    rotation = random_rotations(4, gen, dtype)
    sh = torch.randn(4, 9, 3, generator=gen, dtype=F64).to(dtype)
    normals = normals_image(4, 5, 6, gen).to(dtype)
    rotated_normals = torch.einsum("bij,bjhw->bihw", rotation, normals)
    rotated = sh_rotate(sh, rotation)
    assert rotated.dtype == dtype and rotated.shape == (4, 9, 3)
    lhs = sh_irradiance(rotated_normals, rotated)
    rhs = sh_irradiance(normals, sh)
    assert torch.allclose(lhs, rhs, atol=tolerance * float(rhs.abs().max()))


def test_rotated_environment_satisfies_pointwise_definition() -> None:
    # L'(R w) = L(w), evaluated with the literal basis at random directions
    gen = torch.Generator().manual_seed(20)
    rotation = random_rotations(3, gen)
    sh = torch.randn(3, 9, 2, generator=gen, dtype=F64)
    dirs = unit_vectors(50, gen)
    rotated = sh_rotate(sh, rotation)
    for b in range(3):
        before = literal_sloan_basis(dirs) @ sh[b]
        after = literal_sloan_basis(dirs @ rotation[b].T) @ rotated[b]
        assert torch.allclose(after, before, atol=1e-5)


def test_rotation_moves_a_directional_light() -> None:
    gen = torch.Generator().manual_seed(21)
    rotation = random_rotations(5, gen)
    direction = unit_vectors(5, gen)
    irradiance = torch.rand(5, 3, generator=gen, dtype=F64)
    rotated = sh_rotate(sh_project_directional(direction, irradiance), rotation)
    moved = sh_project_directional(torch.einsum("bij,bj->bi", rotation, direction), irradiance)
    assert torch.allclose(rotated, moved, atol=1e-12)


def test_rotation_quarter_turn_about_z_closed_form() -> None:
    # x -> y, y -> -x: Y1-1 (y) of the result is the old Y11 (x); Y2-2 (xy) flips sign with Y22
    rotation = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]], dtype=F64)
    matrix = sh_rotation_matrix(rotation)[0]
    expected = torch.zeros(9, 9, dtype=F64)
    expected[0, 0] = expected[2, 2] = expected[6, 6] = 1
    # L'(w) = L(R^T w); R^T (x, y, z) = (y, -x, z)
    expected[1, 3] = 1  # L'_{y} = L_{x}
    expected[3, 1] = -1  # L'_{x} = -L_{y}
    expected[4, 4] = -1  # xy -> -yx
    expected[5, 7] = 1  # yz <- xz
    expected[7, 5] = -1  # xz <- -yz
    expected[8, 8] = -1  # x^2 - y^2 -> y^2 - x^2
    assert torch.allclose(matrix, expected, atol=1e-12)


def test_rotation_matrix_group_properties() -> None:
    gen = torch.Generator().manual_seed(22)
    r1, r2 = random_rotations(6, gen), random_rotations(6, gen)
    m1, m2 = sh_rotation_matrix(r1), sh_rotation_matrix(r2)
    eye = torch.eye(9, dtype=F64).expand(6, 9, 9)
    assert torch.allclose(sh_rotation_matrix(r1 @ r2), m1 @ m2, atol=1e-12)
    assert torch.allclose(m1 @ m1.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(sh_rotation_matrix(r1.transpose(1, 2)), m1.transpose(1, 2), atol=1e-12)
    assert torch.allclose(sh_rotation_matrix(torch.eye(3, dtype=F64)[None]), eye[:1], atol=1e-12)
    # block diagonal: bands never mix
    for band_rows, band_cols in ((slice(0, 1), slice(1, 9)), (slice(1, 4), slice(4, 9))):
        assert float(m1[:, band_rows, band_cols].abs().max()) == 0.0
        assert float(m1[:, band_cols, band_rows].abs().max()) == 0.0


def test_rotation_matrix_batch_dims() -> None:
    gen = torch.Generator().manual_seed(23)
    rotation = random_rotations(6, gen, torch.float32).reshape(2, 3, 3, 3)
    assert sh_rotation_matrix(rotation).shape == (2, 3, 9, 9)


def test_rotation_gradcheck() -> None:
    gen = torch.Generator().manual_seed(24)
    rotation = random_rotations(2, gen).requires_grad_(True)
    sh = torch.randn(2, 9, 2, generator=gen, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(sh_rotate, (sh, rotation))


def test_rotation_is_differentiable_after_a_first_call_under_inference_mode() -> None:
    # Its constants are cached on first use; built under inference_mode they would be inference
    # tensors, which autograd refuses to save. float32 on purpose: gradcheck above runs float64.
    from physlit_aug.physics import sh as sh_module

    sh_module._icosahedron_band2.cache_clear()
    with torch.inference_mode():
        sh_rotation_matrix(torch.eye(3)[None])
    rotation = torch.eye(3)[None].requires_grad_(True)
    sh_rotation_matrix(rotation).sum().backward()
    assert rotation.grad is not None and bool(torch.isfinite(rotation.grad).all())


def test_zonal_constants() -> None:
    assert SH_ZONAL_A == pytest.approx((math.pi, 2 * math.pi / 3, math.pi / 4))
