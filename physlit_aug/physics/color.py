"""Colour science for relighting: sRGB transfer, luminance, black-body white points, exposure.

All shading maths in physlit_aug runs in *linear* RGB with the sRGB / Rec. 709 primaries and a D65
white; :func:`srgb_to_linear` and :func:`linear_to_srgb` convert at the edges (IEC 61966-2-1:1999).
Black-body light colours come from Planck's law integrated against the CIE 1931 2-degree colour
matching functions (CIE 015:2018, tabulated at 5 nm from 360 to 830 nm), converted from XYZ to
linear sRGB. Photographic exposure is in stops: one stop doubles the light.
"""

from __future__ import annotations

import functools
from typing import overload

import torch
from torch import Tensor

from physlit_aug.physics.compiling import constant, is_compiling

# IEC 61966-2-1:1999 sRGB transfer function (with the 0.04045 decode breakpoint of the standard).
SRGB_DECODE_BREAKPOINT = 0.04045
SRGB_ENCODE_BREAKPOINT = 0.0031308
SRGB_LINEAR_SLOPE = 12.92
SRGB_OFFSET = 0.055
SRGB_GAMMA = 2.4

# Rec. ITU-R BT.709 / sRGB relative luminance weights (the Y row of the RGB -> XYZ matrix).
REC709_LUMA_WEIGHTS = (0.2126, 0.7152, 0.0722)

# CIE XYZ (D65) -> linear sRGB, IEC 61966-2-1:1999 (amendment 1), rows are R, G, B.
XYZ_TO_LINEAR_SRGB = (
    (3.2406, -1.5372, -0.4986),
    (-0.9689, 1.8758, 0.0415),
    (0.0557, -0.2040, 1.0570),
)

# Second radiation constant c2 = h c / k in micrometre kelvin, the value CIE 015:2018 uses for the
# Planckian radiator (illuminant A is a black body at 2856 K with this c2).
PLANCK_C2_UM_K = 1.4388e4

MIRED_PER_INVERSE_KELVIN = 1e6

# CIE 1931 2-degree standard colorimetric observer, CIE 015:2018 table (also CVRL ciexyz31),
# 5 nm steps: (wavelength_nm, x_bar, y_bar, z_bar). Standard data, not a fit.
CIE1931_CMF_5NM = (
    (360, 0.0001299, 3.917e-06, 0.0006061),
    (365, 0.0002321, 6.965e-06, 0.001086),
    (370, 0.0004149, 1.239e-05, 0.001946),
    (375, 0.0007416, 2.202e-05, 0.003486),
    (380, 0.001368, 3.9e-05, 0.00645),
    (385, 0.002236, 6.4e-05, 0.01055),
    (390, 0.004243, 0.00012, 0.02005),
    (395, 0.00765, 0.000217, 0.03621),
    (400, 0.01431, 0.000396, 0.06785),
    (405, 0.02319, 0.00064, 0.1102),
    (410, 0.04351, 0.00121, 0.2074),
    (415, 0.07763, 0.00218, 0.3713),
    (420, 0.13438, 0.004, 0.6456),
    (425, 0.21477, 0.0073, 1.03905),
    (430, 0.2839, 0.0116, 1.3856),
    (435, 0.3285, 0.01684, 1.62296),
    (440, 0.34828, 0.023, 1.74706),
    (445, 0.34806, 0.0298, 1.7826),
    (450, 0.3362, 0.038, 1.77211),
    (455, 0.3187, 0.048, 1.7441),
    (460, 0.2908, 0.06, 1.6692),
    (465, 0.2511, 0.0739, 1.5281),
    (470, 0.19536, 0.09098, 1.28764),
    (475, 0.1421, 0.1126, 1.0419),
    (480, 0.09564, 0.13902, 0.81295),
    (485, 0.05795, 0.1693, 0.6162),
    (490, 0.03201, 0.20802, 0.46518),
    (495, 0.0147, 0.2586, 0.3533),
    (500, 0.0049, 0.323, 0.272),
    (505, 0.0024, 0.4073, 0.2123),
    (510, 0.0093, 0.503, 0.1582),
    (515, 0.0291, 0.6082, 0.1117),
    (520, 0.06327, 0.71, 0.07825),
    (525, 0.1096, 0.7932, 0.05725),
    (530, 0.1655, 0.862, 0.04216),
    (535, 0.22575, 0.91485, 0.02984),
    (540, 0.2904, 0.954, 0.0203),
    (545, 0.3597, 0.9803, 0.0134),
    (550, 0.43345, 0.99495, 0.00875),
    (555, 0.51205, 1, 0.00575),
    (560, 0.5945, 0.995, 0.0039),
    (565, 0.6784, 0.9786, 0.00275),
    (570, 0.7621, 0.952, 0.0021),
    (575, 0.8425, 0.9154, 0.0018),
    (580, 0.9163, 0.87, 0.00165),
    (585, 0.9786, 0.8163, 0.0014),
    (590, 1.0263, 0.757, 0.0011),
    (595, 1.0567, 0.6949, 0.001),
    (600, 1.0622, 0.631, 0.0008),
    (605, 1.0456, 0.5668, 0.0006),
    (610, 1.0026, 0.503, 0.00034),
    (615, 0.9384, 0.4412, 0.00024),
    (620, 0.85445, 0.381, 0.00019),
    (625, 0.7514, 0.321, 0.0001),
    (630, 0.6424, 0.265, 5e-05),
    (635, 0.5419, 0.217, 3e-05),
    (640, 0.4479, 0.175, 2e-05),
    (645, 0.3608, 0.1382, 1e-05),
    (650, 0.2835, 0.107, 0.0),
    (655, 0.2187, 0.0816, 0.0),
    (660, 0.1649, 0.061, 0.0),
    (665, 0.1212, 0.04458, 0.0),
    (670, 0.0874, 0.032, 0.0),
    (675, 0.0636, 0.0232, 0.0),
    (680, 0.04677, 0.017, 0.0),
    (685, 0.0329, 0.01192, 0.0),
    (690, 0.0227, 0.00821, 0.0),
    (695, 0.01584, 0.005723, 0.0),
    (700, 0.0113592, 0.004102, 0.0),
    (705, 0.00811092, 0.002929, 0.0),
    (710, 0.00579035, 0.002091, 0.0),
    (715, 0.00410946, 0.001484, 0.0),
    (720, 0.00289933, 0.001047, 0.0),
    (725, 0.00204919, 0.00074, 0.0),
    (730, 0.00143997, 0.00052, 0.0),
    (735, 0.000999949, 0.0003611, 0.0),
    (740, 0.000690079, 0.0002492, 0.0),
    (745, 0.000476021, 0.0001719, 0.0),
    (750, 0.000332301, 0.00012, 0.0),
    (755, 0.000234826, 8.48e-05, 0.0),
    (760, 0.000166151, 6e-05, 0.0),
    (765, 0.000117413, 4.24e-05, 0.0),
    (770, 8.30753e-05, 3e-05, 0.0),
    (775, 5.87065e-05, 2.12e-05, 0.0),
    (780, 4.15099e-05, 1.499e-05, 0.0),
    (785, 2.93533e-05, 1.06e-05, 0.0),
    (790, 2.06738e-05, 7.4657e-06, 0.0),
    (795, 1.45598e-05, 5.2578e-06, 0.0),
    (800, 1.0254e-05, 3.7029e-06, 0.0),
    (805, 7.22146e-06, 2.6078e-06, 0.0),
    (810, 5.08587e-06, 1.8366e-06, 0.0),
    (815, 3.58165e-06, 1.2934e-06, 0.0),
    (820, 2.52253e-06, 9.1093e-07, 0.0),
    (825, 1.77651e-06, 6.4153e-07, 0.0),
    (830, 1.25114e-06, 4.5181e-07, 0.0),
)


def _power(x: Tensor, exponent: float) -> Tensor:
    """``x ** exponent`` for positive ``x`` as ``exp2(exponent * log2(x))``.

    The same value to float rounding (relative error ~1e-7 in float32), and two to three times
    faster than ``pow`` on CPUs, where a non-integer ``pow`` is not vectorised as well: it is most
    of the cost of encoding an image to sRGB (benchmarks/bench_shading.py).
    """
    return torch.exp2(torch.log2(x) * exponent)


_DECODE_HIGH_AT_BREAKPOINT = ((SRGB_DECODE_BREAKPOINT + SRGB_OFFSET) / (1.0 + SRGB_OFFSET)
                              ) ** SRGB_GAMMA
"""The power branch of the decode at its breakpoint (where the float32 form adds the two)."""


def srgb_to_linear(srgb: Tensor) -> Tensor:
    """Decode sRGB values to linear light with the exact IEC 61966-2-1 piecewise curve.

    ``linear = srgb / 12.92`` for ``srgb <= 0.04045``, else ``((srgb + 0.055) / 1.055) ** 2.4``.
    Values above 1 follow the power branch; negative values the linear one.

    Args:
        srgb: sRGB-encoded values, any shape, floating point.

    Returns:
        Linear values, same shape, dtype and device.

    Shape:
        any -> same.

    Reference:
        IEC 61966-2-1:1999, Multimedia systems and equipment - Colour measurement and management -
        Part 2-1: Default RGB colour space - sRGB (section 5.2).

    In float32 and narrower types eager, the two branches are taken at the breakpoint ``b`` and
    added, ``low(min(s, b)) + max(0, high(max(s, b)) - high(b))`` (no per-element ``where``,
    which costs more than the power on CPUs): within 3e-9 of the curve (the standard's branches
    miss each other by 2.3e-9 at ``b``), never below the linear branch.

    Example:
        >>> srgb_to_linear(torch.tensor([0.0, 1.0]))
        tensor([0., 1.])
    """
    # Clamping inside the power branch keeps its (unused) gradient finite below the breakpoint.
    high = _power((srgb.clamp_min(SRGB_DECODE_BREAKPOINT) + SRGB_OFFSET) / (1.0 + SRGB_OFFSET),
                  SRGB_GAMMA)
    if srgb.dtype == torch.float64 or is_compiling():
        return torch.where(srgb <= SRGB_DECODE_BREAKPOINT, srgb / SRGB_LINEAR_SLOPE, high)
    low = srgb.clamp_max(SRGB_DECODE_BREAKPOINT) / SRGB_LINEAR_SLOPE
    return high.sub(_DECODE_HIGH_AT_BREAKPOINT).clamp_min_(0.0).add_(low)


def linear_to_srgb(linear: Tensor) -> Tensor:
    """Encode linear light to sRGB, the exact inverse of :func:`srgb_to_linear`.

    Negative values clamp to 0; values above 1 are allowed (no clipping at the top), so callers
    decide when to clip for display.

    Args:
        linear: linear RGB values, any shape, floating point.

    Returns:
        sRGB-encoded values, same shape, dtype and device.

    Shape:
        any -> same.

    Reference:
        IEC 61966-2-1:1999 (section 5.3): ``12.92 * L`` for ``L <= 0.0031308``, else
        ``1.055 * L ** (1 / 2.4) - 0.055``.

    Example:
        >>> linear_to_srgb(torch.tensor([-1.0, 0.0, 0.001])).tolist()
        [0.0, 0.0, 0.01292...]
    """
    linear = linear.clamp_min(0.0)
    low = linear * SRGB_LINEAR_SLOPE
    high = (1.0 + SRGB_OFFSET) * _power(linear.clamp_min(SRGB_ENCODE_BREAKPOINT), 1.0 / SRGB_GAMMA)
    return torch.where(linear <= SRGB_ENCODE_BREAKPOINT, low, high - SRGB_OFFSET)


def linear_to_srgb_clipped(linear: Tensor) -> Tensor:
    """``linear_to_srgb(linear.clamp(0, 1))``: the encoding of a display (or 8-bit) image.

    In float64 exactly that. In float32 and narrower types eager, within 1.7e-6 of it (the gap
    between the standard's two branches at the breakpoint; elsewhere the same values); under
    ``torch.compile`` the power is replaced by a polynomial (:func:`_srgb_encode_polynomial`,
    within 5e-7 of the curve), which inductor fuses into the loop that computes ``linear``.

    Args:
        linear: linear RGB values, any shape, floating point.

    Returns:
        sRGB-encoded values in [0, 1], same shape, dtype and device.

    Shape:
        any -> same.

    Example:
        >>> out = linear_to_srgb_clipped(torch.tensor([-1.0, 0.0, 1.0, 2.0]))
        >>> [round(v, 6) for v in out.tolist()]
        [0.0, 0.0, 1.0, 1.0]
    """
    linear = linear.clamp(0.0, 1.0)
    if linear.dtype == torch.float64:
        return linear_to_srgb(linear)
    if not is_compiling():
        # The smaller of the two branches: a `where` on the breakpoint mask costs more than the
        # power on CPUs (a branch per element). Beyond the breakpoint the linear branch lies
        # above the power branch; before it the power branch, taken at the breakpoint, lies
        # above the linear one except in the last 1.3e-7 below it, where the standard's two
        # branches miss each other by 1.7e-6 and this takes the power branch's value.
        low = linear * SRGB_LINEAR_SLOPE
        high = (1.0 + SRGB_OFFSET) * _power(linear.clamp_min(SRGB_ENCODE_BREAKPOINT),
                                            1.0 / SRGB_GAMMA) - SRGB_OFFSET
        return torch.minimum(low, high)
    high = _srgb_encode_polynomial(linear.clamp_min(SRGB_ENCODE_BREAKPOINT))
    return torch.where(linear <= SRGB_ENCODE_BREAKPOINT, linear * SRGB_LINEAR_SLOPE, high)


# ``1.055 x^(1/2.4) - 0.055`` on [0.0031308, 1] as a degree-6 polynomial in
# ``u = (x^(1/8) - SRGB_POLY_CENTRE) / SRGB_POLY_HALF_WIDTH`` in [-1, 1], where the curve is
# ``1.055 t^(10/3) - 0.055`` of ``t = x^(1/8)`` and smooth. Least squares on 4000 Chebyshev
# nodes in u (float64); the fit is within 2e-8 of the curve, and evaluated in float32 within
# 5e-7 (tests/physics/test_color.py). Coefficients from degree 0 up.
SRGB_POLY_CENTRE = (SRGB_ENCODE_BREAKPOINT ** 0.125 + 1.0) / 2.0
SRGB_POLY_HALF_WIDTH = (1.0 - SRGB_ENCODE_BREAKPOINT ** 0.125) / 2.0
SRGB_POLY_COEFFICIENTS = (0.33725168600196587, 0.45183464810377005, 0.1821639516153432,
                          0.02797838165435506, 0.0008055955849267796, -3.7975610870418284e-05,
                          3.7198975435013243e-06)


def _srgb_encode_polynomial(linear: Tensor) -> Tensor:
    """The power branch of :func:`linear_to_srgb` on [0.0031308, 1], without a power.

    Three square roots and six multiply-adds, all of which ``torch.compile`` fuses into the loop
    that computes ``linear``; ``exp2``/``log2`` cost about three times as much there. Eager, the
    extra passes over memory make it no faster, so :func:`linear_to_srgb_clipped` uses it only
    while compiling. Beyond 1 it does not follow the curve (hence "clipped").
    """
    u = (linear.sqrt().sqrt().sqrt() - SRGB_POLY_CENTRE) * (1.0 / SRGB_POLY_HALF_WIDTH)
    out = u * SRGB_POLY_COEFFICIENTS[-1] + SRGB_POLY_COEFFICIENTS[-2]
    for coefficient in SRGB_POLY_COEFFICIENTS[-3::-1]:
        out = out * u + coefficient
    return out


def luminance(linear_rgb: Tensor, dim: int = -3) -> Tensor:
    """Relative luminance ``Y = 0.2126 R + 0.7152 G + 0.0722 B`` of linear Rec. 709 / sRGB.

    Args:
        linear_rgb: linear RGB with the 3 channels along ``dim``.
        dim: channel dimension; the default ``-3`` fits ``(3,H,W)`` and ``(B,3,H,W)``, use ``-1``
            for ``(...,3)`` colours.

    Returns:
        Luminance with ``dim`` kept at size 1, same dtype and device.

    Shape:
        ``(B,3,H,W) -> (B,1,H,W)``; generally size 3 along ``dim`` -> size 1.

    Reference:
        Rec. ITU-R BT.709-6, item 3.2 (derivation of luminance signal); IEC 61966-2-1:1999.

    Example:
        >>> luminance(torch.ones(2, 3, 4, 5)).shape
        torch.Size([2, 1, 4, 5])
        >>> luminance(torch.tensor([[0.0, 1.0, 0.0]]), dim=-1)
        tensor([[0.7152]])
    """
    weights = constant(REC709_LUMA_WEIGHTS, linear_rgb.dtype, linear_rgb.device)
    shape = [1] * linear_rgb.ndim
    shape[dim] = 3
    return (linear_rgb * weights.view(shape)).sum(dim=dim, keepdim=True)


def _working_dtype(dtype: torch.dtype) -> torch.dtype:
    """float64 stays float64; everything else is computed in (at least) float32."""
    return torch.promote_types(dtype, torch.float32)


def _as_temperature(temperature_k: Tensor | float) -> Tensor:
    if isinstance(temperature_k, Tensor):
        if temperature_k.is_floating_point():
            return temperature_k
        return temperature_k.to(torch.get_default_dtype())
    return torch.tensor(float(temperature_k), dtype=torch.get_default_dtype())


def planck_spectral_radiance(wavelength_um: Tensor, temperature_k: Tensor) -> Tensor:
    """Black-body spectral radiance up to a constant: ``lambda^-5 / (exp(c2 / (lambda T)) - 1)``.

    The first radiation constant is left out: every use here normalises the result.

    Args:
        wavelength_um: wavelengths in micrometres, broadcastable with ``temperature_k``.
        temperature_k: temperatures in kelvin (> 0).

    Returns:
        Relative spectral radiance, the broadcast shape.

    Shape:
        broadcast of the two inputs.

    Reference:
        M. Planck, "Ueber das Gesetz der Energieverteilung im Normalspectrum", Annalen der Physik
        4 (1901); CIE 015:2018 (value of c2).

    Example:
        >>> planck_spectral_radiance(torch.tensor([0.5, 0.6]), torch.tensor([[5000.0]])).shape
        torch.Size([1, 2])
    """
    return wavelength_um.pow(-5) / torch.expm1(PLANCK_C2_UM_K / (wavelength_um * temperature_k))


def blackbody_xyz(temperature_k: Tensor | float) -> Tensor:
    """CIE 1931 XYZ tristimulus of a black body, normalised to ``Y = 1``.

    Planck's law times the CIE 1931 2-degree colour matching functions, integrated by the trapezoid
    rule over the CIE table (360-830 nm, 5 nm steps), the CIE-recommended summation.

    Args:
        temperature_k: temperature(s) in kelvin, a float or a tensor of any shape (> 0; below about
            200 K the float32 exponential overflows and the result is undefined).

    Returns:
        ``(..., 3)`` XYZ with ``Y = 1``; the dtype and device of ``temperature_k`` (float input:
        the default dtype).

    Shape:
        ``(...) -> (..., 3)``.

    Reference:
        CIE 015:2018 Colorimetry, 4th ed., sections 7.1 (tristimulus values) and 11 (tables).

    Example:
        >>> xyz = blackbody_xyz(2856.0)  # CIE illuminant A: (x, y) = (0.44757, 0.40745)
        >>> [round(float(c), 4) for c in xyz[:2] / xyz.sum()]
        [0.4475, 0.4074]
    """
    temperature = _as_temperature(temperature_k)
    work = _working_dtype(temperature.dtype)
    wavelength_um, weights = _cmf_quadrature(work, temperature.device)
    spectrum = planck_spectral_radiance(wavelength_um, temperature.to(work)[..., None])
    xyz = spectrum @ weights
    return (xyz / xyz[..., 1:2]).to(temperature.dtype)


@functools.lru_cache(maxsize=8)
def _cmf_quadrature(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Wavelengths (micrometres) of the CIE table and its colour matching functions times the
    trapezoid weights, ``(N,)`` and ``(N,3)``; built once per dtype and device (as normal tensors
    even when first asked for under ``torch.inference_mode``, so autograd can use them later)."""
    with torch.inference_mode(False), torch.no_grad():
        table = torch.tensor(CIE1931_CMF_5NM, dtype=dtype, device=device)
        wavelength_um = table[:, 0] * 1e-3
        step_um = wavelength_um[1] - wavelength_um[0]
        trapezoid = torch.full_like(wavelength_um, 1.0)
        trapezoid[0] = trapezoid[-1] = 0.5
        return wavelength_um, table[:, 1:] * (trapezoid * step_um)[:, None]


def xyz_to_linear_srgb(xyz: Tensor) -> Tensor:
    """Convert CIE XYZ (D65-relative) to linear sRGB with the IEC 61966-2-1 matrix.

    Args:
        xyz: ``(..., 3)`` tristimulus values.

    Returns:
        ``(..., 3)`` linear sRGB, possibly negative outside the sRGB gamut.

    Shape:
        ``(..., 3) -> (..., 3)``.

    Reference:
        IEC 61966-2-1:1999 with amendment 1 (2003).

    Example:
        >>> xyz_to_linear_srgb(torch.tensor([0.9505, 1.0, 1.0890])).round(decimals=3)
        tensor([1., 1., 1.])
    """
    matrix = torch.tensor(XYZ_TO_LINEAR_SRGB, dtype=xyz.dtype, device=xyz.device)
    return xyz @ matrix.T


def kelvin_to_rgb(temperature_k: Tensor | float, white_balance_k: float | None = None) -> Tensor:
    """Linear sRGB colour of a black body at ``temperature_k``, normalised to luminance 1.

    Planck's law -> CIE 1931 XYZ (:func:`blackbody_xyz`) -> linear sRGB
    (:func:`xyz_to_linear_srgb`). Colours outside the sRGB gamut (blue is negative below about
    1900 K) are clipped at 0 before the luminance normalisation, so the result is a valid light
    colour.

    The sRGB white is D65, which lies slightly off the Planckian locus (on its green side), so a
    black body at 6504 K is not exactly neutral: it is ``(1.043, 0.984, 1.035)``. Pass
    ``white_balance_k`` to render as a camera white-balanced to a black body at that temperature:
    the colour is divided channel-wise (von Kries in linear sRGB) by the colour at
    ``white_balance_k``, which then maps to exactly ``(1, 1, 1)``, and normalised again.

    Args:
        temperature_k: temperature(s) in kelvin, float or tensor of any shape (sensible range
            1000-40000 K).
        white_balance_k: optional neutral temperature in kelvin (for example 6504).

    Returns:
        ``(..., 3)`` linear sRGB with ``luminance(rgb, dim=-1) == 1``; dtype and device of
        ``temperature_k`` (float input: the default dtype).

    Shape:
        ``(...) -> (..., 3)``.

    Reference:
        CIE 015:2018 Colorimetry; IEC 61966-2-1:1999; for the Planckian locus see also
        Kim et al., "Design of advanced color temperature control system for HDTV applications",
        J. Korean Physical Society 41 (2002).

    Example:
        >>> rgb = kelvin_to_rgb(torch.tensor([2700.0, 6504.0]))
        >>> rgb.shape
        torch.Size([2, 3])
        >>> kelvin_to_rgb(6504.0, white_balance_k=6504.0)
        tensor([1., 1., 1.])
    """
    temperature = _as_temperature(temperature_k)
    rgb = xyz_to_linear_srgb(blackbody_xyz(temperature)).clamp_min(0.0)
    if white_balance_k is not None:
        neutral = xyz_to_linear_srgb(blackbody_xyz(temperature.new_tensor(white_balance_k)))
        rgb = rgb / neutral.clamp_min(0.0)
    return rgb / luminance(rgb, dim=-1)


@overload
def kelvin_to_mired(temperature_k: float) -> float: ...


@overload
def kelvin_to_mired(temperature_k: Tensor) -> Tensor: ...


def kelvin_to_mired(temperature_k: Tensor | float) -> Tensor | float:
    """Micro reciprocal degrees: ``mired = 1e6 / K`` (equal mired steps look like equal shifts).

    Args:
        temperature_k: colour temperature in kelvin, float or tensor.

    Returns:
        The same type, in mired.

    Shape:
        any -> same.

    Reference:
        I. G. Priest, "A proposed scale for use in specifying the chromaticity of incandescent
        illuminants and various phases of daylight", JOSA 23 (1933).

    Example:
        >>> kelvin_to_mired(5000.0)
        200.0
    """
    return MIRED_PER_INVERSE_KELVIN / temperature_k


@overload
def mired_to_kelvin(mired: float) -> float: ...


@overload
def mired_to_kelvin(mired: Tensor) -> Tensor: ...


def mired_to_kelvin(mired: Tensor | float) -> Tensor | float:
    """Inverse of :func:`kelvin_to_mired`: ``K = 1e6 / mired``.

    Args:
        mired: micro reciprocal degrees, float or tensor.

    Returns:
        The same type, in kelvin.

    Shape:
        any -> same.

    Example:
        >>> mired_to_kelvin(250.0)
        4000.0
    """
    return MIRED_PER_INVERSE_KELVIN / mired


@overload
def stops_to_scale(stops: float) -> float: ...


@overload
def stops_to_scale(stops: Tensor) -> Tensor: ...


def stops_to_scale(stops: Tensor | float) -> Tensor | float:
    """Linear scale of an exposure change in photographic stops: ``2 ** stops``.

    Args:
        stops: exposure change (EV), float or tensor; +1 doubles the light.

    Returns:
        The same type, the multiplicative factor on linear light.

    Shape:
        any -> same.

    Reference:
        ISO 2720:1974 (exposure value, one EV step is a factor 2).

    Example:
        >>> stops_to_scale(-2.0)
        0.25
    """
    return 2.0**stops


def apply_exposure(linear: Tensor, stops: Tensor | float) -> Tensor:
    """Scale linear light by ``2 ** stops``.

    Args:
        linear: linear RGB (or shading), for example ``(B,C,H,W)``.
        stops: a float, a ``(B,)`` tensor (one value per batch element, reshaped to broadcast over
            the remaining dims) or a tensor broadcastable to ``linear``.

    Returns:
        Scaled linear values, the dtype and device of ``linear``.

    Shape:
        ``(B,C,H,W), (B,) -> (B,C,H,W)``.

    Example:
        >>> apply_exposure(torch.ones(2, 3, 1, 1), torch.tensor([1.0, -1.0])).flatten().tolist()
        [2.0, 2.0, 2.0, 0.5, 0.5, 0.5]
    """
    if not isinstance(stops, Tensor):
        return linear * stops_to_scale(float(stops))
    scale = stops_to_scale(stops).to(dtype=linear.dtype, device=linear.device)
    if scale.ndim == 1 and linear.ndim > 1 and scale.shape[0] == linear.shape[0]:
        scale = scale.reshape(-1, *([1] * (linear.ndim - 1)))
    return linear * scale
