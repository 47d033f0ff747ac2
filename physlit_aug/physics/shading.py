"""Shading a :class:`SceneEstimate` under a :class:`Lighting`: diffuse, specular, composition.

Image formation (linear RGB, camera frame):

    I = albedo * S + specular (+ residual),    S = E / pi

where ``E`` is the irradiance from the SH environment (Ramamoorthi & Hanrahan 2001), directional
lights (``E = irradiance * max(0, n.l)``) and point lights (``E = intensity * max(0, n.l) / r^2``,
the inverse-square law in 3D), and ``specular`` is the Cook-Torrance lobe (Cook & Torrance 1982;
GGX per Walter et al. 2007) of the point and directional lights. The SH environment is treated as
diffuse-only: its specular reflection is not modelled.

``visibility`` (optional, ``(B, N + M, H, W)`` in [0, 1], point lights first, then directional)
multiplies each discrete light's contribution: it is how shadows enter. Units are documented in
:mod:`physlit_aug.physics.lights`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from physlit_aug.physics.brdf import cook_torrance
from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import sh_irradiance
from physlit_aug.physics.vectors import length

EPS = 1e-6
# Below this shading the ratio I * S'/S is unreliable (noise / residual dominate); relight blends
# smoothly toward albedo * S' there. In linear shading units (1 = white surface at exposure).
RATIO_SHADING_FLOOR = 0.02
# Pixels whose brightest linear channel reaches SATURATED_LINEAR were clipped by the camera: the
# true value is at least the recorded one, so the diffuse part is taken as max(I, A * S) there.
# The weight fades in linearly from NEAR_SATURATED_LINEAR (next to a clipped region the brightest
# channel is usually clipped already and the others are not).
SATURATED_LINEAR = 0.98
NEAR_SATURATED_LINEAR = 0.8


def _discrete_lights(normals: Tensor, points: Tensor | None, lighting: Lighting,
                     visibility: Tensor | None) -> list[tuple[Tensor, Tensor]]:
    """Unit light direction ``(B,3,H,W)`` and incident irradiance ``(B,3,H,W)`` per light.

    The irradiance is on a surface facing the light (cosine not applied) times visibility.
    """
    lights: list[tuple[Tensor, Tensor]] = []
    batch, _, height, width = normals.shape
    index = 0
    if lighting.point_lights is not None and lighting.point_lights.count > 0:
        if points is None:
            raise ValueError("point lights need surface points (pass points=)")
        positions = lighting.point_lights.position
        intensities = lighting.point_lights.intensity
        for k in range(positions.shape[1]):
            to_light = positions[:, k, :, None, None] - points
            dist2 = (to_light * to_light).sum(dim=1, keepdim=True).clamp_min(EPS)
            direction = to_light * torch.rsqrt(dist2)
            irradiance = intensities[:, k, :, None, None] / dist2
            if visibility is not None:
                irradiance = irradiance * visibility[:, index : index + 1]
            lights.append((direction, irradiance))
            index += 1
    if lighting.directional_lights is not None:
        directions = lighting.directional_lights.direction
        irradiances = lighting.directional_lights.irradiance
        for k in range(directions.shape[1]):
            direction = directions[:, k, :, None, None].expand(batch, 3, height, width)
            irradiance = irradiances[:, k, :, None, None].expand(batch, 3, height, width)
            if visibility is not None:
                irradiance = irradiance * visibility[:, index : index + 1]
            lights.append((direction, irradiance))
            index += 1
    return lights


def diffuse_shading(normals: Tensor, lighting: Lighting, points: Tensor | None = None,
                    visibility: Tensor | None = None) -> Tensor:
    """Diffuse shading ``S = E / pi``: the radiance a white Lambertian surface reflects.

    Args:
        normals: unit camera-facing normals.
        lighting: SH environment and optional point/directional lights, batch ``B``.
        points: camera-frame surface points, needed only for point lights.
        visibility: optional per-light visibility (point lights first, then directional).

    Returns:
        Shading in linear RGB.

    Shape:
        normals, points: ``(B,3,H,W)``; visibility: ``(B,N+M,H,W)``; output ``(B,3,H,W)``.

    Example:
        >>> from physlit_aug.physics.lights import DirectionalLights
        >>> n = torch.zeros(1, 3, 2, 2); n[:, 2] = -1
        >>> sun = DirectionalLights(direction=torch.tensor([[[0.0, 0.0, -1.0]]]),
        ...                         irradiance=torch.full((1, 1, 3), math.pi))
        >>> light = Lighting(sh=torch.zeros(1, 9, 3), directional_lights=sun)
        >>> diffuse_shading(n, light)[0, :, 0, 0]
        tensor([1., 1., 1.])
    """
    irradiance = sh_irradiance(normals, lighting.sh.to(normals.dtype))
    for direction, light_irradiance in _discrete_lights(normals, points, lighting, visibility):
        cosine = (normals * direction).sum(dim=1, keepdim=True).clamp_min(0.0)
        irradiance = irradiance + light_irradiance * cosine
    return irradiance.clamp_min(0.0) / math.pi


def specular_radiance(normals: Tensor, points: Tensor, lighting: Lighting, roughness: Tensor,
                      f0: Tensor, visibility: Tensor | None = None) -> Tensor:
    """Cook-Torrance specular radiance toward the camera from the discrete lights.

    ``L_s = sum_k f_ct(l_k, v) * E_k * max(0, n.l_k)`` with ``v = -p / |p|`` (the camera sits at
    the origin).

    Args:
        normals: unit camera-facing normals.
        points: camera-frame surface points.
        lighting: lighting; its SH part does not contribute here.
        roughness: perceptual roughness in [0, 1].
        f0: Fresnel reflectance at normal incidence.
        visibility: optional per-light visibility (point lights first, then directional).

    Returns:
        Specular radiance in linear RGB.

    Shape:
        normals, points, f0: ``(B,3,H,W)``; roughness: ``(B,1,H,W)``; output ``(B,3,H,W)``.
    """
    view = -points / length(points).clamp_min(EPS)
    radiance = torch.zeros_like(normals)
    for direction, light_irradiance in _discrete_lights(normals, points, lighting, visibility):
        cosine = (normals * direction).sum(dim=1, keepdim=True).clamp_min(0.0)
        brdf = cook_torrance(normals, direction, view, roughness, f0)
        radiance = radiance + brdf * light_irradiance * cosine
    return radiance


def render(scene: SceneEstimate, lighting: Lighting, visibility: Tensor | None = None) -> Tensor:
    """Linear radiance of ``scene`` under ``lighting``: ``albedo * S + specular``.

    Scenes without roughness/F0 render diffuse only; ``scene.residual`` is not added (it belongs to
    the original image; :func:`relight` keeps it through the ratio form).

    Shape:
        output ``(B,3,H,W)``.
    """
    points = depth_to_points(scene.depth, scene.K)
    shading = diffuse_shading(scene.normals, lighting, points, visibility)
    radiance = scene.albedo * shading
    if scene.roughness is not None and scene.f0 is not None:
        radiance = radiance + specular_radiance(scene.normals, points, lighting, scene.roughness,
                                                scene.f0, visibility)
    return radiance


def ratio_trust(shading: Tensor) -> Tensor:
    """Weight ``t = S / (S + floor)`` of the ratio form against the additive form."""
    return shading / (shading + RATIO_SHADING_FLOOR)


def unclipped_diffuse(diffuse: Tensor, image_linear: Tensor, albedo: Tensor,
                      shading: Tensor) -> Tensor:
    """The diffuse radiance with camera clipping undone where the estimate says so.

    A clipped pixel only tells that the radiance was at least the recorded value, so it is
    replaced by ``max(D, A S)``, blended in as the brightest channel goes from
    :data:`NEAR_SATURATED_LINEAR` to :data:`SATURATED_LINEAR`.

    Shape:
        diffuse, image_linear, albedo: ``(B,3,H,W)``; shading ``(B,1|3,H,W)``.
    """
    brightest = image_linear.amax(dim=1, keepdim=True)
    clipped = ((brightest - NEAR_SATURATED_LINEAR)
               / (SATURATED_LINEAR - NEAR_SATURATED_LINEAR)).clamp(0.0, 1.0)
    return torch.lerp(diffuse, torch.maximum(diffuse, albedo * shading), clipped)


def relight_linear(image_linear: Tensor, scene: SceneEstimate, lighting: Lighting,
                   visibility: Tensor | None = None) -> Tensor:
    """Relight a linear image by the ratio form on its diffuse part.

    ``I' = (I - specular) * S'/S + specular'``, so texture, residual detail and anything the
    estimate got slightly wrong in albedo survive untouched. Where the old shading ``S`` is small
    the ratio is unreliable (noise over a tiny denominator), so the result blends smoothly, with
    weight ``t = S / (S + floor)`` (:data:`RATIO_SHADING_FLOOR`), toward the additive form
    ``I + albedo * (S' - S)``: the light added or removed, reflected by the albedo. Both forms
    give back ``I`` exactly when ``S' = S`` (up to :func:`unclipped_diffuse` on pixels the camera
    clipped).

    Shape:
        image_linear: ``(B,3,H,W)``; output ``(B,3,H,W)``.
    """
    points = depth_to_points(scene.depth, scene.K)
    new_shading = diffuse_shading(scene.normals, lighting, points, visibility)
    diffuse = image_linear
    if scene.specular is not None:
        diffuse = (diffuse - scene.specular).clamp_min(0.0)
    old_shading = scene.shading
    diffuse = unclipped_diffuse(diffuse, image_linear, scene.albedo, old_shading)
    trust = ratio_trust(old_shading)
    ratio = new_shading / old_shading.clamp_min(EPS)
    additive = diffuse + scene.albedo * (new_shading - old_shading)
    out = trust * diffuse * ratio + (1.0 - trust) * additive
    if scene.roughness is not None and scene.f0 is not None:
        out = out + specular_radiance(scene.normals, points, lighting, scene.roughness, scene.f0,
                                      visibility)
    return out


def relight(image: Tensor, lighting: Lighting, scene: SceneEstimate,
            visibility: Tensor | None = None) -> Tensor:
    """sRGB in, sRGB out: :func:`relight_linear` between the colour-space conversions.

    Values above 1 after relighting are clipped (a display image cannot hold them).

    Shape:
        image: ``(B,3,H,W)`` sRGB in [0, 1]; output ``(B,3,H,W)``.
    """
    linear = relight_linear(srgb_to_linear(image), scene, lighting, visibility)
    return linear_to_srgb_clipped(linear)
