"""Procedural materials: albedo, roughness and F0 from surface coordinates.

Every texture is a pure function of metric surface coordinates ``(u, v)`` (metres, see
:mod:`physlit_aug.scenes.render` for how faces map to them) and a per-object seed, so albedo edges
(planks, stripes, grout, frames) fall where shading edges do not. Inputs are flat ``(N,)`` sample
lists of one material kind; colours are channel-first ``(3,N)`` linear RGB.

Thin features are box-filtered over the pixel footprint ``f`` (metres per pixel) so they fade to
their average instead of aliasing: a pulse train of period 1 and duty ``a`` has the running
integral ``F(x) = floor(x) a + min(frac(x), a)``, and its mean over ``[x - w/2, x + w/2]`` is
``(F(x + w/2) - F(x - w/2)) / w`` (the analytic box filter of Heckbert 1986, "Filtering by
repeated integration"; used for procedural stripes by Apodaca & Gritz, "Advanced RenderMan",
2000, ch. 11). Per-texel randomness (plank and tile tones, fabric grain) comes from an integer
lattice hash; smooth mottling from a sum of a few plane waves of random direction
(:func:`sine_noise`).

Material kinds (``physlit_aug.scenes.layout``) and their ``params`` vector:

===========  ====================================================================================
kind         params
===========  ====================================================================================
PAINT        ``(noise_amplitude, -, -, -)``: flat colour with low-frequency mottling
WOOD         ``(swap_uv, board_length_m, -, -)``; ``scale`` = plank width
STRIPES      ``(duty, pinstripe, -, -)``; ``scale`` = period (vertical stripes, along ``u``)
TILES        ``(grout_width_m, checker, -, -)``; ``scale`` = tile size; ``color_b`` = grout
FABRIC       ``(pattern_strength, stripes_only, -, -)``; ``scale`` = plaid period
DOTS         ``(radius_fraction, diamond, -, -)``; ``scale`` = period (staggered rows)
WINDOW_PANE  ``(width_m, height_m, frame_width_m, mullions 0|1|2)``; ``color_b`` = frame
PAINTING     ``(width_m, height_m, frame_width_m, -)``; an abstract landscape in a dark frame
===========  ====================================================================================
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from physlit_aug.scenes.layout import (
    DOTS,
    FABRIC,
    PAINT,
    PAINTING,
    STRIPES,
    TILES,
    WINDOW_PANE,
    WOOD,
)

HASH_MASK = 0xFFFFFFFF
HASH_BITS = 24
MIN_FILTER_WIDTH = 1e-4
PLANK_GAP_M = 0.003
GRAIN_PERIOD_M = 0.025
GAP_DARKENING = 0.45
FRAME_DARKENING = 0.3
WEAVE_PER_M = 250.0
"""Fabric weave cells per metre (a grain finer than a pixel at room scale)."""


def hash_uniform(ix: Tensor, iy: Tensor, seed: Tensor, dtype: torch.dtype) -> Tensor:
    """Deterministic pseudo-random values in ``[0, 1)`` from integer lattice coordinates.

    A multiply-xorshift integer hash in the style of Wellons' "lowbias32" (2018), kept within 32
    bits after every product (multipliers below 2**31) so int64 arithmetic never overflows.

    Shape:
        broadcastable long tensors -> float tensor of their broadcast shape.

    Example:
        >>> h = hash_uniform(torch.arange(4), torch.zeros(4, dtype=torch.long),
        ...                  torch.zeros(4, dtype=torch.long), torch.float32)
        >>> h.shape, bool(((h >= 0) & (h < 1)).all())
        (torch.Size([4]), True)
    """
    h = (ix * 374761393 + iy * 668265263 + seed) & HASH_MASK
    h = ((h ^ (h >> 15)) * 2146121005) & HASH_MASK
    h = (h ^ (h >> 13)) & (2**HASH_BITS - 1)
    return h.to(dtype).mul_(1.0 / 2**HASH_BITS)


WAVE_FREQUENCIES = (1.0, 1.93, 3.41)
"""Spatial frequencies (cycles per unit) of the waves of :func:`sine_noise`."""


def object_waves(seed: Tensor, dtype: torch.dtype) -> Tensor:
    """Per-object random wave directions and phases for :func:`sine_noise`.

    Returns:
        ``(O, 3 * len(WAVE_FREQUENCIES))``: ``cos(theta), sin(theta), phase`` per wave.

    Example:
        >>> object_waves(torch.arange(4), torch.float32).shape
        torch.Size([4, 9])
    """
    waves = []
    for i in range(len(WAVE_FREQUENCIES)):
        theta = 2 * math.pi * hash_uniform(seed, torch.full_like(seed, 2 * i + 1), seed, dtype)
        phase = hash_uniform(seed, torch.full_like(seed, 2 * i + 2), seed, dtype)
        waves += [torch.cos(theta), torch.sin(theta), phase]
    return torch.stack(waves, dim=1)


def sine_noise(u: Tensor, v: Tensor, waves: Tensor) -> Tensor:
    """Cheap smooth noise in ``[0, 1]``: the mean of a few plane waves of random direction.

    ``n = 1/2 + 1/(2 K) sum_k sin(2 pi (f_k (cos t_k u + sin t_k v) + phi_k))`` with the
    per-object ``(t_k, phi_k)`` of :func:`object_waves` (a sum of sinusoids, the "spectral"
    texture synthesis of Schachter 1980, "Long crested wave models").

    Shape:
        ``(N,), (N,), (3K, N) -> (N,)``.

    Example:
        >>> waves = object_waves(torch.zeros(6, dtype=torch.long), torch.float32).T
        >>> n = sine_noise(torch.rand(6), torch.rand(6), waves)
        >>> bool(((n >= 0) & (n <= 1)).all())
        True
    """
    total = torch.zeros_like(u)
    for i, frequency in enumerate(WAVE_FREQUENCIES):
        c, s, phase = waves[3 * i], waves[3 * i + 1], waves[3 * i + 2]
        total += torch.sin((c * u + s * v).mul_(frequency).add_(phase).mul_(2 * math.pi))
    return total.mul_(0.5 / len(WAVE_FREQUENCIES)).add_(0.5)


def filtered_pulse(x: Tensor, duty: Tensor | float, width: Tensor) -> Tensor:
    """Mean over ``[x - w/2, x + w/2]`` of the unit-period pulse train ``frac(x) < duty``.

    Shape:
        broadcastable -> broadcast shape; values in ``[0, 1]``.

    Example:
        >>> float(filtered_pulse(torch.tensor(0.25), 0.5, torch.tensor(1e-4)))
        1.0
        >>> round(float(filtered_pulse(torch.tensor(0.3), 0.5, torch.tensor(4.0))), 6)
        0.5
    """
    w = width.clamp_min(MIN_FILTER_WIDTH)

    def integral(t: Tensor) -> Tensor:
        whole = torch.floor(t)
        return whole * duty + torch.minimum(t - whole, torch.as_tensor(duty, dtype=t.dtype))

    return ((integral(x + w / 2) - integral(x - w / 2)) / w).clamp(0.0, 1.0)


class MaterialRows(NamedTuple):
    """Material parameters of ``N`` surface samples, one row (or 3) per parameter."""

    color_a: Tensor  # (3,N) main linear albedo
    color_b: Tensor  # (3,N) secondary albedo (grain, stripes, grout, frame)
    scale: Tensor  # (N,) pattern scale in metres
    rough_a: Tensor  # (N,) roughness of the main part
    rough_b: Tensor  # (N,) roughness of the secondary part
    params: Tensor  # (4,N) kind-specific parameters (module docstring)
    waves: Tensor  # (9,N) sine-noise waves (object_waves)
    seed: Tensor  # (N,) long noise seed


TABLE_ROWS = 25
"""Float rows of a material table: colour a (3), colour b (3), scale, roughness (2), F0 (3),
params (4), waves (9)."""


def material_table(color_a: Tensor, color_b: Tensor, scale: Tensor, roughness: Tensor,
                   f0: Tensor, params: Tensor, seed: Tensor) -> Tensor:
    """Pack per-object material parameters into one ``(TABLE_ROWS, O)`` float table.

    Args:
        color_a, color_b: ``(O,3)``; scale: ``(O,)``; roughness: ``(O,2)``; f0: ``(O,3)``;
        params: ``(O,4)``; seed: ``(O,)`` long (for the sine-noise waves).

    Example:
        >>> o = 2
        >>> material_table(torch.ones(o, 3), torch.ones(o, 3), torch.ones(o), torch.ones(o, 2),
        ...                torch.ones(o, 3), torch.ones(o, 4), torch.zeros(o, dtype=torch.long)
        ...                ).shape
        torch.Size([25, 2])
    """
    waves = object_waves(seed, color_a.dtype)
    return torch.cat([color_a, color_b, scale[:, None], roughness, f0, params, waves], dim=1).T


def _rows(table: Tensor, seed: Tensor) -> MaterialRows:
    return MaterialRows(color_a=table[0:3], color_b=table[3:6], scale=table[6],
                        rough_a=table[7], rough_b=table[8], params=table[12:16],
                        waves=table[16:25], seed=seed)


def _lerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    """``a + (b - a) t`` for ``(3,N)`` colours and ``(N,)`` weights."""
    return a + (b - a) * t


def _mix_roughness(m: MaterialRows, t: Tensor) -> Tensor:
    return m.rough_a + (m.rough_b - m.rough_a) * t


def paint(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows) -> tuple[Tensor, Tensor]:
    """Flat paint with low-frequency mottling: ``a (1 + amp (2 n - 1))``.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    amplitude = m.params[0]
    n = sine_noise(u * 1.5, v * 1.5, m.waves)
    albedo = m.color_a * (1.0 + amplitude * (2.0 * n - 1.0))
    return albedo, m.rough_a + 0.05 * (2.0 * n - 1.0) * (amplitude > 0)


def wood_planks(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows
                ) -> tuple[Tensor, Tensor]:
    """Planks along ``u`` (``v`` if ``params[0]``): staggered boards of random tone, warped grain
    lines and dark gaps.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    swap = m.params[0] > 0.5
    u, v = torch.where(swap, v, u), torch.where(swap, u, v)
    plank_width, board_length = m.scale, m.params[1]
    across = v / plank_width
    row = torch.floor(across)
    row_long = row.long()
    offset = hash_uniform(row_long, torch.zeros_like(row_long), m.seed, u.dtype) * board_length
    along = (u + offset) / board_length
    board = torch.floor(along)
    tone = hash_uniform(row_long, board.long(), m.seed + 1, u.dtype)
    warp = sine_noise(u * 0.8 + board * 13.1, across * 3.0, m.waves)
    grain_strength = (1.0 - footprint / GRAIN_PERIOD_M).clamp(0.0, 1.0)
    grain = (0.5 + 0.5 * torch.sin((v + 0.06 * warp) * (2 * math.pi / GRAIN_PERIOD_M))) ** 3
    mix = (0.15 + 0.55 * tone + 0.35 * grain * grain_strength).clamp(0.0, 1.0)
    # Gaps: pulses of width PLANK_GAP_M at the start of each plank and of each board.
    gap_across = filtered_pulse(across, PLANK_GAP_M / plank_width, footprint / plank_width)
    gap_along = filtered_pulse(along, PLANK_GAP_M / board_length, footprint / board_length)
    gap = 1.0 - (1.0 - gap_across) * (1.0 - gap_along)
    albedo = _lerp(m.color_a, m.color_b, mix) * (1.0 - (1.0 - GAP_DARKENING) * gap)
    return albedo, _mix_roughness(m, gap) + 0.04 * (tone - 0.5)


def stripes(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows) -> tuple[Tensor, Tensor]:
    """Vertical wallpaper stripes (``color_b`` for the duty part) with optional pinstripes.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    duty, pinstripe = m.params[0], m.params[1]
    x = u / m.scale
    width = footprint / m.scale
    band = filtered_pulse(x, duty, width)
    pin = filtered_pulse(x - duty - (1.0 - duty) / 2.0, 0.04, width) * pinstripe
    albedo = _lerp(m.color_a, m.color_b, band)
    albedo = _lerp(albedo, 0.4 * (m.color_a + m.color_b), pin * 0.8)
    paper = sine_noise(u * 4.0, v * 4.0, m.waves)
    return albedo * (1.0 + 0.04 * (2.0 * paper - 1.0)), _mix_roughness(m, band)


def tiles(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows) -> tuple[Tensor, Tensor]:
    """Square tiles with per-tile tone variation, optional checkerboard, grout lines.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    grout_width, checker = m.params[0], m.params[1]
    x, y = u / m.scale, v / m.scale
    ix, iy = torch.floor(x), torch.floor(y)
    tone = hash_uniform(ix.long(), iy.long(), m.seed, u.dtype)
    odd = torch.remainder(ix + iy, 2.0) * checker
    face = _lerp(m.color_a, m.color_b, odd) * (0.92 + 0.16 * tone)
    grout_colour = torch.where(checker > 0, 0.3 * (m.color_a + m.color_b), m.color_b)
    duty = grout_width / m.scale
    width = footprint / m.scale
    grout = 1.0 - (1.0 - filtered_pulse(x, duty, width)) * (1.0 - filtered_pulse(y, duty, width))
    return _lerp(face, grout_colour, grout), _mix_roughness(m, grout)


def fabric(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows) -> tuple[Tensor, Tensor]:
    """Woven fabric: plaid or stripes of ``color_b`` over ``color_a`` with a fine weave grain.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    strength, stripes_only = m.params[0], m.params[1]
    width = footprint / m.scale
    across = filtered_pulse(u / m.scale, 0.3, width)
    along = filtered_pulse(v / m.scale, 0.3, width)
    pattern = torch.where(stripes_only > 0, across, 0.5 * (across + along))
    weave = hash_uniform(torch.floor(u * WEAVE_PER_M).long(), torch.floor(v * WEAVE_PER_M).long(),
                         m.seed, u.dtype)
    albedo = _lerp(m.color_a, m.color_b, strength * pattern) * (1.0 + 0.08 * (2.0 * weave - 1.0))
    return albedo, m.rough_a


def dots(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows) -> tuple[Tensor, Tensor]:
    """Staggered dots or diamonds of ``color_b`` on ``color_a`` (patterned wallpaper).

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    radius, diamond = m.params[0], m.params[1]
    y = v / m.scale
    row = torch.floor(y)
    x = u / m.scale + 0.5 * torch.remainder(row, 2.0)
    fx, fy = x - torch.floor(x) - 0.5, y - row - 0.5
    distance = torch.where(diamond > 0, fx.abs() + fy.abs(), torch.sqrt(fx * fx + fy * fy))
    width = (footprint / m.scale).clamp_min(MIN_FILTER_WIDTH)
    cover = ((radius - distance) / width + 0.5).clamp(0.0, 1.0)
    paper = sine_noise(u * 4.0, v * 4.0, m.waves)
    albedo = _lerp(m.color_a, m.color_b, cover) * (1.0 + 0.04 * (2.0 * paper - 1.0))
    return albedo, _mix_roughness(m, cover)


def _inside_band(distance: Tensor, half_width: Tensor, footprint: Tensor) -> Tensor:
    """Box-filtered coverage of the band ``|distance| < half_width``."""
    width = footprint.clamp_min(MIN_FILTER_WIDTH)
    return ((half_width - distance.abs()) / width + 0.5).clamp(0.0, 1.0)


def window_pane(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows
                ) -> tuple[Tensor, Tensor]:
    """Glazing (``color_a``, glossy) in a frame with 0, 1 (vertical) or 2 (cross) mullions.

    ``(u, v)`` are relative to the window's lower-left corner.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    width, height, frame, mullions = m.params
    border = torch.minimum(torch.minimum(u, width - u), torch.minimum(v, height - v))
    frame_cover = ((frame - border) / footprint.clamp_min(MIN_FILTER_WIDTH) + 0.5).clamp(0, 1)
    bar = 0.35 * frame
    vertical = _inside_band(u - width / 2, bar, footprint) * (mullions >= 1)
    horizontal = _inside_band(v - 0.62 * height, bar, footprint) * (mullions >= 2)
    cover = torch.maximum(frame_cover, torch.maximum(vertical, horizontal))
    return _lerp(m.color_a, m.color_b, cover), _mix_roughness(m, cover)


def painting(u: Tensor, v: Tensor, footprint: Tensor, m: MaterialRows) -> tuple[Tensor, Tensor]:
    """A framed abstract landscape: a sky band over a darker ground, with painted swirls.

    Returns:
        ``(albedo (3,N), roughness (N,))``.
    """
    width, height, frame = m.params[0], m.params[1], m.params[2]
    border = torch.minimum(torch.minimum(u, width - u), torch.minimum(v, height - v))
    frame_cover = ((frame - border) / footprint.clamp_min(MIN_FILTER_WIDTH) + 0.5).clamp(0, 1)
    swirl = sine_noise(u * 5.0, v * 5.0, m.waves)
    horizon = 0.45 * height + 0.12 * height * (swirl - 0.5)
    ground = ((horizon - v) / footprint.clamp_min(MIN_FILTER_WIDTH) + 0.5).clamp(0, 1)
    sky = _lerp(m.color_b, m.color_b * 0.6 + 0.4, swirl)
    land = _lerp(m.color_a * 0.5, m.color_a, swirl)
    canvas = _lerp(sky, land, ground)
    return _lerp(canvas, m.color_b * FRAME_DARKENING, frame_cover), _mix_roughness(m, frame_cover)


TEXTURES = {PAINT: paint, WOOD: wood_planks, STRIPES: stripes, TILES: tiles, FABRIC: fabric,
            DOTS: dots, WINDOW_PANE: window_pane, PAINTING: painting}
"""Material kind -> texture function ``(u, v, footprint, rows) -> (albedo, roughness)``."""


def surface_materials(object_index: Tensor, u: Tensor, v: Tensor, footprint: Tensor,
                      kind: Tensor, table: Tensor, seed: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Albedo, roughness and F0 of a flat list of surface samples of mixed materials.

    Materials come as a packed table with one column per object (:func:`material_table`);
    each sample names its column. Each kind is evaluated on its own samples only (one
    vectorised call per kind present); unknown kinds render as paint.

    Args:
        object_index: ``(N,)`` long column of each sample in the table.
        u, v: ``(N,)`` surface coordinates in metres.
        footprint: ``(N,)`` pixel footprint on the surface in metres (for filtering).
        kind: ``(O,)`` long material kinds.
        table: ``(TABLE_ROWS, O)`` packed parameters.
        seed: ``(O,)`` long noise seeds.

    Returns:
        ``(albedo (3,N) in [0,1], roughness (N,) in [0,1], f0 (3,N))``.

    Example:
        >>> from physlit_aug.scenes.layout import PAINT
        >>> table = material_table(torch.full((1, 3), 0.5), torch.full((1, 3), 0.2),
        ...                        torch.ones(1), torch.full((1, 2), 0.8),
        ...                        torch.full((1, 3), 0.04), torch.zeros(1, 4),
        ...                        torch.zeros(1, dtype=torch.long))
        >>> n = 5
        >>> albedo, rough, f0 = surface_materials(
        ...     torch.zeros(n, dtype=torch.long), torch.rand(n), torch.rand(n),
        ...     torch.full((n,), 0.01), torch.tensor([PAINT]), table,
        ...     torch.zeros(1, dtype=torch.long))
        >>> albedo.shape, float(albedo.max()), round(float(rough.min()), 6), f0.shape
        (torch.Size([3, 5]), 0.5, 0.8, torch.Size([3, 5]))
    """
    samples = object_index.shape[0]
    out = u.new_empty(4, samples)  # albedo rows 0-2, roughness row 3
    coordinates = torch.stack([u, v, footprint])
    sample_kind = kind.index_select(0, object_index)
    counts = torch.bincount(sample_kind, minlength=len(TEXTURES)).tolist()
    for k, count in enumerate(counts):
        if count == 0:
            continue
        index = (sample_kind == k).nonzero().squeeze(1)
        columns = object_index.index_select(0, index)
        uk, vk, fk = coordinates.index_select(1, index)
        rows = _rows(table.index_select(1, columns), seed.index_select(0, columns))
        albedo, rough = TEXTURES.get(k, paint)(uk, vk, fk, rows)
        out.index_copy_(1, index, torch.cat([albedo, rough[None]]))
    f0 = table[9:12].index_select(1, object_index)
    return out[:3].clamp_(0.0, 1.0), out[3].clamp_(0.0, 1.0), f0
