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

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from physlit_aug.physics.brdf import MIN_ROUGHNESS
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import SH_BAND, SH_ZONAL_A, sh_basis
from physlit_aug.physics.shading import EPS, ratio_trust, unclipped_diffuse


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
    trust = ratio_trust(old)
    effective_albedo = trust * diffuse / old.clamp_min(EPS) + (1.0 - trust) * scene.albedo
    kept = (1.0 - trust) * (diffuse - scene.albedo * old)
    normals = _flat(scene.normals)
    points_flat = _flat(points)
    x_norm2 = (points_flat * points_flat).sum(dim=1, keepdim=True)
    inv_x_norm = torch.rsqrt(x_norm2.clamp_min(EPS * EPS))
    n_dot_x = (normals * points_flat).sum(dim=1, keepdim=True)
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
        basis = sh_basis(normals, dim=1)  # (B,9,HW), channel-first
    return PreparedRelight(height=height, width=width, basis=basis, normals=normals,
                           points=points_flat, n_dot_x=n_dot_x, x_norm2=x_norm2,
                           inv_x_norm=inv_x_norm, effective_albedo=_flat(effective_albedo),
                           kept=_flat(kept),
                           **glossy)


def _zonal_scaled(sh: Tensor) -> Tensor:
    """``A_l L_lm / pi``: SH coefficients that give shading ``E / pi`` against the basis."""
    factors = torch.tensor([SH_ZONAL_A[band] / math.pi for band in SH_BAND], dtype=sh.dtype,
                           device=sh.device)
    return sh * factors[None, :, None]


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
        inv_dist2 = 1.0 / (p_norm2 - 2.0 * p_dot_x + prepared.x_norm2).clamp_min(EPS)
        inv_dist = inv_dist2.sqrt()
        n_dot_l.append((n_dot_p - prepared.n_dot_x) * inv_dist)
        l_dot_v.append((prepared.x_norm2 - p_dot_x) * inv_dist * prepared.inv_x_norm)
        scale.append(inv_dist2)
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
            alpha2 = prepared.alpha2
            inv_half = torch.rsqrt((2.0 + 2.0 * l_dot_v).clamp_min(EPS * EPS))
            n_dot_h = (n_dot_l + prepared.n_dot_v) * inv_half
            v_dot_h = ((1.0 + l_dot_v) * inv_half).clamp(0.0, 1.0)
            cos_h = n_dot_h.clamp(0.0, 1.0)
            denominator = cos_h * cos_h * (alpha2 - 1.0) + 1.0
            distribution = alpha2 / (math.pi * denominator * denominator)
            cos_l = n_dot_l.clamp_min(EPS)
            g1_l = 2.0 * cos_l / (cos_l + torch.sqrt(alpha2 + (1.0 - alpha2) * cos_l * cos_l))
            # (n.l) cancels against the 1/(4 n.l n.v) of the BRDF: the lobe takes `scale`.
            lobe = distribution * g1_l * prepared.view_term * scale
            lobe = torch.where((n_dot_l > 0.0) & (n_dot_h > 0.0), lobe, torch.zeros_like(lobe))
            grazing = (1.0 - v_dot_h) ** 5
    out = shading.clamp_min_(0.0).mul_(prepared.effective_albedo).add_(prepared.kept)
    if lobe is not None and grazing is not None and colours_t is not None:
        assert prepared.f0 is not None
        total = torch.bmm(colours_t, lobe)
        at_grazing = torch.bmm(colours_t, lobe * grazing)
        out = out.addcmul_(prepared.f0, total - at_grazing).add_(at_grazing)
    return out.view(batch, 3, height, width)
