"""``estimate(image)``: a :class:`~physlit_aug.physics.scene.SceneEstimate` from sRGB images.

Pipeline (batched, on any device, without gradients)::

    image -> [working resolution] -> depth estimator -> depth, K (or an assumed field of view)
          -> normals (the estimator's, or from depth with discontinuity-aware differences)
          -> intrinsic decomposer -> albedo A, shading S
          -> [full resolution] -> shading made consistent: S = argmin |A S - I|^2 (+ ridge to S)
          -> residual I - A S, all in linear RGB

Working resolution: depth networks and the decomposer run on the image resized so that its
longer side is at most ``max_side`` (default 512; the shorter side is kept >= 16), so their
memory and time are bounded by a ``512 x 512`` image whatever the input size. Outputs come back
at full resolution: depth and shading are upsampled bilinearly (shading is smooth), normals are
upsampled and renormalised, and the albedo is recomputed at full resolution as ``I / S``, so
paint edges stay sharp. Depth that the user gives (:class:`~physlit_aug.estimators.depth.
GivenDepth`, any estimator with ``resolution_free = True``) is used at full resolution, with
its normals computed there. Memory bound: beyond the fixed working-resolution part, the
full-resolution part holds a fixed number of per-pixel maps. The returned scene keeps 11
floats and a bool per pixel (45 bytes in float32, 23 with ``storage_dtype=torch.float16``);
the measured peak on the CPU, on top of the input, is about 95 bytes per pixel with a network
estimator and 135 with given depth (normals differentiated at full resolution), i.e. 0.4 and
0.55 GB for one 2048 x 2048 image. It grows linearly with the batch: chunk huge batches.

Images smaller than 16 pixels on a side are refused (no estimator here can say anything about
them; upsample them first if that is really wanted).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.estimators.base import (
    DepthEstimator,
    DepthPrediction,
    IntrinsicDecomposer,
    check_decomposition,
    check_depth_prediction,
    check_intrinsics,
    get_decomposer,
    get_depth_estimator,
    named_decomposer,
    named_depth_estimator,
)
from physlit_aug.estimators.depth import GivenDepth
from physlit_aug.estimators.retinex import least_squares_shading
from physlit_aug.image_types import image_to_batch
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.fallback import mirror_back, mirror_confidence
from physlit_aug.physics.geometry import (
    DEFAULT_FOV_DEG,
    depth_to_normals,
    intrinsics_from_fov,
    resize_intrinsics,
)
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.vectors import unit_or_facing

DEFAULT_DEPTH_ESTIMATOR = "bundled"
"""Depth estimator used when ``depth`` is not given (a registered name)."""

DEFAULT_DECOMPOSER = "bundled"
"""Intrinsic decomposer used when ``intrinsics`` is not given (a registered name): the bundled
network (albedo si-MSE 0.014 against Retinex's 0.073 on the same 16 held-out rooms,
``benchmarks/results/estimators_eval.md``). ``"retinex"`` needs no weights."""

DEFAULT_MAX_SIDE = 512
"""Longer side of the working resolution (see the module docstring for the memory bound)."""

MIN_IMAGE_SIDE = 16
"""Images with a shorter side below this are refused; the working resolution keeps it too."""

DEFAULT_DISCONTINUITY_THRESHOLD = 0.05
"""Relative depth jump per pixel treated as an object boundary when differentiating depth."""

SHADING_RIDGE = 1e-4
"""Weight of the decomposer's shading in the full-resolution least-squares shading."""

COMPUTE_DTYPES = (torch.float32, torch.float64)
STORAGE_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def working_size(height: int, width: int, max_side: int = DEFAULT_MAX_SIDE,
                 min_side: int = MIN_IMAGE_SIDE) -> tuple[int, int]:
    """Size at which the estimators run: longer side at most ``max_side``, aspect kept, shorter
    side not below ``min_side`` (which wins for extreme aspect ratios); never upsampled.

    Example:
        >>> working_size(1024, 2048), working_size(300, 400), working_size(20, 4000)
        ((256, 512), (300, 400), (16, 3200))
    """
    scale = min(1.0, max(max_side / max(height, width), min_side / min(height, width)))
    return max(1, round(height * scale)), max(1, round(width * scale))



def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Area average when shrinking, bilinear when growing."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if size[0] <= x.shape[-2] and size[1] <= x.shape[-1]:
        return F.interpolate(x, size=size, mode="area")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def _resize_mask(mask: Tensor, size: tuple[int, int]) -> Tensor:
    """A pixel of the resized mask is valid only if everything it covers is."""
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    if size[0] <= mask.shape[-2] and size[1] <= mask.shape[-1]:
        return F.interpolate(mask.float(), size=size, mode="area") > 1.0 - 1e-6
    return F.interpolate(mask.float(), size=size, mode="nearest") > 0.5


def _camera(K: Tensor | None, fov_deg: float | Tensor | None, batch: int, height: int,
            width: int, device: torch.device, dtype: torch.dtype) -> Tensor | None:
    """The user's intrinsics at full resolution, ``(B,3,3)``, or ``None``."""
    if K is not None and fov_deg is not None:
        raise ValueError("give K or fov_deg, not both")
    if K is not None:
        K = check_intrinsics("K", K, batch).to(device=device, dtype=dtype)
        return K.expand(batch, 3, 3)
    if fov_deg is not None:
        fov = fov_deg if isinstance(fov_deg, Tensor) else torch.tensor(float(fov_deg))
        fov = fov.detach().reshape(-1).to(device=device, dtype=dtype)
        if fov.numel() not in (1, batch):
            raise ValueError(f"fov_deg has {fov.numel()} values for a batch of {batch}")
        if not bool(((fov > 0) & (fov < 180)).all()):
            raise ValueError(f"fov_deg must lie in (0, 180) degrees, got {fov.tolist()}")
        return intrinsics_from_fov(fov, height, width, batch_size=batch)
    return None


def _normals(prediction: DepthPrediction, depth: Tensor, K: Tensor,
             discontinuity_threshold: float | None) -> Tensor:
    """The estimator's unit normals, or those of its depth."""
    if prediction.normals is not None:
        return unit_or_facing(prediction.normals.to(device=depth.device, dtype=depth.dtype))
    return depth_to_normals(depth, K, discontinuity_threshold)


def _depth_estimator(depth: object) -> DepthEstimator:
    if depth is None:
        return named_depth_estimator(DEFAULT_DEPTH_ESTIMATOR)
    if isinstance(depth, Tensor):
        return GivenDepth(depth)
    if isinstance(depth, str):
        return named_depth_estimator(depth)
    return get_depth_estimator(depth)  # type: ignore[arg-type]


@torch.no_grad()
def estimate(
    image: Tensor,
    depth: str | DepthEstimator | Tensor | None = None,
    intrinsics: str | IntrinsicDecomposer | None = None,
    K: Tensor | None = None,
    fov_deg: float | Tensor | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    storage_dtype: torch.dtype | None = None,
    *,
    max_side: int = DEFAULT_MAX_SIDE,
    discontinuity_threshold: float | None = DEFAULT_DISCONTINUITY_THRESHOLD,
    mirror: bool = True,
) -> SceneEstimate:
    """Estimate depth, normals, albedo and shading of sRGB images (see the module docstring).

    Args:
        image: ``(3,H,W)`` or ``(B,3,H,W)`` sRGB, float in ``[0, 1]`` or uint8; ``H, W >= 16``.
        depth: the depth source: a registered name or ``"name:argument"`` (``"midas:/repo"``,
            ``"hf:/model_dir"``), a :class:`~physlit_aug.estimators.base.DepthEstimator`, or a
            depth tensor ``(B,1,H,W)``/``(1,H,W)`` (wrapped in :class:`~physlit_aug.estimators.
            depth.GivenDepth`). Default :data:`DEFAULT_DEPTH_ESTIMATOR`.
        intrinsics: the intrinsic-image decomposer (not the camera): a registered name or a
            :class:`~physlit_aug.estimators.base.IntrinsicDecomposer`. Default
            :data:`DEFAULT_DECOMPOSER`.
        K: camera intrinsics ``(3,3)``/``(B,3,3)`` of the full-resolution image; they override
            any the depth estimator provides.
        fov_deg: horizontal field of view in degrees instead of ``K``. With neither and no
            ``K`` from the estimator, :data:`~physlit_aug.physics.geometry.DEFAULT_FOV_DEG`.
        device: where to compute (default: the image's device). The result lives there.
        dtype: compute dtype, float32 or float64.
        storage_dtype: dtype of the returned float maps (``torch.float16`` halves a cache);
            default ``dtype``.
        max_side: longer side of the working resolution.
        discontinuity_threshold: relative depth jump treated as a boundary when computing
            normals from depth (``None``: plain central differences).
        mirror: also run the depth estimator on the left-right mirrored image: the normals are
            the mean of the two estimates and ``confidence`` their agreement
            (:func:`~physlit_aug.physics.fallback.mirror_confidence`), so that a relight keeps
            only the smooth part of its change where they disagree; a pixel is without a
            surface (sky) only where both estimates say so. Not for depth given at full
            resolution (a :class:`~physlit_aug.estimators.depth.GivenDepth` scene has no
            confidence: it is trusted).

    Returns:
        A batched :class:`SceneEstimate` (batch 1 for a single image) at the image's
        resolution with ``depth``, ``normals``, ``albedo``, ``shading`` (``I = A S`` in linear
        RGB where the albedo is not clipped), ``K``, ``residual = I - A S``, ``mask`` (the
        pixels with a surface: valid depth, not sky) and, with ``mirror``, ``confidence``.

    Raises:
        ValueError / TypeError: invalid arguments (named in the message), an image below 16
            pixels on a side. EstimatorNotAvailableError: the default depth network is not part
            of this version (the message says what to pass).

    Example:
        >>> img = torch.rand(3, 32, 48)
        >>> scene = estimate(img, depth=torch.full((1, 32, 48), 2.0), fov_deg=60.0)
        >>> scene.albedo.shape, scene.normals[0, :, 16, 24].tolist()
        (torch.Size([1, 3, 32, 48]), [0.0, 0.0, -1.0])
    """
    batch_image, _, _ = image_to_batch("image", image)
    if dtype not in COMPUTE_DTYPES:
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype} "
                        "(use storage_dtype= for a half-precision result)")
    if storage_dtype is not None and storage_dtype not in STORAGE_DTYPES:
        raise TypeError(f"storage_dtype must be one of {STORAGE_DTYPES}, got {storage_dtype}")
    if not isinstance(max_side, int) or max_side < MIN_IMAGE_SIDE:
        raise ValueError(f"max_side must be an int >= {MIN_IMAGE_SIDE}, got {max_side!r}")
    target = torch.device(device) if device is not None else batch_image.device
    batch_image = batch_image.to(device=target, dtype=dtype)
    batch, _, height, width = batch_image.shape
    if min(height, width) < MIN_IMAGE_SIDE:
        raise ValueError(
            f"image is {height}x{width} pixels; estimate() needs at least {MIN_IMAGE_SIDE} on "
            "each side (upsample it first, e.g. with torch.nn.functional.interpolate)")
    full = (height, width)
    work = working_size(height, width, max_side)
    user_K = _camera(K, fov_deg, batch, height, width, target, dtype)
    estimator = _depth_estimator(depth)
    spec = intrinsics if intrinsics is not None else DEFAULT_DECOMPOSER
    decomposer = named_decomposer(spec) if isinstance(spec, str) else get_decomposer(spec)

    work_image = _resize(batch_image, work)
    at_full = bool(getattr(estimator, "resolution_free", False))
    pred_size = full if at_full else work
    # A known camera goes to an estimator that can use it (its rays, not an assumed fov).
    camera: dict[str, Tensor] = {}
    if user_K is not None and getattr(estimator, "takes_camera", False):
        camera["K"] = user_K if at_full else resize_intrinsics(user_K, full, work)
    prediction = check_depth_prediction(
        "depth estimator output", estimator(batch_image if at_full else work_image, **camera),
        batch, *pred_size)
    pred_depth = prediction.depth.to(device=target, dtype=dtype)
    if user_K is not None:
        K_full = user_K
    elif prediction.K is not None:
        K_full = resize_intrinsics(prediction.K.to(device=target, dtype=dtype).expand(
            batch, 3, 3), pred_size, full)
    else:
        K_full = intrinsics_from_fov(DEFAULT_FOV_DEG, height, width, batch_size=batch,
                                     device=target, dtype=dtype)
    K_work = resize_intrinsics(K_full, full, work)
    K_pred = K_full if at_full else K_work
    mask_pred = (torch.ones_like(pred_depth, dtype=torch.bool) if prediction.mask is None
                 else prediction.mask.to(target))
    normals_pred = _normals(prediction, pred_depth, K_pred, discontinuity_threshold)
    confidence_full = None
    if mirror and not at_full:
        # Test-time mirroring: the mean normal is more accurate than either, and where the two
        # disagree the estimate is not to be trusted (physlit_aug.physics.fallback).
        K_mirrored = K_pred.clone()
        K_mirrored[:, 0, 2] = (pred_size[1] - 1) - K_pred[:, 0, 2]
        mirrored = check_depth_prediction(
            "depth estimator output (mirrored image)",
            estimator(work_image.flip(-1), **({"K": K_mirrored} if camera else {})), batch,
            *pred_size)
        normals_back = mirror_back(_normals(mirrored, mirrored.depth.to(device=target, dtype=dtype),
                                            K_mirrored, discontinuity_threshold))
        confidence_full = _resize(mirror_confidence(normals_pred, normals_back),
                                  full).clamp(0.0, 1.0)
        normals_pred = unit_or_facing(normals_pred + normals_back)
        if prediction.mask is not None and mirrored.mask is not None:
            # No surface only where both views say so: a false sky costs more than a missed one.
            mask_pred = mask_pred | mirrored.mask.to(target).flip(-1)

    depth_full = _resize(pred_depth, full)
    normals_full = unit_or_facing(_resize(normals_pred, full))
    mask_full = _resize_mask(mask_pred, full)
    normals_work = unit_or_facing(_resize(normals_pred, work))

    albedo_work, shading_work = check_decomposition(
        "intrinsic decomposer output", *decomposer(work_image, normals_work), batch, *work)
    albedo_work = albedo_work.to(device=target, dtype=dtype)
    shading_work = shading_work.to(device=target, dtype=dtype)

    image_linear = srgb_to_linear(batch_image)
    if work == full:
        albedo = albedo_work.clamp(0.0, 1.0)
        prior = shading_work
    else:
        prior = _resize(shading_work, full)
        albedo = (image_linear / prior.clamp_min(SHADING_RIDGE)).clamp(0.0, 1.0)
        # Where the shading is ~0 (unlit), I / S says nothing about albedo: keep the decomposer's.
        dark = prior <= SHADING_RIDGE
        albedo = torch.where(dark, _resize(albedo_work, full).clamp(0.0, 1.0), albedo)
    shading = least_squares_shading(image_linear, albedo, prior, ridge=SHADING_RIDGE)
    residual = image_linear - albedo * shading
    scene = SceneEstimate(depth=depth_full, normals=normals_full, albedo=albedo,
                          shading=shading, K=K_full, residual=residual, mask=mask_full,
                          confidence=confidence_full)
    if storage_dtype is not None and storage_dtype != dtype:
        scene = scene.to(dtype=storage_dtype)
    return scene
