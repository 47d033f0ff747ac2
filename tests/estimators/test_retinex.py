"""RetinexDecomposer: known-answer decompositions, exact gradients, no autograd leaks."""

import math

import pytest
import torch
from torch import nn

from physlit_aug.estimators.retinex import (
    RetinexDecomposer,
    albedo_sparsity,
    compose_pyramid,
    compose_pyramid_adjoint,
    forward_differences,
    forward_differences_adjoint,
    least_squares_shading,
    pyramid_shapes,
    retinex_objective,
    white_patch_scale,
)
from physlit_aug.physics.color import linear_to_srgb, srgb_to_linear


def si_mse(estimate: torch.Tensor, truth: torch.Tensor) -> float:
    """Scale-invariant MSE (Grosse et al. 2009): min_alpha mean (alpha x - y)^2, over the batch."""
    x, y = estimate.flatten(1).double(), truth.flatten(1).double()
    alpha = (x * y).sum(1) / (x * x).sum(1)
    return float(((alpha[:, None] * x - y) ** 2).mean())


def paint_and_light(size: int = 64, cells: int = 4, seed: int = 0):
    """Piecewise-constant albedo (a grid of random colours) times a smooth Gaussian-lobe shading."""
    g = torch.Generator().manual_seed(seed)
    colours = 0.15 + 0.8 * torch.rand(1, 3, cells, cells, generator=g)
    albedo = nn.functional.interpolate(colours, size=(size, size), mode="nearest")
    y, x = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    centre = 0.3 + 0.4 * torch.rand(2, generator=g)
    shading = 0.15 + 0.85 * torch.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / 0.15)
    return albedo, shading[None, None]


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_paint_and_smooth_light_far_better_than_trivial_split(seed: int) -> None:
    albedo, shading = paint_and_light(seed=seed)
    image_linear = albedo * shading
    est_albedo, est_shading = RetinexDecomposer()(linear_to_srgb(image_linear), None)
    trivial_albedo = si_mse(image_linear, albedo)
    trivial_shading = si_mse(torch.ones_like(shading), shading)
    # Measured about 25x (albedo) and 70x (shading) better; require 10x.
    assert si_mse(est_albedo, albedo) < 0.1 * trivial_albedo
    assert si_mse(est_shading, shading) < 0.1 * trivial_shading


def test_reconstructs_image_where_albedo_is_not_clipped() -> None:
    albedo, shading = paint_and_light(seed=2)
    image = linear_to_srgb(albedo * shading)
    est_albedo, est_shading = RetinexDecomposer(iterations=30)(image, None)
    unclipped = (est_albedo < 1.0).all(dim=1, keepdim=True).expand_as(est_albedo)
    reconstruction = est_albedo * est_shading
    assert unclipped.float().mean() > 0.95
    torch.testing.assert_close(reconstruction[unclipped], srgb_to_linear(image)[unclipped],
                               atol=2e-4, rtol=1e-4)  # LOG_FLOOR = 1e-4 is added before the log
    assert float(est_albedo.max()) <= 1.0 and float(est_albedo.min()) >= 0.0
    assert float(white_patch_scale(est_albedo)) == pytest.approx(1.0)


def crease_scene(size: int = 64, half_angle: float = 0.5):
    """Uniform grey paint folded along the middle column: two planes, light on one of them."""
    columns = torch.arange(size)
    left = (columns < size // 2).view(1, 1, 1, size)
    albedo = torch.full((1, 3, size, size), 0.6)
    shading = torch.where(left, 0.8, 0.3).float().expand(1, 1, size, size)
    normals = torch.zeros(1, 3, size, size)
    normals[:, 0] = torch.where(left[:, 0], -math.sin(half_angle), math.sin(half_angle))
    normals[:, 2] = -math.cos(half_angle)
    return albedo, shading, normals


def test_normal_edges_free_the_shading() -> None:
    albedo, shading, normals = crease_scene()
    image = linear_to_srgb(albedo * shading)
    decomposer = RetinexDecomposer()
    with_geometry, _ = decomposer(image, normals)
    without, _ = decomposer(image, None)

    def left_right_ratio(a: torch.Tensor) -> float:
        return float(a[..., :32].mean() / a[..., 32:].mean())

    # The true albedo is uniform (ratio 1); the light ratio is 0.8 / 0.3 = 2.67.
    assert left_right_ratio(with_geometry) == pytest.approx(1.0, abs=0.1)
    assert left_right_ratio(without) > 1.5
    assert si_mse(with_geometry, albedo) < 0.01 * si_mse(without, albedo)


def test_adjoint_of_forward_differences() -> None:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 3, 5, 7, generator=g, dtype=torch.float64)
    gx, gy = (torch.randn(2, 3, 5, 7, generator=g, dtype=torch.float64) for _ in range(2))
    dx, dy = forward_differences(x)
    lhs = (dx * gx).sum() + (dy * gy).sum()
    rhs = (x * forward_differences_adjoint(gx, gy)).sum()
    assert float(lhs) == pytest.approx(float(rhs), rel=1e-12)


def test_adjoint_of_the_multiscale_parametrisation() -> None:
    g = torch.Generator().manual_seed(10)
    shapes = pyramid_shapes(13, 22)  # odd sizes: blocks are cropped at the border
    assert shapes == [(13, 22), (7, 11), (4, 6)]
    params = [torch.randn(2, 1, *shape, generator=g, dtype=torch.float64) for shape in shapes]
    grad = torch.randn(2, 1, 13, 22, generator=g, dtype=torch.float64)
    lhs = (compose_pyramid(params) * grad).sum()
    rhs = sum((p * q).sum() for p, q in zip(params, compose_pyramid_adjoint(grad, shapes),
                                             strict=True))
    assert float(lhs) == pytest.approx(float(rhs), rel=1e-12)


def test_objective_gradient_matches_autograd_of_an_independent_energy() -> None:
    g = torch.Generator().manual_seed(4)
    s = torch.randn(2, 1, 6, 5, generator=g, dtype=torch.float64)
    log_image = torch.randn(2, 3, 6, 5, generator=g, dtype=torch.float64)
    wx = torch.rand(2, 1, 6, 5, generator=g, dtype=torch.float64)
    wy = torch.rand(2, 1, 6, 5, generator=g, dtype=torch.float64)
    sparsity, eps = 0.7, 1e-2

    def energy(shading: torch.Tensor) -> torch.Tensor:
        a = log_image - shading
        smooth = (wx[..., :-1] * shading.diff(dim=-1) ** 2).sum((1, 2, 3)) + (
            wy[..., :-1, :] * shading.diff(dim=-2) ** 2).sum((1, 2, 3))
        sparse = sum((torch.sqrt(d ** 2 + eps ** 2) - eps).sum((1, 2, 3))
                     for d in (a.diff(dim=-1), a.diff(dim=-2)))
        return smooth + sparsity * sparse

    leaf = s.clone().requires_grad_(True)
    reference = energy(leaf)
    (expected_grad,) = torch.autograd.grad(reference.sum(), leaf)
    value, grad = retinex_objective(s, log_image, wx, wy, sparsity, eps)
    torch.testing.assert_close(value, reference.detach())
    torch.testing.assert_close(grad, expected_grad)
    assert albedo_sparsity(torch.zeros(1, 3, 4, 4))[0].item() == 0.0


def test_no_gradients_leak_and_no_parameters() -> None:
    decomposer = RetinexDecomposer(iterations=5)
    assert not isinstance(decomposer, nn.Module)
    image = torch.rand(1, 3, 24, 24, generator=torch.Generator().manual_seed(5))
    image.requires_grad_(True)
    normals = torch.zeros(1, 3, 24, 24)
    normals[:, 2] = -1.0
    albedo, shading = decomposer(image, normals)
    assert not albedo.requires_grad and not shading.requires_grad
    assert albedo.grad_fn is None and image.grad is None
    with torch.inference_mode():
        inference_albedo, _ = decomposer(image.detach(), normals)
    torch.testing.assert_close(inference_albedo, albedo)


def test_batch_items_are_independent_and_dtype_is_kept() -> None:
    a0, s0 = paint_and_light(size=32, seed=6)
    a1, s1 = paint_and_light(size=32, seed=7)
    images = linear_to_srgb(torch.cat([a0 * s0, a1 * s1])).double()
    decomposer = RetinexDecomposer(iterations=20)
    albedo, shading = decomposer(images, None)
    single, _ = decomposer(images[1:], None)
    assert albedo.dtype == torch.float64 and shading.shape == (2, 1, 32, 32)
    torch.testing.assert_close(albedo[1:], single)


def test_least_squares_shading_inverts_a_product() -> None:
    g = torch.Generator().manual_seed(8)
    albedo = 0.1 + 0.9 * torch.rand(2, 3, 5, 5, generator=g, dtype=torch.float64)
    shading = torch.rand(2, 1, 5, 5, generator=g, dtype=torch.float64)
    prior = torch.ones_like(shading)
    torch.testing.assert_close(least_squares_shading(albedo * shading, albedo, prior, ridge=0.0),
                               shading)
    tint = torch.rand(2, 3, 5, 5, generator=g, dtype=torch.float64)
    torch.testing.assert_close(
        least_squares_shading(albedo * tint, albedo, torch.ones_like(tint), ridge=0.0), tint)
    black = torch.zeros_like(albedo)  # no albedo: the prior is all there is
    torch.testing.assert_close(least_squares_shading(black, black, 0.5 * prior), 0.5 * prior)


def test_settings_change_the_identity_and_are_validated() -> None:
    assert RetinexDecomposer().identity == RetinexDecomposer().identity
    assert RetinexDecomposer().identity != RetinexDecomposer(iterations=7).identity
    with pytest.raises(ValueError, match="albedo_sparsity"):
        RetinexDecomposer(albedo_sparsity=-1.0)
    with pytest.raises(ValueError, match="iterations"):
        RetinexDecomposer(iterations=0)
