"""Known-answer tests for physlit_aug.physics.color."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from physlit_aug.physics.color import (
    _srgb_encode_polynomial,
    apply_exposure,
    blackbody_xyz,
    kelvin_to_mired,
    kelvin_to_rgb,
    linear_to_srgb,
    linear_to_srgb_clipped,
    luminance,
    mired_to_kelvin,
    srgb_to_linear,
    stops_to_scale,
    xyz_to_linear_srgb,
)

F64 = torch.float64


# ----------------------------------------------------------------------------- sRGB transfer


def test_srgb_polynomial_branch_matches_the_power_in_float32() -> None:
    # The branch linear_to_srgb_clipped takes under torch.compile, against the float64 curve,
    # densely over [0.0031308, 1] (uniform and log-spaced float32 values).
    gen = torch.Generator().manual_seed(0)
    x = torch.cat([torch.rand(1_000_000, generator=gen) * (1 - 0.0031308) + 0.0031308,
                   torch.logspace(math.log10(0.0031308), 0.0, 200_001)]).float()
    exact = 1.055 * x.double() ** (1 / 2.4) - 0.055
    error = (_srgb_encode_polynomial(x).double() - exact).abs()
    assert float(error.max()) < 5e-7


def test_eager_clipped_encoding_is_the_curve_within_the_standards_gap() -> None:
    # float32 eager takes the smaller branch: the same values away from the breakpoint, within
    # the 1.7e-6 by which the IEC branches miss each other just below it; float64 is exact.
    bp = 0.0031308
    x = torch.cat([torch.linspace(-0.5, 2.0, 200_001, dtype=F64),
                   torch.linspace(bp - 1e-6, bp + 1e-6, 20_001, dtype=F64)])
    exact = linear_to_srgb(x.clamp(0.0, 1.0))
    fast = linear_to_srgb_clipped(x.float()).double()
    assert float((fast - exact).abs().max()) < 2e-6
    away = (x - bp).abs() > 2e-7
    torch.testing.assert_close(fast[away], exact[away], atol=2e-7, rtol=1e-6)
    assert torch.equal(linear_to_srgb_clipped(x), exact)


def test_eager_float32_decoding_is_the_curve_and_differentiable_on_both_branches() -> None:
    s = torch.cat([torch.linspace(-0.2, 1.5, 100_001), torch.linspace(0.0404, 0.0405, 1001)])
    exact = srgb_to_linear(s.double())
    fast = srgb_to_linear(s)
    # float32's own power is within 7e-7 of the float64 curve; the branch sum adds 3e-9
    torch.testing.assert_close(fast.double(), exact, atol=4e-9, rtol=8e-7)
    assert bool((fast >= s.clamp_max(0.04045) / 12.92).all())
    assert float(srgb_to_linear(torch.zeros(1))) == 0.0  # black stays black
    s = torch.tensor([0.01, 0.5], requires_grad=True)
    srgb_to_linear(s).sum().backward()
    expected = [1 / 12.92, 2.4 / 1.055 * ((0.5 + 0.055) / 1.055) ** 1.4]
    torch.testing.assert_close(s.grad, torch.tensor(expected), atol=0, rtol=1e-5)


def test_compiled_encodings_clipped_uses_the_polynomial_and_unclipped_stays_exact() -> None:
    def both(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return linear_to_srgb_clipped(x), linear_to_srgb(x)

    x = torch.linspace(-0.5, 4.0, 100_001)
    clipped, unclipped = torch.compile(both, fullgraph=True)(x)
    exact = linear_to_srgb(x.double().clamp(0.0, 1.0))
    assert float((clipped.double() - exact).abs().max()) < 5e-7
    assert float(clipped.max()) <= 1.0
    # Values above 1 (allowed by linear_to_srgb) keep the power when compiled, too.
    torch.testing.assert_close(unclipped, linear_to_srgb(x), atol=1e-6, rtol=1e-6)


def test_srgb_round_trip_float64() -> None:
    srgb = torch.linspace(0.0, 3.0, 30001, dtype=F64)
    assert torch.allclose(linear_to_srgb(srgb_to_linear(srgb)), srgb, rtol=0, atol=1e-6)
    linear = torch.linspace(0.0, 10.0, 30001, dtype=F64)
    assert torch.allclose(srgb_to_linear(linear_to_srgb(linear)), linear, rtol=0, atol=1e-6)


def test_srgb_to_linear_iec_values() -> None:
    srgb = torch.tensor([0.0, 0.02, 0.04045, 0.5, 1.0], dtype=F64)
    expected = torch.tensor(
        [0.0, 0.02 / 12.92, 0.04045 / 12.92, 0.21404114048223255, 1.0], dtype=F64
    )
    assert torch.allclose(srgb_to_linear(srgb), expected, rtol=0, atol=1e-12)


def test_linear_to_srgb_iec_values() -> None:
    linear = torch.tensor([0.0, 0.001, 0.0031308, 0.18, 1.0, 4.0], dtype=F64)
    expected = torch.tensor(
        [0.0, 0.01292, 0.0031308 * 12.92, 0.46135612950044164, 1.0, 1.8247962952761159], dtype=F64
    )
    assert torch.allclose(linear_to_srgb(linear), expected, rtol=0, atol=1e-12)


def test_linear_to_srgb_clamps_negatives_and_keeps_highlights() -> None:
    out = linear_to_srgb(torch.tensor([-1.0, -1e-3, 2.0]))
    assert out[0] == 0 and out[1] == 0
    assert out[2] > 1.0


@pytest.mark.parametrize(
    ("function", "breakpoint"), [(srgb_to_linear, 0.04045), (linear_to_srgb, 0.0031308)]
)
def test_transfer_is_strictly_monotonic_and_continuous(
    function: Callable[[torch.Tensor], torch.Tensor], breakpoint: float
) -> None:
    values = torch.linspace(0.0, 2.0, 200001, dtype=F64)
    out = function(values)
    assert bool((out[1:] > out[:-1]).all())
    # the two IEC pieces meet at the breakpoint (to the 1e-7 rounding of the standard's constants)
    around = function(torch.tensor([breakpoint - 1e-12, breakpoint + 1e-12], dtype=F64))
    assert abs(float(around[1] - around[0])) < 1e-7


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_transfer_keeps_dtype_and_shape(dtype: torch.dtype) -> None:
    image = torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(0)).to(dtype)
    for function in (srgb_to_linear, linear_to_srgb):
        out = function(image)
        assert out.dtype == dtype and out.shape == image.shape


def test_srgb_gradcheck_away_from_breakpoint() -> None:
    srgb = torch.tensor([0.01, 0.03, 0.2, 0.6, 0.95, 1.3], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(srgb_to_linear, (srgb,))
    linear = torch.tensor([0.001, 0.002, 0.05, 0.4, 0.9, 2.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(linear_to_srgb, (linear,))


def test_srgb_gradients_finite_at_zero_and_breakpoint() -> None:
    srgb = torch.tensor([0.0, 0.04045, 1.0], dtype=F64, requires_grad=True)
    srgb_to_linear(srgb).sum().backward()
    assert srgb.grad is not None and bool(torch.isfinite(srgb.grad).all())
    linear = torch.tensor([-0.5, 0.0, 0.0031308], dtype=F64, requires_grad=True)
    linear_to_srgb(linear).sum().backward()
    assert linear.grad is not None and bool(torch.isfinite(linear.grad).all())


# ----------------------------------------------------------------------------- luminance


def test_luminance_of_white_and_primaries() -> None:
    colours = torch.tensor([[1.0, 1.0, 1.0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=F64)
    expected = torch.tensor([[1.0], [0.2126], [0.7152], [0.0722]], dtype=F64)
    assert torch.allclose(luminance(colours, dim=-1), expected, atol=1e-12)


def test_luminance_image_layout_keepdim() -> None:
    image = torch.zeros(2, 3, 4, 5)
    image[:, 1] = 1.0
    out = luminance(image)
    assert out.shape == (2, 1, 4, 5)
    assert torch.allclose(out, torch.full_like(out, 0.7152))
    assert luminance(image[0]).shape == (1, 4, 5)


# ----------------------------------------------------------------------------- black body


def _kim_planckian_xy(temperature_k: float) -> tuple[float, float]:
    """Cubic-spline approximation of the Planckian locus, 1667-25000 K.

    Kim et al., "Design of advanced color temperature control system for HDTV applications",
    J. Korean Physical Society 41 (2002); an independent reference for the CIE 1931 locus.
    """
    t = temperature_k
    if t <= 4000:
        x = -0.2661239e9 / t**3 - 0.2343589e6 / t**2 + 0.8776956e3 / t + 0.179910
    else:
        x = -3.0258469e9 / t**3 + 2.1070379e6 / t**2 + 0.2226347e3 / t + 0.240390
    if t <= 2222:
        y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
    elif t <= 4000:
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    return x, y


def _chromaticity(xyz: torch.Tensor) -> torch.Tensor:
    return xyz[..., :2] / xyz.sum(dim=-1, keepdim=True)


def test_illuminant_a_chromaticity() -> None:
    # CIE standard illuminant A is a Planckian radiator at 2856 K: (x, y) = (0.44757, 0.40745)
    xy = _chromaticity(blackbody_xyz(torch.tensor(2856.0, dtype=F64)))
    assert abs(float(xy[0]) - 0.44757) < 2e-4
    assert abs(float(xy[1]) - 0.40745) < 2e-4


@pytest.mark.parametrize("temperature_k", [1700.0, 2000.0, 2700.0, 3500.0, 4000.0, 5000.0,
                                           6504.0, 8000.0, 12000.0, 25000.0])
def test_planckian_locus_against_kim_spline(temperature_k: float) -> None:
    xy = _chromaticity(blackbody_xyz(torch.tensor(temperature_k, dtype=F64)))
    x_ref, y_ref = _kim_planckian_xy(temperature_k)
    # the spline itself deviates from the exact locus by up to ~6e-4
    assert abs(float(xy[0]) - x_ref) < 1e-3
    assert abs(float(xy[1]) - y_ref) < 1e-3


def test_blackbody_xyz_normalised_to_unit_y() -> None:
    xyz = blackbody_xyz(torch.tensor([1500.0, 6504.0, 30000.0], dtype=F64))
    assert xyz.shape == (3, 3)
    assert torch.allclose(xyz[:, 1], torch.ones(3, dtype=F64))


def test_xyz_to_srgb_maps_d65_white_to_white() -> None:
    # D65 white point (x, y) = (0.3127, 0.3290), IEC 61966-2-1
    d65 = torch.tensor([0.3127 / 0.3290, 1.0, (1 - 0.3127 - 0.3290) / 0.3290], dtype=F64)
    assert torch.allclose(xyz_to_linear_srgb(d65), torch.ones(3, dtype=F64), atol=2e-3)


def test_kelvin_6504_close_to_white_and_matches_planckian_chromaticity() -> None:
    rgb = kelvin_to_rgb(torch.tensor(6504.0, dtype=F64))
    # D65 lies ~0.003 Duv above the Planckian locus, so the black body is ~4% off white
    assert torch.allclose(rgb, torch.ones(3, dtype=F64), atol=0.05)
    x, y = _kim_planckian_xy(6504.0)
    reference = xyz_to_linear_srgb(torch.tensor([x / y, 1.0, (1 - x - y) / y], dtype=F64))
    reference = reference / (reference @ torch.tensor([0.2126, 0.7152, 0.0722], dtype=F64))
    assert torch.allclose(rgb, reference, atol=2e-3)


def test_kelvin_white_balance_makes_reference_neutral() -> None:
    rgb = kelvin_to_rgb(torch.tensor([6504.0, 3000.0], dtype=F64), white_balance_k=6504.0)
    assert torch.allclose(rgb[0], torch.ones(3, dtype=F64), atol=1e-12)
    assert rgb[1, 0] > rgb[1, 1] > rgb[1, 2]
    assert torch.allclose(luminance(rgb, dim=-1), torch.ones(2, 1, dtype=F64), atol=1e-12)


def test_kelvin_warm_is_red_and_unit_luminance() -> None:
    temperatures = torch.tensor([1000.0, 1900.0, 2700.0, 6504.0, 15000.0, 40000.0], dtype=F64)
    rgb = kelvin_to_rgb(temperatures)
    assert rgb.shape == (6, 3)
    assert torch.allclose(luminance(rgb, dim=-1), torch.ones(6, 1, dtype=F64), atol=1e-12)
    assert bool((rgb >= 0).all())
    warm = rgb[2]
    assert warm[0] > warm[1] > warm[2] > 0
    cold = rgb[-1]
    assert cold[2] > cold[1] > cold[0]


def test_kelvin_red_blue_ratio_falls_with_temperature() -> None:
    temperatures = torch.linspace(2000.0, 40000.0, 200, dtype=F64)
    rgb = kelvin_to_rgb(temperatures)
    ratio = rgb[:, 0] / rgb[:, 2]
    assert bool((ratio[1:] < ratio[:-1]).all())


def test_kelvin_float_input_and_dtype() -> None:
    assert kelvin_to_rgb(3000.0).shape == (3,)
    assert kelvin_to_rgb(3000.0).dtype == torch.get_default_dtype()
    assert kelvin_to_rgb(torch.full((2, 4), 3000.0, dtype=F64)).shape == (2, 4, 3)
    assert kelvin_to_rgb(torch.tensor([3000.0], dtype=torch.float32)).dtype == torch.float32
    single = kelvin_to_rgb(torch.tensor([3000.0], dtype=torch.float32))
    double = kelvin_to_rgb(torch.tensor([3000.0], dtype=F64))
    assert torch.allclose(single.double(), double, atol=1e-5)


def test_kelvin_gradcheck() -> None:
    temperature = torch.tensor([2500.0, 5000.0, 9000.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(kelvin_to_rgb, (temperature,))


# ----------------------------------------------------------------------------- mired, exposure


def test_mired_conversions() -> None:
    assert kelvin_to_mired(5000.0) == 200.0
    assert mired_to_kelvin(250.0) == 4000.0
    kelvin = torch.tensor([2000.0, 6504.0], dtype=F64)
    assert torch.allclose(mired_to_kelvin(kelvin_to_mired(kelvin)), kelvin)
    assert torch.allclose(kelvin_to_mired(kelvin), 1e6 / kelvin)


def test_stops_and_exposure() -> None:
    assert stops_to_scale(1.0) == 2.0
    assert stops_to_scale(-3.0) == 0.125
    scales = stops_to_scale(torch.tensor([0.0, 0.5]))
    assert torch.allclose(scales, torch.tensor([1.0, math.sqrt(2)]))
    image = torch.ones(2, 3, 4, 5, dtype=F64)
    out = apply_exposure(image, torch.tensor([1.0, -2.0]))
    assert out.dtype == F64 and out.shape == image.shape
    assert torch.allclose(out[0], torch.full_like(out[0], 2.0))
    assert torch.allclose(out[1], torch.full_like(out[1], 0.25))
    assert torch.allclose(apply_exposure(image, 1.5), image * 2**1.5)
    # one stop up then one down is the identity
    assert torch.allclose(apply_exposure(apply_exposure(image, 1.0), -1.0), image)
