"""Public image-level entry points: ``render``, ``relight`` and ``fit_lighting``.

They validate at the door (shape, dtype, range, NaN, batch agreement), accept a single image
``(3,H,W)`` or a batch ``(B,3,H,W)``, float in [0, 1] or uint8, and return the same layout and
dtype. The maths lives in :mod:`physlit_aug.physics`.
"""

from __future__ import annotations

import copy
from dataclasses import fields, replace

import torch
from torch import Tensor

from physlit_aug import checks
from physlit_aug.image_types import to_float
from physlit_aug.physics import shading
from physlit_aug.physics.cached import zonal_factors
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.lights import DirectionalLights, Lighting, PointLights
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import sh_basis, sh_fit_regulariser

ALBEDO_FIT_FLOOR = 0.03
FIT_SMOOTHNESS = 0.03
"""Default ``smoothness`` of :func:`fit_lighting`: the weight of the fitted shading's mean squared
gradient over all orientations (:func:`physlit_aug.physics.sh.sh_fit_regulariser`). A view shows
few orientations, and an unpenalised order-2 fit turns the unseen ones into deep negative lobes
that the ambient floor then fills with uniform light. Chosen on procedural rooms (seeds 4000000+,
``benchmarks/relight_accuracy.py``'s measure) between the value best for estimated scenes and the
one best for true scenes; the benchmark reports on other rooms."""


def image_to_batch(name: str, image: object) -> tuple[Tensor, bool, torch.dtype]:
    """Validate an sRGB image tensor; return it as float ``(B,3,H,W)``, whether it was unbatched,
    and its original dtype.
    """
    image = checks.check_tensor(name, image)
    if image.ndim not in (3, 4):
        raise ValueError(f"{name} must have shape (3,H,W) or (B,3,H,W), got {tuple(image.shape)}")
    unbatched = image.ndim == 3
    batch = image[None] if unbatched else image
    if batch.shape[1] != 3:
        raise ValueError(
            f"{name} must have 3 channels in dim {0 if unbatched else 1} (channel-first RGB), "
            f"got shape {tuple(image.shape)}"
        )
    return to_float(name, batch), unbatched, image.dtype


def batch_to_image(batch: Tensor, unbatched: bool, dtype: torch.dtype) -> Tensor:
    """Inverse of :func:`image_to_batch`."""
    if dtype == torch.uint8:
        batch = (batch.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    else:
        batch = batch.to(dtype)
    return batch[0] if unbatched else batch


def match_lighting(lighting: object, batch: int, device: torch.device,
                   dtype: torch.dtype) -> Lighting:
    """Check ``lighting`` and expand a batch-1 lighting to ``batch`` (explicitly, not silently)."""
    if not isinstance(lighting, Lighting):
        raise TypeError(f"lighting must be a physlit_aug.Lighting, got {type(lighting).__name__}")
    lighting = lighting.to(device=device, dtype=dtype)
    if lighting.batch_size == batch:
        return lighting
    if lighting.batch_size != 1:
        raise ValueError(
            f"lighting has batch size {lighting.batch_size}; expected {batch} or 1 (shared)"
        )
    points = lighting.point_lights
    suns = lighting.directional_lights
    return Lighting(
        sh=lighting.sh.expand(batch, -1, -1),
        point_lights=None if points is None else PointLights(
            points.position.expand(batch, -1, -1), points.intensity.expand(batch, -1, -1)),
        directional_lights=None if suns is None else DirectionalLights(
            suns.direction.expand(batch, -1, -1), suns.irradiance.expand(batch, -1, -1)),
    )


def match_scene(scene: object, batch: int, height: int, width: int, device: torch.device,
                dtype: torch.dtype) -> SceneEstimate:
    if not isinstance(scene, SceneEstimate):
        raise TypeError(f"scene must be a physlit_aug.SceneEstimate, got {type(scene).__name__}")
    if scene.batch_size != batch:
        raise ValueError(f"scene has batch size {scene.batch_size}, image has {batch}")
    if scene.size != (height, width):
        raise ValueError(f"scene has size {scene.size}, image has {(height, width)}")
    if scene.device != device or scene.depth.dtype != dtype:
        scene = scene.to(device=device, dtype=dtype)
    return scene


def _check_visibility(visibility: Tensor | None, lighting: Lighting, batch: int, height: int,
                      width: int) -> None:
    if visibility is None:
        return
    checks.check_tensor("visibility", visibility)
    lights = lighting.num_point_lights + lighting.num_directional_lights
    checks.check_shape("visibility", visibility, (batch, lights, height, width))
    checks.check_finite_in_range("visibility", visibility, 0.0, 1.0)


def render(scene: SceneEstimate, lighting: Lighting, visibility: Tensor | None = None) -> Tensor:
    """Linear radiance ``(B,3,H,W)`` of ``scene`` under ``lighting`` (see
    :func:`physlit_aug.physics.shading.render`).

    Example:
        >>> import physlit_aug as pa
        >>> n = torch.zeros(1, 3, 2, 2); n[:, 2] = -1
        >>> scene = pa.SceneEstimate(depth=torch.ones(1, 1, 2, 2), normals=n,
        ...     albedo=torch.full((1, 3, 2, 2), 0.5), shading=torch.ones(1, 1, 2, 2),
        ...     K=torch.eye(3)[None])
        >>> sh = torch.zeros(1, 9, 3); sh[:, 0] = 1 / 0.282095  # L(w) = 1 everywhere
        >>> pa.render(scene, pa.Lighting(sh=sh))[0, :, 0, 0]  # albedo * E / pi = 0.5 * 1
        tensor([0.5000, 0.5000, 0.5000])
    """
    if not isinstance(scene, SceneEstimate):
        raise TypeError(f"scene must be a physlit_aug.SceneEstimate, got {type(scene).__name__}")
    batch = scene.batch_size
    height, width = scene.size
    lighting = match_lighting(lighting, batch, scene.device, scene.depth.dtype)
    _check_visibility(visibility, lighting, batch, height, width)
    return shading.render(scene, lighting, visibility)


def relight(image: Tensor, lighting: Lighting, scene: SceneEstimate | None = None,
            visibility: Tensor | None = None) -> Tensor:
    """Relight an sRGB image under ``lighting`` given its ``scene`` estimate.

    Args:
        image: ``(3,H,W)`` or ``(B,3,H,W)`` sRGB, float in [0, 1] or uint8.
        lighting: target lighting, batch ``B`` or 1.
        scene: the image's :class:`SceneEstimate`; estimated with the default estimators
            (:func:`physlit_aug.estimate`) when not given.
        visibility: optional per-light visibility ``(B,N+M,H,W)`` (shadows).

    Returns:
        The relit image, same shape, dtype and device as ``image``.
    """
    batch, unbatched, dtype = image_to_batch("image", image)
    if scene is None:
        # Imported here: the estimators use this module's image checks.
        from physlit_aug.estimators.api import estimate

        scene = estimate(batch)
    work_dtype = batch.dtype
    b, _, height, width = batch.shape
    scene = match_scene(scene, b, height, width, batch.device, work_dtype)
    lighting = match_lighting(lighting, b, batch.device, work_dtype)
    _check_visibility(visibility, lighting, b, height, width)
    out = shading.relight(batch, lighting, scene, visibility)
    return batch_to_image(out, unbatched, dtype)


def sh_basis_maps(normals: Tensor) -> Tensor:
    """The 9 SH basis functions at every pixel's normal, channel-first: ``(B,9,H*W)``.

    Equals ``sh_basis(normals.flatten(2).transpose(1, 2)).transpose(1, 2)``
    (:func:`physlit_aug.physics.sh.sh_basis`, DESIGN order), written one coefficient plane at a
    time, which on the CPU is several times faster than interleaving the 9 values per pixel. It
    is the design matrix of :func:`fit_lighting` and what the mean basis and the ratio shading
    are computed from.

    Shape:
        ``(B,3,H,W) -> (B,9,H*W)``.

    Example:
        >>> n = torch.zeros(1, 3, 1, 2); n[:, 2] = -1
        >>> [round(v, 6) for v in sh_basis_maps(n)[0, :3, 0].tolist()]  # Y00, Y1-1 (y), Y10 (z)
        [0.282095, 0.0, -0.488603]
    """
    return sh_basis(normals.flatten(2), dim=1)


def fit_lighting(image: Tensor, scene: SceneEstimate, ridge: float = 1e-3,
                 smoothness: float = FIT_SMOOTHNESS) -> Lighting:
    """Least-squares SH lighting that explains ``image`` given ``scene`` (albedo and normals).

    The diffuse part of the linear image divided by albedo is the observed shading ``S``; SH
    coefficients are fitted so that ``E(n) / pi ~ S`` over pixels with albedo above
    :data:`ALBEDO_FIT_FLOOR` (and inside ``scene.mask``), by the regularised normal equations of
    :func:`physlit_aug.physics.sh.sh_fit` (``ridge`` and ``smoothness`` as there; see
    :data:`FIT_SMOOTHNESS`).

    Returns:
        :class:`Lighting` with ``sh`` only, batch ``B``.
    """
    batch, _, _ = image_to_batch("image", image)
    b, _, height, width = batch.shape
    scene = match_scene(scene, b, height, width, batch.device, batch.dtype)
    return fit_linear_lighting(srgb_to_linear(batch), scene, ridge, smoothness=smoothness)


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
    """:func:`fit_lighting` of a linear ``(B,3,H,W)`` image on a matching scene, unchecked.

    For callers that validated already (:class:`~physlit_aug.transforms.PhysicsRelight`). The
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


def with_shading(scene: SceneEstimate, shading_map: Tensor) -> SceneEstimate:
    """A copy of ``scene`` whose ``shading`` is replaced (validated by the dataclass)."""
    return replace(scene, shading=shading_map)
