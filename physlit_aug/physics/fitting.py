"""Fitting an image's own lighting: the SH design matrix, the regularised least-squares fit of
the shading and the ratio scene that relighting divides by.

The diffuse part of a linear image divided by its albedo is the observed shading ``S``; order-2
SH coefficients are fitted so that ``E(n) / pi ~ S`` (:func:`fit_linear_lighting`). Relighting
then multiplies by the ratio of the new lighting's shading to the fitted one's
(:func:`ratio_scene`). Everything is batched, unchecked (callers validate at the door:
:func:`physlit_aug.fit_lighting`) and computed strip by strip where memory must stay bounded.
"""

from __future__ import annotations

import copy
from dataclasses import fields

import torch
from torch import Tensor

from physlit_aug.physics.cached import zonal_factors
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.geometry import depth_to_points
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import sh_basis, sh_fit_regulariser
from physlit_aug.physics.shading import diffuse_shading

ALBEDO_FIT_FLOOR = 0.03
FIT_SMOOTHNESS = 0.03
"""Default ``smoothness`` of :func:`physlit_aug.fit_lighting`: the weight of the fitted shading's
mean squared gradient over all orientations (:func:`physlit_aug.physics.sh.sh_fit_regulariser`).
A view shows few orientations, and an unpenalised order-2 fit turns the unseen ones into deep
negative lobes that the ambient floor then fills with uniform light. Chosen on procedural rooms
(seeds 4000000+, ``benchmarks/relight_accuracy.py``'s measure) between the value best for
estimated scenes and the one best for true scenes; the benchmark reports on other rooms."""


def sh_basis_maps(normals: Tensor) -> Tensor:
    """The 9 SH basis functions at every pixel's normal, channel-first: ``(B,9,H*W)``.

    Equals ``sh_basis(normals.flatten(2).transpose(1, 2)).transpose(1, 2)``
    (:func:`physlit_aug.physics.sh.sh_basis`, DESIGN order), written one coefficient plane at a
    time, which on the CPU is several times faster than interleaving the 9 values per pixel. It
    is the design matrix of :func:`physlit_aug.fit_lighting` and what the mean basis and the
    ratio shading are computed from.

    Shape:
        ``(B,3,H,W) -> (B,9,H*W)``.

    Example:
        >>> n = torch.zeros(1, 3, 1, 2); n[:, 2] = -1
        >>> [round(v, 6) for v in sh_basis_maps(n)[0, :3, 0].tolist()]  # Y00, Y1-1 (y), Y10 (z)
        [0.282095, 0.0, -0.488603]
    """
    return sh_basis(normals.flatten(2), dim=1)


def row_strips(height: int, row_pixels: int, max_pixels: int | None) -> list[slice]:
    """Consecutive row ranges covering ``height`` rows, each with at most ``max_pixels`` pixels
    (``row_pixels`` per row, the batch included; at least one row); one range for None.

    Example:
        >>> row_strips(5, 10, 20)
        [slice(0, 2, None), slice(2, 4, None), slice(4, 5, None)]
    """
    if max_pixels is None:
        return [slice(0, height)]
    rows = max(1, max_pixels // max(1, row_pixels))
    return [slice(start, min(start + rows, height)) for start in range(0, height, rows)]


def scene_rows(scene: SceneEstimate, rows: slice) -> SceneEstimate:
    """The rows ``rows`` of every map of ``scene``, with ``K`` shifted (``cy - start``) so that
    every pixel keeps its camera ray; unchecked (the parts of a validated scene are valid).

    Everything the shading computes is per pixel, so shading the strips of a scene one by one
    gives the shading of the whole (this bounds the memory of huge images).
    """
    part = copy.copy(scene)
    for field in fields(scene):
        value = getattr(scene, field.name)
        if value is not None and field.name != "K":
            object.__setattr__(part, field.name, value[:, :, rows])
    K = scene.K.clone()
    K[:, 1, 2] -= rows.start or 0
    object.__setattr__(part, "K", K)
    return part


def fit_linear_lighting(image_linear: Tensor, scene: SceneEstimate, ridge: float = 1e-3,
                        basis: Tensor | None = None, max_pixels: int | None = None,
                        srgb: bool = False, smoothness: float = FIT_SMOOTHNESS) -> Lighting:
    """:func:`physlit_aug.fit_lighting` of a linear ``(B,3,H,W)`` image on a matching scene,
    unchecked, for callers that validated already (:class:`~physlit_aug.transforms.
    PhysicsRelight`). The
    normal equations are those of :func:`physlit_aug.physics.sh.sh_fit` (mean data term plus
    its penalty), built from the channel-first basis; the result agrees with it to float rounding.

    Args:
        image_linear: the image in linear RGB (sRGB with ``srgb=True``).
        scene: its scene estimate (same batch, size, device and dtype).
        ridge: Tikhonov weight.
        basis: ``sh_basis_maps(scene.normals)`` if already computed (not with ``max_pixels``).
        max_pixels: accumulate the normal equations over strips of rows with at most this many
            pixels (bounds the memory of huge images); None: in one pass.
        srgb: the image is sRGB and is linearised strip by strip (a whole linear copy of a huge
            image, and the temporaries of converting it, never exist).
        smoothness: weight of the shading's mean squared gradient over the sphere (see
            :data:`FIT_SMOOTHNESS`).
    """
    if basis is not None and max_pixels is not None:
        raise ValueError("fit_linear_lighting: give basis or max_pixels, not both")
    batch, _, height, width = image_linear.shape
    gram = rhs = count = None
    for rows in row_strips(height, batch * width, max_pixels):
        part = scene if max_pixels is None else scene_rows(scene, rows)
        diffuse = image_linear[:, :, rows]
        if srgb:
            diffuse = srgb_to_linear(diffuse)
        if part.specular is not None:
            diffuse = (diffuse - part.specular).clamp_min(0.0)
        valid = (part.albedo > ALBEDO_FIT_FLOOR).all(dim=1, keepdim=True)
        if part.mask is not None:
            valid = valid & part.mask
        observed = (diffuse / part.albedo.clamp_min(ALBEDO_FIT_FLOOR)).flatten(2)  # (B,3,N)
        design = sh_basis_maps(part.normals) if basis is None else basis  # (B,9,N)
        # Every map is finite (validated scene and image), so weights of 0 drop pixels exactly.
        weights = valid.flatten(2).to(design.dtype)  # (B,1,N)
        weighted = design * weights
        terms = (torch.bmm(weighted, design.transpose(1, 2)),
                 torch.bmm(weighted, observed.transpose(1, 2)), weights.sum(dim=2, keepdim=True))
        if gram is None or rhs is None or count is None:
            gram, rhs, count = terms
        else:
            gram, rhs, count = gram + terms[0], rhs + terms[1], count + terms[2]
    assert gram is not None and rhs is not None and count is not None
    count = count.clamp_min(1.0)  # (B,1,1)
    penalty = sh_fit_regulariser(ridge, smoothness, gram)
    coefficients = torch.linalg.solve(gram / count + penalty, rhs / count)  # (B,9,3)
    # Shading coefficients back to radiance: divided by A_l / pi.
    return Lighting(sh=coefficients / zonal_factors(gram.dtype, gram.device)[:, None])


def with_shading_unchecked(scene: SceneEstimate, shading: Tensor) -> SceneEstimate:
    """``scene`` with ``shading`` replaced, skipping the dataclass's validation (which costs more
    than the whole shading pass): every field comes from a validated scene, and ``shading`` is a
    clamped render of its normals, finite and of the right shape by construction."""
    updated = copy.copy(scene)
    object.__setattr__(updated, "shading", shading)
    return updated


def ratio_scene(scene: SceneEstimate, base: Lighting, basis: Tensor | None = None
                ) -> SceneEstimate:
    """``scene`` with its shading replaced by the shading of its fitted lighting ``base``.

    Relighting by the ratio ``S'(L') / S(L)`` of two renders of the same smooth lighting model (the
    quotient-image idea, Shashua & Riklin-Raviv 2001) changes only what the lighting change
    explains: parameters that change nothing give back the input exactly, and detail the model
    cannot represent (contact shadows, interreflections, estimation errors) is carried over instead
    of being re-shaded wrongly.

    Args:
        scene: the images' scene estimates.
        base: their lighting (an SH environment; discrete lights are rendered too).
        basis: ``sh_basis_maps(scene.normals)`` ``(B,9,H*W)`` if already computed; an SH-only
            ``base`` is then shaded by one small matrix product against it.
    """
    has_lights = base.num_point_lights + base.num_directional_lights > 0
    if basis is None or has_lights:
        points = depth_to_points(scene.depth, scene.K)
        shading = diffuse_shading(scene.normals, base, points)
    else:
        zonal = zonal_factors(basis.dtype, basis.device)[:, None]
        coefficients = (base.sh.to(basis.dtype) * zonal).transpose(1, 2)
        shading = torch.bmm(coefficients, basis).clamp_min_(0.0).view_as(scene.albedo)
    return with_shading_unchecked(scene, shading)
