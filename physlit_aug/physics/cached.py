"""Cached relighting: precompute what does not depend on the lighting, then re-shade cheaply.

The ratio form of :func:`physlit_aug.physics.shading.relight_linear` factors as

    I' = Q * S' + R + specular',   Q = t D / S + (1 - t) albedo,   R = (1 - t)(D - albedo S)

with ``D = I - specular`` and ``t = S / (S + floor)``, so the image, its old shading and its
albedo collapse into two cached maps: ``Q`` (an "effective albedo") and ``R`` (what the additive
form keeps in dark regions). Everything else is rewritten in terms of per-pixel scalars, so that
the per-lighting work is a few single-channel passes over ``(B, lights, H*W)`` plus three small
matrix products:

* SH irradiance is linear in the coefficients: ``E_sh = Y(n) @ (A_l L_lm)`` with the basis
  ``Y(n)`` cached (Ramamoorthi & Hanrahan 2001).
* For a point light at ``p`` and a surface point ``x`` with normal ``n``, ``n.(p - x) = n.p - n.x``
  and ``|p - x|^2 = |p|^2 - 2 p.x + |x|^2``: the per-pixel products ``n.p`` and ``p.x`` are matrix
  products, ``n.x`` and ``|x|^2`` are cached. With ``v = -x/|x|`` also ``l.v``, and the half
  vector follows from ``|l + v|^2 = 2 + 2 l.v``: ``n.h = (n.l + n.v)/|l+v|``,
  ``v.h = (1 + l.v)/|l+v|``.
* Cook-Torrance with separable Smith masking:
  ``f (n.l) E = D(n.h) G1(n.l) F(v.h) E G1(n.v)/(4 n.v)`` (Walter et al. 2007; Schlick 1994).
  The last factor is cached; with Schlick's ``F = f0 + (1 - f0) w`` the colour sum is
  ``f0 (P - W) + W`` with ``P = sum_k lobe_k c_k`` and ``W = sum_k lobe_k w_k c_k``, two matrix
  products over the lights.

The result equals the reference path (tested in float64 to 1e-9).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from physlit_aug.physics.brdf import MIN_ROUGHNESS
from physlit_aug.physics.color import linear_to_srgb_clipped
from physlit_aug.physics.compiling import constant, mark_dynamic_dims, size_oblivious
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import Lighting, with_light_slots
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import SH_BAND, SH_ZONAL_A, sh_basis, sh_basis_terms
from physlit_aug.physics.shading import EPS, ratio_trust, unclipped_diffuse
from physlit_aug.physics.shadows import screen_space_visibility
from physlit_aug.physics.vectors import length


@dataclass(frozen=True)
class PreparedRelight:
    """Lighting-independent buffers of a batch of images, flattened to ``(B, C, H*W)``.

    ``basis`` holds ``Y(n)`` (9), ``normals``/``points`` (3), ``n_dot_x``, ``x_norm2``,
    ``inv_x_norm`` (1); ``effective_albedo`` ``Q`` and ``kept`` ``R`` (3). Glossy scenes add
    ``n_dot_v``, ``alpha2`` (GGX ``alpha^2``), ``view_term`` ``G1(n.v)/(4 n.v)`` (1) and ``f0`` (3).
    """

    height: int
    width: int
    basis: Tensor
    normals: Tensor
    points: Tensor
    n_dot_x: Tensor
    x_norm2: Tensor
    inv_x_norm: Tensor
    effective_albedo: Tensor
    kept: Tensor
    n_dot_v: Tensor | None = None
    alpha2: Tensor | None = None
    view_term: Tensor | None = None
    f0: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.basis.shape[0])


def _flat(x: Tensor) -> Tensor:
    """``(B,C,H,W) -> (B,C,H*W)``; pixels stay innermost so broadcasts over lights vectorise."""
    return x.flatten(2).contiguous()


def prepare_relight(image_linear: Tensor, scene: SceneEstimate,
                    basis: Tensor | None = None) -> PreparedRelight:
    """Precompute the lighting-independent part of relighting ``image_linear``.

    Args:
        image_linear: the image in linear RGB, ``(B,3,H,W)``.
        scene: its estimate (shading explains the image; specular, if present, is removed first).
        basis: ``sh_basis(normals.flatten(2), dim=1)`` ``(B,9,H*W)`` of ``scene``, if already
            computed (kept as the buffer, not copied).

    Returns:
        A :class:`PreparedRelight` for :func:`relight_prepared`.
    """
    _, _, height, width = scene.normals.shape
    points = depth_to_points(scene.depth, scene.K)
    diffuse = image_linear
    if scene.specular is not None:
        diffuse = (diffuse - scene.specular).clamp_min(0.0)
    old = scene.shading
    diffuse = unclipped_diffuse(diffuse, image_linear, scene.albedo, old)
    # Per-pixel scalars first (one channel), then two fused passes per three-channel map.
    trust = ratio_trust(old)
    distrust = 1.0 - trust
    effective_albedo = torch.addcmul(scene.albedo * distrust, diffuse, trust / old.clamp_min(EPS))
    kept = torch.addcmul(diffuse, scene.albedo, old, value=-1.0).mul_(distrust)
    view = _view_buffers(scene.normals, points)
    n_dot_x, inv_x_norm = view["n_dot_x"], view["inv_x_norm"]
    glossy: dict[str, Tensor] = {}
    if scene.roughness is not None and scene.f0 is not None:
        n_dot_v = -n_dot_x * inv_x_norm
        alpha2 = _flat(scene.roughness.clamp_min(MIN_ROUGHNESS)) ** 4
        cos_v = n_dot_v.clamp_min(EPS)
        g1_v = 2.0 * cos_v / (cos_v + torch.sqrt(alpha2 + (1.0 - alpha2) * cos_v * cos_v))
        glossy = dict(n_dot_v=n_dot_v, alpha2=alpha2, f0=_flat(scene.f0),
                      view_term=torch.where(n_dot_v > 0.0, g1_v / (4.0 * cos_v),
                                            torch.zeros_like(cos_v)))
    if basis is None:
        basis = sh_basis(view["normals"], dim=1)  # (B,9,HW), channel-first
    return PreparedRelight(height=height, width=width, basis=basis, **view,
                           effective_albedo=_flat(effective_albedo), kept=_flat(kept), **glossy)


def _view_buffers(normals: Tensor, points: Tensor) -> dict[str, Tensor]:
    """The flattened normals and points ``(B,3,H,W)`` of a view with ``n.x``, ``|x|^2`` and
    ``1/|x|``: the :class:`PreparedRelight` fields every lighting needs."""
    normals, points = _flat(normals), _flat(points)
    x_norm2 = (points * points).sum(dim=1, keepdim=True)
    return dict(normals=normals, points=points, x_norm2=x_norm2,
                inv_x_norm=torch.rsqrt(x_norm2.clamp_min(EPS * EPS)),
                n_dot_x=(normals * points).sum(dim=1, keepdim=True))


def prepare_diffuse(normals: Tensor, points: Tensor, albedo: Tensor) -> PreparedRelight:
    """Buffers for the diffuse radiance ``albedo * S(L)`` of a view under any lighting ``L``
    (nothing kept, no specular): :func:`relight_prepared` then equals
    ``albedo * diffuse_shading(normals, L, points)``, at the cost of the cached path.

    Args:
        normals, points, albedo: ``(B,3,H,W)`` unit normals, camera-frame points, reflectance.
    """
    _, _, height, width = normals.shape
    view = _view_buffers(normals, points)
    return PreparedRelight(height=height, width=width, basis=sh_basis(view["normals"], dim=1),
                           **view, effective_albedo=_flat(albedo),
                           kept=torch.zeros_like(view["points"]))


def _zonal_scaled(sh: Tensor) -> Tensor:
    """``A_l L_lm / pi``: SH coefficients that give shading ``E / pi`` against the basis."""
    return sh * zonal_factors(sh.dtype, sh.device)[None, :, None]


_ZONAL_FACTORS = tuple(SH_ZONAL_A[band] / math.pi for band in SH_BAND)


def zonal_factors(dtype: torch.dtype, device: torch.device) -> Tensor:
    """``A_l / pi`` per coefficient ``(9,)`` (shading from radiance), a kept constant
    (:func:`~physlit_aug.physics.compiling.constant`)."""
    return constant(_ZONAL_FACTORS, dtype, device)


def _lamp_terms(x_norm2: Tensor, n_dot_x: Tensor, inv_x_norm: Tensor, p_norm2: Tensor,
                p_dot_x: Tensor, n_dot_p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``n.l``, ``l.v`` and ``1/|p - x|^2`` of lamps at ``p`` from ``|p|^2``, ``p.x`` and ``n.p``.

    Elementwise; ``|x|^2``, ``n.x`` and ``1/|x|`` are the surface point's.
    """
    inv_dist = torch.rsqrt((p_norm2 - 2.0 * p_dot_x + x_norm2).clamp_min(EPS))
    return ((n_dot_p - n_dot_x) * inv_dist, (x_norm2 - p_dot_x) * inv_dist * inv_x_norm,
            inv_dist * inv_dist)


def _light_geometry(prepared: PreparedRelight, lighting: Lighting
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """Per light and pixel: ``n.l``, ``l.v``, scalar irradiance factor, and the light colours.

    Shapes ``(B,K,HW)``, ``(B,K,HW)``, ``(B,K,HW)``, ``(B,K,3)``; None without discrete lights.
    """
    n_dot_l, l_dot_v, scale, colours = [], [], [], []
    dtype = prepared.points.dtype
    if lighting.point_lights is not None and lighting.point_lights.count > 0:
        position = lighting.point_lights.position.to(dtype)
        p_dot_x = torch.bmm(position, prepared.points)
        n_dot_p = torch.bmm(position, prepared.normals)
        p_norm2 = (position * position).sum(dim=-1)[:, :, None]
        lamp_n_dot_l, lamp_l_dot_v, lamp_scale = _lamp_terms(
            prepared.x_norm2, prepared.n_dot_x, prepared.inv_x_norm, p_norm2, p_dot_x, n_dot_p)
        n_dot_l.append(lamp_n_dot_l)
        l_dot_v.append(lamp_l_dot_v)
        scale.append(lamp_scale)
        colours.append(lighting.point_lights.intensity.to(dtype))
    if lighting.directional_lights is not None and lighting.directional_lights.count > 0:
        direction = lighting.directional_lights.direction.to(dtype)
        n_dot_l.append(torch.bmm(direction, prepared.normals))
        l_dot_v.append(-torch.bmm(direction, prepared.points) * prepared.inv_x_norm)
        scale.append(torch.ones_like(n_dot_l[-1]))
        colours.append(lighting.directional_lights.irradiance.to(dtype))
    if not colours:
        return None
    return torch.cat(n_dot_l, 1), torch.cat(l_dot_v, 1), torch.cat(scale, 1), torch.cat(colours, 1)


def _specular_lobe(alpha2: Tensor, n_dot_v: Tensor, view_term: Tensor, n_dot_l: Tensor,
                   l_dot_v: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    """Cook-Torrance lobe ``D G1(n.l) G1(n.v) E / (4 n.v)`` and Schlick's ``(1 - v.h)^5``.

    Elementwise: the per-pixel maps (``alpha2``, ``n.v``, ``view_term``) broadcast against the
    per-light ones (all lights at once ``(B,K,HW)``, or one light).
    """
    inv_half = torch.rsqrt((2.0 + 2.0 * l_dot_v).clamp_min(EPS * EPS))
    n_dot_h = (n_dot_l + n_dot_v) * inv_half
    v_dot_h = ((1.0 + l_dot_v) * inv_half).clamp(0.0, 1.0)
    cos_h = n_dot_h.clamp(0.0, 1.0)
    denominator = cos_h * cos_h * (alpha2 - 1.0) + 1.0
    cos_l = n_dot_l.clamp_min(EPS)
    # D = alpha2 / (pi den^2) and G1(n.l) = 2 cos_l / (cos_l + sqrt(...)), one division for both;
    # (n.l) cancels against the 1/(4 n.l n.v) of the BRDF: the lobe takes `scale`.
    lobe = (2.0 / math.pi) * alpha2 * cos_l * view_term * scale / (
        denominator * denominator
        * (cos_l + torch.sqrt(alpha2 + (1.0 - alpha2) * cos_l * cos_l)))
    lobe = torch.where((n_dot_l > 0.0) & (n_dot_h > 0.0), lobe, torch.zeros_like(lobe))
    rest = 1.0 - v_dot_h
    rest2 = rest * rest
    return lobe, rest2 * rest2 * rest


def relight_prepared(prepared: PreparedRelight, lighting: Lighting,
                     visibility: Tensor | None = None) -> Tensor:
    """Linear relit radiance from cached buffers; equals ``shading.relight_linear``.

    Args:
        prepared: output of :func:`prepare_relight`.
        lighting: target lighting with the same batch size.
        visibility: optional per-light visibility ``(B,N+M,H,W)``, point lights first.

    Returns:
        ``(B,3,H,W)`` linear radiance.
    """
    batch, height, width = prepared.batch_size, prepared.height, prepared.width
    dtype = prepared.basis.dtype
    # (B,3,9) @ (B,9,HW): the SH part of the shading, channel-first.
    shading = torch.bmm(_zonal_scaled(lighting.sh.to(dtype)).transpose(1, 2), prepared.basis)
    geometry = _light_geometry(prepared, lighting)
    lobe = grazing = colours_t = None
    if geometry is not None:
        n_dot_l, l_dot_v, scale, colours = geometry
        colours_t = colours.transpose(1, 2)
        if visibility is not None:
            scale = scale * _flat(visibility.to(dtype))
        irradiance = n_dot_l.clamp_min(0.0) * scale
        shading = shading.baddbmm_(colours_t / math.pi, irradiance)
        if prepared.alpha2 is not None:
            assert prepared.n_dot_v is not None and prepared.view_term is not None
            lobe, grazing = _specular_lobe(prepared.alpha2, prepared.n_dot_v, prepared.view_term,
                                           n_dot_l, l_dot_v, scale)
    out = shading.clamp_min_(0.0).mul_(prepared.effective_albedo).add_(prepared.kept)
    if lobe is not None and grazing is not None and colours_t is not None:
        assert prepared.f0 is not None
        total = torch.bmm(colours_t, lobe)
        at_grazing = torch.bmm(colours_t, lobe * grazing)
        out = out.addcmul_(prepared.f0, total - at_grazing).add_(at_grazing)
    return out.view(batch, 3, height, width)


def relight_prepared_pixelwise(prepared: PreparedRelight, lighting: Lighting,
                               visibility: Tensor | None = None) -> Tensor:
    """:func:`relight_prepared` arranged for ``torch.compile``: one loop over pixels
    (:func:`relight_pixels`, viewed as ``(B,3,H,W)``)."""
    flat = None if visibility is None else visibility.flatten(2)
    return relight_pixels(prepared, lighting, flat).view(prepared.batch_size, 3,
                                                          prepared.height, prepared.width)


def relight_pixels(prepared: PreparedRelight, lighting: Lighting,
                   visibility: Tensor | None = None) -> Tensor:
    """:func:`relight_prepared` arranged for ``torch.compile``: one loop over pixels, flat.

    The same value (tested against it), written with per-pixel scalar maps only: the SH basis
    from the normals, one light at a time, one colour channel at a time. Inductor then emits a
    single loop that reads the prepared maps once and writes the three channels, where the
    matrix products of :func:`relight_prepared` (external calls, their outputs round-tripping
    through memory) split it into several passes. Eager, it is slower than
    :func:`relight_prepared` (many small kernels); compiled, faster
    (``benchmarks/bench_shading.py``). Arguments as :func:`relight_prepared`, but
    ``visibility`` flat ``(B,N+M,H*W)`` and the result ``(B,3,H*W)``: nothing here reads the
    image's height and width, so a compiled graph serves every size.
    """
    dtype = prepared.basis.dtype
    seen = None if visibility is None else visibility.to(dtype).unbind(1)
    return relight_planes(prepared_planes(prepared), light_scalars(lighting, dtype), seen)


Planes = dict[str, tuple[Tensor, ...]]
"""Per-pixel maps one channel at a time, ``(B, H*W)`` each (:func:`prepared_planes`)."""
Scalars = dict[str, tuple[tuple[Tensor, ...], ...]]
"""Per-sample numbers of a lighting, ``(B, 1)`` each (:func:`light_scalars`)."""


def prepared_planes(prepared: PreparedRelight) -> Planes:
    """The maps :func:`relight_planes` reads, one ``(B, H*W)`` plane per channel: normals,
    points, effective albedo and kept (3 each); glossy scenes add ``alpha2``, ``view_term``
    (1) and ``f0`` (3)."""
    planes = {"normals": prepared.normals.unbind(1), "points": prepared.points.unbind(1),
              "albedo": prepared.effective_albedo.unbind(1), "kept": prepared.kept.unbind(1)}
    if prepared.alpha2 is not None:
        assert prepared.view_term is not None and prepared.f0 is not None
        planes.update(alpha2=prepared.alpha2.unbind(1), view_term=prepared.view_term.unbind(1),
                      f0=prepared.f0.unbind(1))
    return planes


def light_scalars(lighting: Lighting, dtype: torch.dtype) -> Scalars:
    """A lighting's numbers as ``(B, 1)`` columns: ``sh`` the 27 zonal-scaled coefficients
    (``[c][j]``: colour ``c``, basis function ``j``), then per lamp its position and intensity
    (6) and per sun its direction and irradiance (6)."""
    def columns(values: Tensor) -> tuple[Tensor, ...]:  # (B, K) -> K columns (B, 1)
        return tuple(values[:, k, None] for k in range(values.shape[1]))

    sh = _zonal_scaled(lighting.sh.to(dtype))  # (B,9,3)
    scalars: Scalars = {"sh": tuple(columns(sh[:, :, c]) for c in range(3)),
                        "lamps": (), "suns": ()}
    if lighting.point_lights is not None:
        lamps = lighting.point_lights
        scalars["lamps"] = tuple(
            columns(torch.cat([lamps.position[:, k], lamps.intensity[:, k]], 1).to(dtype))
            for k in range(lamps.count))
    if lighting.directional_lights is not None:
        suns = lighting.directional_lights
        scalars["suns"] = tuple(
            columns(torch.cat([suns.direction[:, k], suns.irradiance[:, k]], 1).to(dtype))
            for k in range(suns.count))
    return scalars


def relight_planes(planes: Planes, lights: Scalars,
                   seen: Sequence[Tensor] | None = None) -> Tensor:
    """The body of :func:`relight_pixels` on planes and columns: only elementwise operations
    between ``(B, H*W)`` planes and ``(B, 1)`` columns, no view or reshape, so that a compiled
    graph of it specialises neither on the image's size nor on a batch of one. ``seen``: the
    visibility planes of the lights (lamps first). Returns ``(B,3,H*W)``."""
    normals, points = planes["normals"], planes["points"]
    # Recomputed from normals and points (a few multiply-adds) rather than read: the loop is
    # bound by how much it reads.
    x_norm2 = points[0] * points[0] + points[1] * points[1] + points[2] * points[2]
    inv_x_norm = torch.rsqrt(x_norm2.clamp_min(EPS * EPS))
    n_dot_x = normals[0] * points[0] + normals[1] * points[1] + normals[2] * points[2]
    basis = sh_basis_terms(*normals)
    channels = []
    for sh in lights["sh"]:
        channel = sh[0] * basis[0]
        for j in range(1, 9):
            channel = channel + sh[j] * basis[j]
        channels.append(channel)
    specular: list[Tensor] = []  # per channel, summed over lights: sum_k c_k lobe_k
    at_grazing: list[Tensor] = []  # sum_k c_k lobe_k (1 - v.h)^5
    terms: list[tuple[Tensor, Tensor, Tensor, Sequence[Tensor]]] = []  # n.l, l.v, scale, colour
    for lamp in lights["lamps"]:
        p = lamp[:3]
        p_dot_x = p[0] * points[0] + p[1] * points[1] + p[2] * points[2]
        n_dot_p = p[0] * normals[0] + p[1] * normals[1] + p[2] * normals[2]
        p_norm2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
        terms.append((*_lamp_terms(x_norm2, n_dot_x, inv_x_norm, p_norm2, p_dot_x, n_dot_p),
                      lamp[3:]))
    for sun in lights["suns"]:
        d = sun[:3]
        n_dot_l = d[0] * normals[0] + d[1] * normals[1] + d[2] * normals[2]
        l_dot_v = -(d[0] * points[0] + d[1] * points[1] + d[2] * points[2]) * inv_x_norm
        terms.append((n_dot_l, l_dot_v, torch.ones_like(n_dot_l), sun[3:]))
    glossy = "alpha2" in planes
    for index, (n_dot_l, l_dot_v, scale, colour) in enumerate(terms):
        if seen is not None:
            scale = scale * seen[index]
        irradiance = n_dot_l.clamp_min(0.0) * scale / math.pi
        channels = [channels[c] + colour[c] * irradiance for c in range(3)]
        if glossy:
            lobe, grazing = _specular_lobe(planes["alpha2"][0], -n_dot_x * inv_x_norm,
                                           planes["view_term"][0], n_dot_l, l_dot_v, scale)
            lobe_grazing = lobe * grazing
            lit = [colour[c] * lobe for c in range(3)]
            lit_grazing = [colour[c] * lobe_grazing for c in range(3)]
            specular = [a + b for a, b in zip(specular, lit, strict=True)] if specular else lit
            at_grazing = ([a + b for a, b in zip(at_grazing, lit_grazing, strict=True)]
                          if at_grazing else lit_grazing)
    albedo, kept = planes["albedo"], planes["kept"]
    out = [channels[c].clamp_min(0.0) * albedo[c] + kept[c] for c in range(3)]
    if specular:
        f0 = planes["f0"]
        out = [out[c] + f0[c] * (specular[c] - at_grazing[c]) + at_grazing[c] for c in range(3)]
    # stack, not cat: inductor lowers a cat to one loop per piece, a stack to one loop.
    return torch.stack(out, dim=1)  # (B,3,HW)


def shade_pixels_srgb(planes: Planes, lights: Scalars, seen: Sequence[Tensor] | None) -> Tensor:
    """:func:`relight_planes` encoded to sRGB and clipped, flat ``(B,3,H*W)``: the function
    :func:`compiled_shade_srgb` compiles (one loop over pixels under inductor)."""
    return linear_to_srgb_clipped(relight_planes(planes, lights, seen))


@functools.cache
def _compiled_shade(backend: str) -> Any:
    """:func:`shade_pixels_srgb` under ``torch.compile``, one per process and backend."""
    return torch.compile(shade_pixels_srgb, backend=backend)


def _graph_input(value: Tensor) -> Tensor:
    """A plane ``(B, H*W)`` or column ``(B, 1)`` as a compiled graph's input: detached from the
    tensor it is a view of (the same memory; inductor would rebuild the view with a reshape that
    specialises a batch of one), its dimensions of size > 1 marked dynamic."""
    value = value.detach()
    mark_dynamic_dims(value, (0, 1) if value.shape[1] > 1 else (0,))
    return value


def compiled_shade_srgb(prepared: PreparedRelight, lighting: Lighting,
                        visibility: Tensor | None = None, channels: Sequence[int] = (),
                        backend: str = "inductor") -> Tensor:
    """The relit sRGB image ``(B,3,H,W)`` from the compiled per-pixel stage, built so that one
    graph serves every call of a process for a given dtype, device and kind of scene (diffuse,
    or with roughness and ``f0``).

    What would make ``torch.compile`` build another graph is kept out of it: the lights are
    padded to :data:`~physlit_aug.physics.lights.LAMP_SLOTS` lamps and
    :data:`~physlit_aug.physics.lights.SUN_SLOTS` suns (a light that is off has zero power:
    the same image), visibility is always given (1 for lights not traced), the pixels are one
    flat dimension (the image's height and width never enter the graph), every input is dense,
    and the batch and pixel dimensions are dynamic without specialising on 1
    (:func:`~physlit_aug.physics.compiling.size_oblivious`). The graph takes the maps one
    channel at a time and the lighting one number at a time (:func:`prepared_planes`,
    :func:`light_scalars`), so it holds no view or reshape: inductor lowers those with rules
    that specialise a batch of one, and a graph built at batch 1 would not serve batch 2.

    Args:
        prepared: :func:`prepare_relight` of the batch.
        lighting: its new lighting.
        visibility: ``(B, len(channels), H, W)`` visibility of the lights ``channels``, or None.
        channels: which of ``lighting``'s lights (point lights first) ``visibility`` holds.
        backend: ``torch.compile`` backend (``"eager"`` traces without generating code, for
            tests of the graph count).

    Returns:
        sRGB in ``[0, 1]``, ``(B,3,H,W)``; equals :func:`relight_prepared` encoded and clipped.
    """
    pixels = prepared.height * prepared.width
    padded, flat = with_light_slots(lighting, visibility, channels, pixels)
    dtype = prepared.basis.dtype
    planes = {name: tuple(_graph_input(plane) for plane in value)
              for name, value in prepared_planes(prepared).items()}
    lights = {name: tuple(tuple(_graph_input(column) for column in group) for group in value)
              for name, value in light_scalars(padded, dtype).items()}
    seen = tuple(_graph_input(plane) for plane in flat.to(dtype).unbind(1))
    with size_oblivious():
        out = _compiled_shade(backend)(planes, lights, seen)
    return out.view(prepared.batch_size, 3, prepared.height, prepared.width)


@functools.cache
def _compiled_trace(backend: str) -> Any:
    """:func:`~physlit_aug.physics.shadows.screen_space_visibility` under ``torch.compile``
    (its fused marching loop), one per process and backend."""
    return torch.compile(screen_space_visibility, backend=backend)


def compiled_light_visibility(points: Tensor, depth: Tensor, K: Tensor, extent: Tensor,
                              lamp_position: Tensor, sun_direction: Tensor, steps: int,
                              backend: str = "inductor") -> Tensor:
    """Binary visibility of a lamp and a sun for every image, ``(B,2,h,w)`` (lamp first), from
    one compiled trace of all ``2B`` rays sets.

    Every (image, light) pair is traced whether the light is on or not: the trace's batch is
    always ``2B`` and its inputs have one shape for lamps and suns alike (the sun's direction
    and reach expanded over the pixels), so no data-dependent shape, host synchronisation or
    second graph arises (a light that is off has zero power: its visibility does not matter).
    Sizes are dynamic as in :func:`compiled_shade_srgb`.

    Args:
        points, depth, K: the shadow buffer's camera points ``(B,3,h,w)``, depth ``(B,1,h,w)``
            and intrinsics ``(B,3,3)``.
        extent: ``(B,1,1,1)`` how far rays toward the sun march.
        lamp_position: ``(B,3)``; sun_direction: ``(B,3)`` unit, toward the sun.
        steps: marching samples per ray.
        backend: as for :func:`compiled_shade_srgb`.
    """
    batch, _, height, width = depth.shape
    to_lamp = lamp_position[:, :, None, None] - points
    lamp_distance = length(to_lamp).clamp_min(1e-6)
    to_light = torch.stack([to_lamp / lamp_distance,
                            sun_direction[:, :, None, None].expand(batch, 3, height, width)], 1)
    reach = torch.stack([lamp_distance, extent.expand(batch, 1, height, width)], 1)

    def pairs(value: Tensor) -> Tensor:  # (B, ...) -> (2B, ...), image-major, dense
        value = value[:, None].expand(batch, 2, *value.shape[1:]).reshape(
            2 * batch, *value.shape[1:]).contiguous()
        mark_dynamic_dims(value, (0, 2, 3) if value.ndim == 4 else (0,))
        return value

    rays = to_light.reshape(2 * batch, 3, height, width)
    distance = reach.reshape(2 * batch, 1, height, width)
    for value in (rays, distance):
        mark_dynamic_dims(value, (0, 2, 3))
    with size_oblivious():
        traced = _compiled_trace(backend)(pairs(points), pairs(depth), pairs(K), rays, distance,
                                          steps=steps)
    return traced.view(batch, 2, height, width)
