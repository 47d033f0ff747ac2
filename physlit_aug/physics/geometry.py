"""Pinhole camera geometry: intrinsics, back-projection of depth, and surface normals.

Conventions (see DESIGN.md): the camera frame is OpenCV's, x right, y down, z forward; depth is
z-depth; pixel ``(u, v)`` (``u`` the column, ``v`` the row) has its centre at integer
coordinates, so the principal point of an ideal camera is ``((W - 1) / 2, (H - 1) / 2)``.
Normals are unit vectors facing the camera (``dot(n, p) < 0`` for a visible point ``p``); a wall
facing the camera has normal ``(0, 0, -1)``.

Field of view: the horizontal field of view spans the full width of the image, ``W`` pixels of
width 1 from ``u = -0.5`` to ``u = W - 0.5``, hence ``fx = (W / 2) / tan(fov / 2)`` (``W``, not
``W - 1``) in :func:`intrinsics_from_fov` and its exact inverse :func:`fov_from_intrinsics`.

References:
    R. Hartley, A. Zisserman, "Multiple View Geometry in Computer Vision", 2nd ed., 2004,
    section 6.1 (the pinhole camera and its calibration matrix).
    R. Ranftl et al., "Towards Robust Monocular Depth Estimation: Mixing Datasets for Zero-shot
    Cross-dataset Transfer" (MiDaS), TPAMI 2022 (affine-invariant inverse depth).
    I. Sobel, G. Feldman, "A 3x3 Isotropic Gradient Operator for Image Processing", 1968.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from physlit_aug.physics.color import luminance
from physlit_aug.physics.vectors import length

DEFAULT_FOV_DEG = 60.0
"""Horizontal field of view assumed when the intrinsics of an image are unknown."""

EPS = 1e-6
"""Guard for divisions (percentile ranges, inverse depth)."""

DEFAULT_PERCENTILES = (2.0, 98.0)
"""Robust range of :func:`inverse_depth_to_depth`: the low and high percentiles of the input."""

def intrinsics_from_fov(
    fov_deg: float | Tensor,
    height: int,
    width: int,
    batch_size: int = 1,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Pinhole intrinsics of a camera with square pixels and a given horizontal field of view.

    ``fx = fy = (W / 2) / tan(fov / 2)``, ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``, no skew.

    Args:
        fov_deg: horizontal field of view in degrees, in ``(0, 180)``; a float, a 0-d tensor or a
            ``(B,)`` tensor (one per image).
        height: image height ``H`` in pixels.
        width: image width ``W`` in pixels.
        batch_size: ``B`` when ``fov_deg`` is a single value (ignored otherwise unless it
            disagrees with the length of ``fov_deg``).
        device: device of the result; defaults to that of ``fov_deg`` (a tensor) or the CPU.
        dtype: dtype of the result; defaults to that of ``fov_deg`` (a float tensor) or torch's
            default dtype.

    Returns:
        ``K``, ``(B,3,3)``.

    Raises:
        ValueError: if ``fov_deg`` has several values and ``batch_size`` is neither 1 nor their
            number.

    Shape:
        ``() or (B,) -> (B,3,3)``

    Reference:
        Hartley & Zisserman 2004, eq. 6.4.

    Example:
        >>> K = intrinsics_from_fov(90.0, height=3, width=4)
        >>> K.shape, round(float(K[0, 0, 0]), 6), float(K[0, 0, 2]), float(K[0, 1, 2])
        (torch.Size([1, 3, 3]), 2.0, 1.5, 1.0)
    """
    if isinstance(fov_deg, Tensor):
        if dtype is None:
            dtype = fov_deg.dtype if fov_deg.is_floating_point() else torch.get_default_dtype()
        fov = fov_deg.to(device=fov_deg.device if device is None else device, dtype=dtype)
        fov = fov.reshape(-1)
    else:
        fov = torch.tensor([float(fov_deg)], device=device, dtype=dtype)
    if fov.numel() == 1:
        fov = fov.expand(batch_size)
    elif batch_size not in (1, fov.numel()):
        raise ValueError(
            f"fov_deg has {fov.numel()} values but batch_size is {batch_size}; "
            "expected 1 or the number of values"
        )
    focal = (width / 2.0) / torch.tan(torch.deg2rad(fov) / 2.0)
    zero = torch.zeros_like(focal)
    one = torch.ones_like(focal)
    cx = torch.full_like(focal, (width - 1) / 2.0)
    cy = torch.full_like(focal, (height - 1) / 2.0)
    rows = (
        torch.stack([focal, zero, cx], dim=-1),
        torch.stack([zero, focal, cy], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    )
    return torch.stack(rows, dim=-2)


def fov_from_intrinsics(K: Tensor, width: int) -> Tensor:
    """Horizontal field of view in degrees, ``2 atan((W / 2) / fx)``; inverse of
    :func:`intrinsics_from_fov`.

    Args:
        K: intrinsics ``(B,3,3)``.
        width: image width ``W`` in pixels.

    Returns:
        The field of view in degrees, ``(B,)``.

    Shape:
        ``(B,3,3) -> (B,)``

    Reference:
        Hartley & Zisserman 2004, section 6.1.

    Example:
        >>> K = intrinsics_from_fov(torch.tensor([50.0, 70.0]), height=48, width=64)
        >>> [round(v, 4) for v in fov_from_intrinsics(K, width=64).tolist()]
        [50.0, 70.0]
    """
    return torch.rad2deg(2.0 * torch.atan((width / 2.0) / K[..., 0, 0]))


def depth_to_points(depth: Tensor, K: Tensor) -> Tensor:
    """Back-project a z-depth map to camera-frame points, ``P = z K^-1 (u, v, 1)^T``.

    Pixel ``(u, v)`` sits at integer coordinates (column ``u``, row ``v``). With skew
    ``s = K[0,1]``: ``y = (v - cy) z / fy``, ``x = (u - cx - s y / z) z / fx``.

    Args:
        depth: z-depth ``(B,1,H,W)``.
        K: intrinsics ``(B,3,3)`` (or ``(1,3,3)``, shared by the batch).

    Returns:
        Points ``(B,3,H,W)`` with ``points[:, 2] == depth[:, 0]``.

    Shape:
        ``(B,1,H,W), (B,3,3) -> (B,3,H,W)``

    Reference:
        Hartley & Zisserman 2004, eq. 6.8 (back-projection of a pixel to its ray).

    Example:
        >>> K = intrinsics_from_fov(90.0, height=3, width=3)
        >>> depth_to_points(torch.ones(1, 1, 3, 3), K)[0, :, 0, 0]  # top-left pixel
        tensor([-0.6667, -0.6667,  1.0000])
    """
    height, width = depth.shape[-2:]
    u = torch.arange(width, device=depth.device, dtype=depth.dtype).view(1, 1, width)
    v = torch.arange(height, device=depth.device, dtype=depth.dtype).view(1, height, 1)
    fx = K[..., 0, 0].reshape(-1, 1, 1)
    skew = K[..., 0, 1].reshape(-1, 1, 1)
    cx = K[..., 0, 2].reshape(-1, 1, 1)
    fy = K[..., 1, 1].reshape(-1, 1, 1)
    cy = K[..., 1, 2].reshape(-1, 1, 1)
    y_ray = (v - cy) / fy
    x_ray = (u - cx - skew * y_ray) / fx
    z = depth[:, 0]
    x = x_ray * z
    return torch.stack([x, y_ray * z, z.expand_as(x)], dim=1)


def _tangents(points: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    """Forward and backward differences of ``points`` along ``dim``, same size as ``points``.

    At the first (last) index the backward (forward) difference does not exist and the one-sided
    difference on the other side takes its place.
    """
    size = points.shape[dim]
    diff = points.diff(dim=dim)
    forward = torch.cat([diff, diff.narrow(dim, size - 2, 1)], dim=dim)
    backward = torch.cat([diff.narrow(dim, 0, 1), diff], dim=dim)
    return forward, backward


def _tangent(points: Tensor, dim: int, discontinuity_threshold: float | None) -> Tensor:
    """Per-pixel derivative of ``points`` along ``dim``: central, one-sided at discontinuities."""
    forward, backward = _tangents(points, dim)
    central = 0.5 * (forward + backward)
    if discontinuity_threshold is None:
        return central
    depth = points[:, 2:3].abs().clamp_min(EPS)
    jump_forward = forward[:, 2:3].abs() / depth
    jump_backward = backward[:, 2:3].abs() / depth
    smoother = torch.where(jump_backward < jump_forward, backward, forward)
    discontinuous = torch.maximum(jump_forward, jump_backward) > discontinuity_threshold
    return torch.where(discontinuous, smoother, central)


def points_to_normals(points: Tensor, discontinuity_threshold: float | None = None) -> Tensor:
    """Unit surface normals of a camera-frame point map from finite-difference tangents.

    ``n = normalize(dP/dv x dP/du)`` with central differences inside the image and one-sided ones
    on the border rows and columns, so the output has the input's size. The normal is then flipped
    where needed so that it faces the camera (``dot(n, p) <= 0``). Where the tangents are degenerate
    (zero cross product) the normal is ``(0, 0, -1)``.

    Since every difference is a chord between two points of the surface, a plane gets its exact
    normal at every pixel, border included.

    Args:
        points: camera-frame points ``(B,3,H,W)`` with ``H, W >= 2``.
        discontinuity_threshold: if given, a pixel whose relative depth jump
            ``|z_neighbour - z| / z`` to either neighbour along an axis exceeds it uses, along that
            axis, the one-sided difference toward the neighbour with the smaller jump, so normals do
            not smear across object boundaries. ``None`` (default) always uses central differences.

    Returns:
        Normals ``(B,3,H,W)``, unit length, facing the camera.

    Shape:
        ``(B,3,H,W) -> (B,3,H,W)``

    Reference:
        Hartley & Zisserman 2004 (camera frame); the normal of a parametric surface is the cross
        product of its tangents (do Carmo, "Differential Geometry of Curves and Surfaces", 1976,
        section 2-4).

    Example:
        >>> K = intrinsics_from_fov(60.0, height=4, width=5)
        >>> normals = points_to_normals(depth_to_points(torch.full((1, 1, 4, 5), 2.0), K))
        >>> normals.shape, normals[0, :, 1, 2].tolist()
        (torch.Size([1, 3, 4, 5]), [0.0, 0.0, -1.0])
    """
    d_du = _tangent(points, -1, discontinuity_threshold)
    d_dv = _tangent(points, -2, discontinuity_threshold)
    normals = torch.linalg.cross(d_dv, d_du, dim=1)
    facing = torch.where((normals * points).sum(dim=1, keepdim=True) > 0.0, -1.0, 1.0)
    normals = normals * facing.to(normals.dtype)
    norm = length(normals)
    degenerate = norm <= 0.0
    unit = normals / torch.where(degenerate, torch.ones_like(norm), norm)
    toward_camera = torch.zeros_like(unit)
    toward_camera[:, 2] = -1.0
    return torch.where(degenerate, toward_camera, unit)


def depth_to_normals(
    depth: Tensor, K: Tensor, discontinuity_threshold: float | None = None
) -> Tensor:
    """Normals of a depth map: :func:`points_to_normals` of :func:`depth_to_points`.

    Args:
        depth: z-depth ``(B,1,H,W)``.
        K: intrinsics ``(B,3,3)``.
        discontinuity_threshold: see :func:`points_to_normals`.

    Returns:
        Unit normals ``(B,3,H,W)`` facing the camera.

    Shape:
        ``(B,1,H,W), (B,3,3) -> (B,3,H,W)``

    Reference:
        See :func:`depth_to_points` and :func:`points_to_normals`.

    Example:
        >>> K = intrinsics_from_fov(60.0, height=4, width=4)
        >>> depth_to_normals(torch.ones(2, 1, 4, 4), K.expand(2, 3, 3)).shape
        torch.Size([2, 3, 4, 4])
    """
    return points_to_normals(depth_to_points(depth, K), discontinuity_threshold)


def _percentiles(values: Tensor, mask: Tensor | None, percents: tuple[float, float]) -> Tensor:
    """Linearly interpolated percentiles of each row of ``values`` (B,N) over ``mask`` -> (B,2).

    Sorting (instead of ``torch.quantile``) has no input-size limit and handles a per-row mask.
    """
    if mask is None:
        count = torch.full((values.shape[0], 1), values.shape[1], device=values.device)
        ordered = values.sort(dim=1).values
    else:
        count = mask.sum(dim=1, keepdim=True).clamp_min(1)
        filled = torch.where(mask, values, torch.full_like(values, math.inf))
        ordered = filled.sort(dim=1).values
    fractions = torch.tensor(percents, device=values.device, dtype=values.dtype) / 100.0
    position = fractions.view(1, 2) * (count - 1).to(values.dtype)
    low = position.floor().long()
    high = torch.minimum(low + 1, count - 1)
    weight = position - low.to(values.dtype)
    below = ordered.gather(1, low)
    above = ordered.gather(1, high)
    return below + weight * (above - below)


def inverse_depth_to_depth(
    inverse_depth: Tensor,
    near: float = 1.0,
    far: float = 10.0,
    *,
    scale: float | Tensor | None = None,
    shift: float | Tensor | None = None,
    percentiles: tuple[float, float] = DEFAULT_PERCENTILES,
    mask: Tensor | None = None,
) -> Tensor:
    """Z-depth from an affine-invariant inverse depth (disparity) map such as MiDaS predicts.

    A monocular network like MiDaS predicts ``x = a / z + b`` with unknown ``a > 0`` and ``b``
    per image (larger is closer). Two ways back to depth:

    * **Known scale and shift** (both given): the true inverse depth is ``scale * x + shift`` and
      ``z = 1 / (scale * x + shift)`` exactly (inverse depths below ``EPS`` are clamped to ``EPS``,
      i.e. depth ``1 / EPS``, for sky or invalid pixels).
    * **Robust normalisation** (default): assume the scene spans depths ``[near, far]``. The
      ``percentiles`` (low, high) of ``x`` in each image (over ``mask`` if given) are mapped
      affinely to the inverse depths ``1 / far`` and ``1 / near``; values outside are clamped. So
      the output lies in ``[near, far]``, the ordering of depths is preserved (a larger input is
      never farther), and the map from ``x`` to ``1 / z`` is affine, as the model's output is. A
      constant image maps to ``far``.

    Args:
        inverse_depth: affine-invariant inverse depth ``(B,1,H,W)``.
        near: depth assigned to the high percentile (> 0).
        far: depth assigned to the low percentile (> ``near``).
        scale: known scale ``a^-1``-style factor; requires ``shift``. Float or broadcastable
            tensor (e.g. ``(B,1,1,1)``).
        shift: known shift; requires ``scale``.
        percentiles: the (low, high) percentiles in ``[0, 100]`` of the robust range.
        mask: optional bool ``(B,1,H,W)`` of valid pixels for the percentiles (all pixels still
            get a depth).

    Returns:
        Z-depth ``(B,1,H,W)``.

    Raises:
        ValueError: if only one of ``scale`` and ``shift`` is given.

    Shape:
        ``(B,1,H,W) -> (B,1,H,W)``

    Reference:
        Ranftl et al., MiDaS, TPAMI 2022, section 5 (scale- and shift-invariant disparity).

    Example:
        >>> x = torch.tensor([0.0, 1.0, 2.0, 3.0]).view(1, 1, 2, 2)
        >>> inverse_depth_to_depth(x, near=1.0, far=4.0, percentiles=(0.0, 100.0)).flatten()
        tensor([4.0000, 2.0000, 1.3333, 1.0000])
    """
    if (scale is None) != (shift is None):
        raise ValueError("inverse_depth_to_depth: give both scale and shift, or neither")
    if scale is not None and shift is not None:
        return 1.0 / (scale * inverse_depth + shift).clamp_min(EPS)
    batch = inverse_depth.shape[0]
    flat = inverse_depth.reshape(batch, -1)
    flat_mask = None if mask is None else mask.reshape(batch, -1)
    bounds = _percentiles(flat, flat_mask, percentiles).view(batch, 2, 1, 1)
    low, high = bounds[:, 0:1], bounds[:, 1:2]
    t = ((inverse_depth - low) / (high - low).clamp_min(EPS)).clamp(0.0, 1.0)
    inverse = 1.0 / far + t * (1.0 / near - 1.0 / far)
    return 1.0 / inverse


def sobel_normals(image: Tensor, strength: float = 1.0) -> Tensor:
    """Baseline normals from image gradients (the seed's "intensity is height" heuristic).

    Luminance ``I`` (Rec. 709 weights for 3 channels, the channel itself for 1) is read as a height
    toward the camera, ``strength * I`` in pixel units. Its normalised Sobel derivatives ``I_x``
    (along columns, +x right) and ``I_y`` (along rows, +y down) give, in the camera frame,
    ``n = normalize(-strength I_x, -strength I_y, -1)``: a flat image gives ``(0, 0, -1)`` and a
    ramp getting brighter to the right tilts the normal toward ``-x`` (the raised side faces left).
    The border is replicated (the derivative there is half the interior one on a ramp).

    Args:
        image: ``(B,3,H,W)`` or ``(B,1,H,W)``, values as given (the seed used sRGB in [0, 1]).
        strength: height scale.

    Returns:
        Unit normals ``(B,3,H,W)`` facing the camera.

    Shape:
        ``(B,C,H,W) -> (B,3,H,W)``, ``C in (1, 3)``

    Reference:
        Sobel & Feldman 1968 (operator); kornia.filters.spatial_gradient (normalised kernels).

    Example:
        >>> normals = sobel_normals(torch.full((1, 3, 4, 4), 0.5))  # flat image
        >>> normals.shape, float(normals[0, 2, 2, 2])
        (torch.Size([1, 3, 4, 4]), -1.0)
    """
    from kornia.filters import spatial_gradient  # optional dependency (the "kornia" extra)

    if image.shape[1] == 3:
        luma = luminance(image, dim=1)
    else:
        luma = image
    gradient = spatial_gradient(luma, mode="sobel", order=1, normalized=True)
    grad_x = gradient[:, 0, 0]
    grad_y = gradient[:, 0, 1]
    normals = torch.stack([-strength * grad_x, -strength * grad_y, -torch.ones_like(grad_x)], dim=1)
    return normals / length(normals)


def resize_intrinsics(K: Tensor, from_size: tuple[int, int], to_size: tuple[int, int]) -> Tensor:
    """Intrinsics of the same camera after resampling the image from ``from_size`` to ``to_size``.

    With pixel centres at integer coordinates, pixel ``u`` covers ``[u - 0.5, u + 0.5]`` and a
    resize by ``s = W' / W`` maps ``u + 0.5 -> s (u + 0.5)``: ``fx' = s fx``,
    ``cx' = s (cx + 0.5) - 0.5`` (same for ``y`` with ``H' / H``; skew scales with ``x``).

    Args:
        K: intrinsics ``(B,3,3)``.
        from_size: ``(H, W)`` that ``K`` refers to.
        to_size: ``(H', W')``.

    Returns:
        ``(B,3,3)``.

    Reference:
        Hartley & Zisserman 2004, section 6.1 (an image-plane affinity composes with ``K``).

    Example:
        >>> K = resize_intrinsics(intrinsics_from_fov(60.0, 64, 64), (64, 64), (32, 32))
        >>> torch.allclose(K, intrinsics_from_fov(60.0, 32, 32))
        True
    """
    scale_y = to_size[0] / from_size[0]
    scale_x = to_size[1] / from_size[1]
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * scale_x
    out[..., 0, 1] = K[..., 0, 1] * scale_x
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * scale_x - 0.5
    out[..., 1, 1] = K[..., 1, 1] * scale_y
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * scale_y - 0.5
    return out
