"""Public image-level entry points: ``render``, ``relight`` and ``fit_lighting``.

They validate at the door (shape, dtype, range, NaN, batch agreement), accept a single image
``(3,H,W)`` or a batch ``(B,3,H,W)``, float in [0, 1] or uint8, and return the same layout and
dtype. The maths lives in :mod:`physlit_aug.physics` (the fit in
:mod:`physlit_aug.physics.fitting`).
"""

from __future__ import annotations

import sys
import warnings
from typing import Any

from torch import Tensor

from physlit_aug import checks
from physlit_aug.estimators.api import estimate
from physlit_aug.image_types import batch_to_image, image_to_batch
from physlit_aug.physics import shading
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.fallback import Fallback
from physlit_aug.physics.fitting import ALBEDO_FIT_FLOOR, FIT_SMOOTHNESS, fit_linear_lighting
from physlit_aug.physics.lights import Lighting, match_lighting
from physlit_aug.physics.scene import SceneEstimate, match_scene

__all__ = ["ALBEDO_FIT_FLOOR", "FIT_SMOOTHNESS", "fit_lighting", "relight", "render"]

_MOVED = {
    "image_to_batch": "physlit_aug.image_types",
    "batch_to_image": "physlit_aug.image_types",
    "match_lighting": "physlit_aug.physics.lights",
    "match_scene": "physlit_aug.physics.scene",
    "sh_basis_maps": "physlit_aug.physics.fitting",
    "row_strips": "physlit_aug.physics.fitting",
    "scene_rows": "physlit_aug.physics.fitting",
    "fit_linear_lighting": "physlit_aug.physics.fitting",
}


def __getattr__(name: str) -> Any:
    """The fitting and batch helpers that lived here, with a deprecation warning."""
    if name not in _MOVED:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(f"physlit_aug.relighting.{name} is deprecated; import it from {_MOVED[name]}",
                  DeprecationWarning, stacklevel=2)
    return getattr(sys.modules[_MOVED[name]], name)  # each imported above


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
        >>> import torch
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

    Where ``scene.confidence`` is low, only the smooth part of the change is kept; pixels
    outside ``scene.mask`` (sky, void) keep their values (:mod:`physlit_aug.physics.fallback`).

    Returns:
        The relit image, same shape, dtype and device as ``image``.
    """
    batch, unbatched, dtype = image_to_batch("image", image)
    if scene is None:
        scene = estimate(batch)
    work_dtype = batch.dtype
    b, _, height, width = batch.shape
    scene = match_scene(scene, b, height, width, batch.device, work_dtype)
    lighting = match_lighting(lighting, b, batch.device, work_dtype)
    _check_visibility(visibility, lighting, b, height, width)
    out = shading.relight(batch, lighting, scene, visibility)
    fallback = Fallback.of_scene(batch, scene.confidence, scene.mask)
    if fallback is not None:
        out = fallback(out)
    return batch_to_image(out, unbatched, dtype)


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
