"""Reflectance models (BRDFs): Lambert, Blinn-Phong and the Cook-Torrance GGX microfacet model.

Every function returns a BRDF value ``f`` in units of 1/sr: the reflected radiance is
``L_o = f * E`` for a light delivering irradiance ``E`` on the surface (``E`` already contains the
cosine ``n.l``). No function here multiplies by ``n.l``.

Cosines are tensors of any broadcastable shape. Vectors are channel-first with the three components
in dim 1 (``(B,3,H,W)``), in the OpenCV camera frame; ``light_dir`` and ``view_dir`` point from the
surface toward the light and toward the camera.

Roughness is the perceptual roughness ``r`` in ``[0, 1]``; the GGX width is ``alpha = r**2``
(Burley 2012, Karis 2013).

References:
    B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet Models for Refraction through Rough
    Surfaces", EGSR 2007 (GGX distribution, Smith G1 for GGX).
    E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2),
    2014 (separable and height-correlated Smith masking-shadowing).
    C. Schlick, "An Inexpensive BRDF Model for Physically-based Rendering", Computer Graphics
    Forum 13(3), 1994 (Fresnel approximation).
    R. Cook, K. Torrance, "A Reflectance Model for Computer Graphics", ACM TOG 1(1), 1982.
    J. Blinn, "Models of Light Reflection for Computer Synthesized Pictures", SIGGRAPH 1977.
    B. Burley, "Physically-Based Shading at Disney", SIGGRAPH course notes 2012 (``alpha = r^2``,
    metallic workflow).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from physlit_aug.physics.vectors import length

EPS = 1e-6
"""Guard for divisions by cosines and for normalising the half vector."""

MIN_ROUGHNESS = 0.03
"""Lower clamp of the perceptual roughness in :func:`cook_torrance` (``alpha >= 9e-4``)."""

F0_DIELECTRIC = 0.04
"""Fresnel reflectance at normal incidence of a common dielectric (index of refraction ~1.5)."""


def lambert(albedo: Tensor) -> Tensor:
    """Lambertian BRDF ``albedo / pi``.

    Args:
        albedo: diffuse reflectance in ``[0, 1]``, any shape (typically ``(B,3,H,W)``).

    Returns:
        The BRDF value, same shape as ``albedo``.

    Shape:
        ``(*) -> (*)``

    Reference:
        J. H. Lambert, Photometria, 1760. A white surface under irradiance ``E = pi`` reflects
        radiance 1.

    Example:
        >>> round(float(lambert(torch.tensor(1.0)) * math.pi), 6)
        1.0
    """
    return albedo / math.pi


def phong(n_dot_h: Tensor, shininess: float | Tensor, ks: float | Tensor = 1.0) -> Tensor:
    """Blinn-Phong specular lobe ``ks * max(0, n.h) ** shininess`` (unnormalised).

    This is the prototype specular term of the seed implementation, kept as a baseline; it is
    not energy conserving. Use :func:`cook_torrance` for physically based specular.

    Args:
        n_dot_h: cosine between the normal and the half vector ``h = normalize(l + v)``.
        shininess: the exponent (> 0), broadcastable to ``n_dot_h``.
        ks: specular coefficient, broadcastable to ``n_dot_h``.

    Returns:
        ``ks * max(0, n_dot_h) ** shininess``, the broadcast shape.

    Shape:
        ``(*) -> (*)``

    Reference:
        J. Blinn, "Models of Light Reflection for Computer Synthesized Pictures", SIGGRAPH 1977.

    Example:
        >>> phong(torch.tensor([1.0, 0.5]), shininess=2.0, ks=0.8)
        tensor([0.8000, 0.2000])
    """
    return ks * n_dot_h.clamp_min(0.0) ** shininess


def ggx_distribution(n_dot_h: Tensor, roughness: Tensor | float) -> Tensor:
    """GGX / Trowbridge-Reitz normal distribution ``D(h)``.

    ``D = alpha^2 / (pi * ((n.h)^2 (alpha^2 - 1) + 1)^2)`` for ``n.h > 0`` and 0 otherwise, with
    ``alpha = roughness^2``. It is normalised so that ``integral D(h) (n.h) dw_h = 1`` over the
    hemisphere; its peak is ``D(1) = 1 / (pi alpha^2)``.

    Args:
        n_dot_h: cosine between the normal and the half vector.
        roughness: perceptual roughness in ``(0, 1]``, broadcastable to ``n_dot_h``. Not clamped
            here (``roughness = 0`` is a delta and gives ``nan`` at ``n.h = 1``).

    Returns:
        ``D`` in 1/sr, the broadcast shape.

    Shape:
        ``(*) -> (*)``

    Reference:
        Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007, eq. 33.

    Example:
        >>> round(float(ggx_distribution(torch.tensor(1.0), 1.0) * math.pi), 6)
        1.0
    """
    alpha2 = torch.as_tensor(roughness, dtype=n_dot_h.dtype, device=n_dot_h.device) ** 4
    cos = n_dot_h.clamp(0.0, 1.0)
    denom = cos * cos * (alpha2 - 1.0) + 1.0
    d = alpha2 / (math.pi * denom * denom)
    return torch.where(n_dot_h > 0.0, d, torch.zeros_like(d))


def _smith_lambda_root(n_dot_x: Tensor, alpha2: Tensor) -> Tensor:
    """``sqrt(alpha^2 + (1 - alpha^2) (n.x)^2)``, the term shared by the Smith GGX forms."""
    return torch.sqrt(alpha2 + (1.0 - alpha2) * n_dot_x * n_dot_x)


def smith_g1(n_dot_x: Tensor, roughness: Tensor | float) -> Tensor:
    """Smith masking function of GGX for one direction.

    ``G1 = 2 (n.x) / ((n.x) + sqrt(alpha^2 + (1 - alpha^2) (n.x)^2))``, ``alpha = roughness^2``.
    It is 1 at normal incidence, falls to 0 at grazing, and is 0 below the horizon.

    Args:
        n_dot_x: cosine between the normal and the light or view direction.
        roughness: perceptual roughness, broadcastable to ``n_dot_x``.

    Returns:
        ``G1`` in ``[0, 1]``, the broadcast shape.

    Shape:
        ``(*) -> (*)``

    Reference:
        Walter et al., EGSR 2007, eq. 34; Heitz, JCGT 2014, eq. 72.

    Example:
        >>> float(smith_g1(torch.tensor(1.0), 0.5))
        1.0
    """
    alpha2 = torch.as_tensor(roughness, dtype=n_dot_x.dtype, device=n_dot_x.device) ** 4
    cos = n_dot_x.clamp(0.0, 1.0)
    return 2.0 * cos / (cos + _smith_lambda_root(cos, alpha2)).clamp_min(EPS)


def smith_ggx(n_dot_l: Tensor, n_dot_v: Tensor, roughness: Tensor | float) -> Tensor:
    """Separable Smith masking-shadowing ``G2 = G1(l) G1(v)`` for GGX.

    Args:
        n_dot_l: cosine between the normal and the light direction.
        n_dot_v: cosine between the normal and the view direction.
        roughness: perceptual roughness.

    Returns:
        ``G2`` in ``[0, 1]``, the broadcast shape.

    Shape:
        ``(*), (*) -> (*)``

    Reference:
        Heitz, JCGT 2014, section 5.1 (separable form).

    Example:
        >>> float(smith_ggx(torch.tensor(1.0), torch.tensor(1.0), 0.7))
        1.0
    """
    return smith_g1(n_dot_l, roughness) * smith_g1(n_dot_v, roughness)


def smith_ggx_correlated(n_dot_l: Tensor, n_dot_v: Tensor, roughness: Tensor | float) -> Tensor:
    """Height-correlated Smith masking-shadowing ``G2 = 1 / (1 + Lambda(l) + Lambda(v))`` for GGX.

    In closed form ``G2 = 2 (n.l)(n.v) / ((n.v) S(l) + (n.l) S(v))`` with
    ``S(x) = sqrt(alpha^2 + (1 - alpha^2) (n.x)^2)``. It is never below the separable form, so it
    loses less energy.

    Args:
        n_dot_l: cosine between the normal and the light direction.
        n_dot_v: cosine between the normal and the view direction.
        roughness: perceptual roughness.

    Returns:
        ``G2`` in ``[0, 1]``, the broadcast shape.

    Shape:
        ``(*), (*) -> (*)``

    Reference:
        Heitz, JCGT 2014, eq. 99 with the GGX ``Lambda`` of eq. 72.

    Example:
        >>> float(smith_ggx_correlated(torch.tensor(1.0), torch.tensor(1.0), 0.7))
        1.0
    """
    alpha2 = torch.as_tensor(roughness, dtype=n_dot_l.dtype, device=n_dot_l.device) ** 4
    cos_l = n_dot_l.clamp(0.0, 1.0)
    cos_v = n_dot_v.clamp(0.0, 1.0)
    denom = cos_v * _smith_lambda_root(cos_l, alpha2) + cos_l * _smith_lambda_root(cos_v, alpha2)
    return 2.0 * cos_l * cos_v / denom.clamp_min(EPS)


def fresnel_schlick(cos_theta: Tensor, f0: Tensor | float) -> Tensor:
    """Schlick's Fresnel approximation ``F = f0 + (1 - f0) (1 - cos)^5``.

    Args:
        cos_theta: cosine of the incidence angle (``v.h`` in a microfacet model), clamped to
            ``[0, 1]``.
        f0: reflectance at normal incidence, broadcastable (``(B,3,H,W)`` for RGB).

    Returns:
        ``F`` in ``[f0, 1]``, the broadcast shape.

    Shape:
        ``(*), (*) -> (*)``

    Reference:
        Schlick, Computer Graphics Forum 1994, eq. 15.

    Example:
        >>> fresnel_schlick(torch.tensor([1.0, 0.0]), 0.04)
        tensor([0.0400, 1.0000])
    """
    one_minus = 1.0 - cos_theta.clamp(0.0, 1.0)
    return f0 + (1.0 - f0) * one_minus**5


def f0_from_metallic(
    albedo: Tensor, metallic: Tensor | float, f0_dielectric: float = F0_DIELECTRIC
) -> Tensor:
    """Normal-incidence reflectance of the metallic workflow, ``lerp(f0_dielectric, albedo, m)``.

    A dielectric (``metallic = 0``) reflects ``f0_dielectric`` in every channel; a metal
    (``metallic = 1``) takes its colour from ``albedo``.

    Args:
        albedo: base colour ``(B,3,H,W)`` in ``[0, 1]``.
        metallic: metalness in ``[0, 1]``, broadcastable (``(B,1,H,W)`` or a float).
        f0_dielectric: reflectance at normal incidence of the dielectric case.

    Returns:
        ``f0``, the broadcast shape of ``albedo`` and ``metallic``.

    Shape:
        ``(B,3,H,W), (B,1,H,W) -> (B,3,H,W)``

    Reference:
        Burley, "Physically-Based Shading at Disney", 2012; Karis, "Real Shading in Unreal Engine
        4", 2013.

    Example:
        >>> f0_from_metallic(torch.tensor([0.5, 0.2, 1.0]), 0.0)
        tensor([0.0400, 0.0400, 0.0400])
    """
    return f0_dielectric + (albedo - f0_dielectric) * metallic


def half_vector(light_dir: Tensor, view_dir: Tensor, dim: int = 1) -> Tensor:
    """Unit half vector ``h = (l + v) / |l + v|`` (zero where ``l = -v``).

    Args:
        light_dir: unit directions toward the light, components in ``dim``.
        view_dir: unit directions toward the camera, broadcastable to ``light_dir``.
        dim: the dimension holding the three components.

    Returns:
        ``h``, the broadcast shape.

    Shape:
        ``(B,3,H,W), (B,3,H,W) -> (B,3,H,W)``

    Reference:
        Blinn, SIGGRAPH 1977.

    Example:
        >>> half_vector(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
        tensor([[0.7071, 0.7071, 0.0000]])
    """
    total = light_dir + view_dir
    return total / length(total, dim=dim).clamp_min(EPS)


def cook_torrance(
    normals: Tensor,
    light_dir: Tensor,
    view_dir: Tensor,
    roughness: Tensor,
    f0: Tensor,
    *,
    height_correlated: bool = False,
) -> Tensor:
    """Cook-Torrance GGX specular BRDF ``f = D G F / (4 (n.l) (n.v))``.

    ``D`` is :func:`ggx_distribution` at ``n.h``, ``G`` the Smith masking-shadowing
    (:func:`smith_ggx`, or :func:`smith_ggx_correlated` with ``height_correlated=True``) and ``F``
    :func:`fresnel_schlick` at ``v.h``. The value is 0 where ``n.l <= 0`` or ``n.v <= 0``.
    Roughness is clamped below at :data:`MIN_ROUGHNESS`. The BRDF is symmetric in ``l`` and ``v``
    (Helmholtz reciprocity). Only single scattering is modelled: with ``f0 = 1`` the directional
    albedo ``integral f (n.l) dw_l`` is at most 1 and falls below it at high roughness.

    Args:
        normals: unit normals ``(B,3,H,W)``.
        light_dir: unit directions from the surface toward the light, broadcastable to
            ``normals`` (e.g. ``(B,3,1,1)`` for a directional light).
        view_dir: unit directions from the surface toward the camera, broadcastable.
        roughness: perceptual roughness ``(B,1,H,W)`` in ``[0, 1]``.
        f0: Fresnel reflectance at normal incidence ``(B,3,H,W)`` (or ``(B,1,H,W)``).
        height_correlated: use the height-correlated Smith term instead of the separable one.

    Returns:
        The BRDF value in 1/sr, ``(B,3,H,W)`` (the broadcast of ``f0`` with the cosines).

    Shape:
        ``(B,3,H,W), (B,3,H,W), (B,3,H,W), (B,1,H,W), (B,3,H,W) -> (B,3,H,W)``

    Reference:
        Cook & Torrance, ACM TOG 1982; Walter et al., EGSR 2007, eq. 20; Heitz, JCGT 2014.

    Example:
        >>> n = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
        >>> r = torch.ones(1, 1, 1, 1)
        >>> f = cook_torrance(n, n, n, r, torch.ones(1, 3, 1, 1))  # light and view along n
        >>> round(float(f[0, 0]) * 4 * math.pi, 6)  # D(1) = 1/pi, G = F = 1
        1.0
    """
    roughness = roughness.clamp_min(MIN_ROUGHNESS)
    h = half_vector(light_dir, view_dir, dim=1)
    n_dot_l = (normals * light_dir).sum(dim=1, keepdim=True)
    n_dot_v = (normals * view_dir).sum(dim=1, keepdim=True)
    n_dot_h = (normals * h).sum(dim=1, keepdim=True)
    v_dot_h = (view_dir * h).sum(dim=1, keepdim=True)
    # Clamped copies keep the discarded branch of torch.where finite, so gradients stay finite.
    cos_l = n_dot_l.clamp_min(EPS)
    cos_v = n_dot_v.clamp_min(EPS)
    distribution = ggx_distribution(n_dot_h, roughness)
    if height_correlated:
        masking = smith_ggx_correlated(cos_l, cos_v, roughness)
    else:
        masking = smith_ggx(cos_l, cos_v, roughness)
    fresnel = fresnel_schlick(v_dot_h, f0)
    value = distribution * masking * fresnel / (4.0 * cos_l * cos_v)
    front = (n_dot_l > 0.0) & (n_dot_v > 0.0)
    return torch.where(front, value, torch.zeros_like(value))
