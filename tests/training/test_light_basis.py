"""The physics residual's light basis: a true render is explained, paint is not; lights stay
non-negative."""

from __future__ import annotations

import pytest
import torch

from physlit_aug.latent import scene_latent
from training import light_basis as lb


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def rooms() -> tuple[scene_latent.RoomRender, torch.Tensor, torch.Tensor]:
    # Seeds whose rooms have a lamp or a sun on (the SH environment alone cannot explain them).
    z = scene_latent.latent_seed_z([8000001, 8000002, 8000005])
    render = scene_latent.render_latent(z, size=32)
    basis = lb.light_basis(render.normals, render.depth, render.K, render.lighting,
                           render.visibility)
    diffuse = render.albedo * render.shading * render.exposure.view(-1, 1, 1, 1)
    return render, basis, diffuse


def test_basis_layout() -> None:
    assert lb.sun_directions().shape == (len(lb.SUN_ELEVATIONS_DEG) * lb.SUN_AZIMUTHS, 3)
    torch.testing.assert_close(lb.sun_directions().norm(dim=1), torch.ones(24))
    assert bool((lb.sun_directions()[:, 1] < 0).all())  # above the horizon (up is -y)
    points = torch.rand(2, 3, 16, 16, generator=_gen(0)) + 1.0
    assert lb.lamp_positions(points).shape == (2, lb.LAMP_ROWS * lb.LAMP_COLS
                                               * len(lb.LAMP_FRACTIONS), 3)


def test_a_true_render_is_explained_and_paint_is_not(rooms: tuple) -> None:
    render, basis, diffuse = rooms
    signal = diffuse.flatten(1).mean(1)
    explained = lb.lighting_residual(diffuse, render.albedo, basis)
    assert bool((explained < 0.01 * signal).all()), (explained, signal)
    # Without the lamps and suns the same renders are far from explained.
    sh_only = lb.lighting_residual(diffuse, render.albedo, basis[:, :lb.SH_MAPS])
    assert bool((sh_only > 10 * explained).all()), (sh_only, explained)
    painted = diffuse.clone()
    painted[..., 8:20, 8:20] *= 1.6  # a change that follows no light: new paint
    paint = (painted - diffuse).abs().flatten(1).mean(1)
    residual = lb.lighting_residual(painted, render.albedo, basis)
    assert bool((residual - explained > 0.5 * paint).all()), (residual, paint)


def test_fit_recovers_non_negative_lights_and_refuses_negative_ones() -> None:
    basis = torch.rand(1, 12, 10, 10, generator=_gen(1), dtype=torch.float64)
    weight = torch.ones(1, 1, 10, 10, dtype=torch.float64)
    truth = torch.zeros(12, dtype=torch.float64)
    truth[[0, 3]] = torch.tensor([0.7, -0.4], dtype=torch.float64)  # free SH-like maps
    truth[[9, 11]] = torch.tensor([1.5, 0.25], dtype=torch.float64)  # lights
    target = torch.einsum("j,bjhw->bhw", truth, basis)[:, None]
    fitted = lb.fit_shading(basis, target, weight, free=9, iterations=5000)[0, 0]
    torch.testing.assert_close(fitted, truth, atol=2e-3, rtol=0)
    negative = -basis[:, 10:11]  # a "negative lamp": no non-negative light makes it
    coefficients = lb.fit_shading(basis[:, 9:], negative, weight, free=0)
    assert float(coefficients.min()) >= 0.0 and float(coefficients[0, 0, 1]) == 0.0
