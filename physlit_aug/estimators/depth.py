"""``GivenDepth``: depth the user already has (RGB-D sensors, datasets, renderers).

The depth map is validated once, at construction: shape ``(B,1,H,W)`` or ``(1,H,W)``, floating
point, finite and positive. Sensor holes (``0``, negative, NaN or Inf) are an error by default;
with ``holes="fill"`` they are filled from their valid surroundings by a push-pull pyramid and
reported in the prediction's ``mask``: relights leave those pixels as they are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug import checks
from physlit_aug.estimators.base import DepthPrediction, check_intrinsics, tensor_hash
from physlit_aug.physics.geometry import intrinsics_from_fov

VERSION = "1"
"""Code version in :attr:`GivenDepth.identity`; bump when the output for the same input changes."""

HOLE_POLICIES = ("error", "fill")


def fill_depth_holes(depth: Tensor, valid: Tensor) -> Tensor:
    """Fill invalid pixels of a depth map by push-pull (valid-weighted average pyramid).

    Push: halve the resolution repeatedly, averaging ``depth * valid`` and ``valid`` over 2x2
    blocks. Pull: from the coarsest level up, a pixel keeps its own valid-weighted average and
    takes the upsampled coarser value where it has no valid support. Valid pixels are unchanged.

    Args:
        depth: ``(B,1,H,W)``; values at invalid pixels are ignored.
        valid: bool ``(B,1,H,W)``; each image needs at least one valid pixel.

    Returns:
        ``(B,1,H,W)`` depth, equal to ``depth`` where ``valid``.

    Reference:
        S. J. Gortler et al., "The Lumigraph", SIGGRAPH 1996, section 3.5.2 (pull-push).

    Example:
        >>> d = torch.tensor([[1.0, 0.0], [3.0, 0.0]]).view(1, 1, 2, 2)
        >>> fill_depth_holes(d, d > 0).flatten().tolist()
        [1.0, 2.0, 3.0, 2.0]
    """
    weight = valid.to(depth.dtype)
    total = torch.where(valid, depth, torch.zeros_like(depth))
    return _pull_push(total, weight)


def _pull_push(total: Tensor, weight: Tensor) -> Tensor:
    height, width = total.shape[-2:]
    own = total / weight.clamp_min(1e-12)
    if height == 1 and width == 1:
        return own
    coarse_total = F.avg_pool2d(total, 2, ceil_mode=True)
    coarse_weight = F.avg_pool2d(weight, 2, ceil_mode=True)
    coarse = _pull_push(coarse_total, coarse_weight)
    up = F.interpolate(coarse, scale_factor=2.0, mode="nearest")[..., :height, :width]
    return torch.where(weight > 0, own, up)


class GivenDepth:
    """A depth estimator that returns depth the user supplied, with ``K`` or a field of view.

    Args:
        depth: z-depth ``(B,1,H,W)`` or ``(1,H,W)`` (one image), floating point, in the units of
            light positions (metres for most RGB-D data).
        K: intrinsics ``(3,3)`` or ``(B,3,3)`` for the ``(H, W)`` grid of ``depth``.
        fov_deg: horizontal field of view in degrees (float or ``(B,)``), instead of ``K``.
            With neither, the prediction carries no ``K`` and the caller assumes
            :data:`physlit_aug.physics.geometry.DEFAULT_FOV_DEG`.
        is_metric: whether ``depth`` is in metres (default ``True``, as for RGB-D sensors).
        holes: ``"error"`` (default): any pixel that is ``<= 0``, NaN or Inf is an error;
            ``"fill"``: such pixels are sensor holes, filled by :func:`fill_depth_holes` and
            ``False`` in the prediction's mask.

    A batch-1 depth serves every image of a batch (a static scene under changing light).

    Example:
        >>> est = GivenDepth(torch.full((1, 4, 6), 2.0), fov_deg=60.0)
        >>> pred = est(torch.rand(3, 3, 4, 6))
        >>> pred.depth.shape, pred.K.shape
        (torch.Size([3, 1, 4, 6]), torch.Size([3, 3, 3]))
    """

    resolution_free = True

    def __init__(self, depth: Tensor, K: Tensor | None = None,
                 fov_deg: float | Tensor | None = None, is_metric: bool = True,
                 holes: str = "error") -> None:
        depth = checks.check_tensor("depth", depth)
        if depth.ndim == 3:
            depth = depth[None]
        checks.check_shape("depth", depth, ("B", 1, "H", "W"))
        checks.check_floating("depth", depth)
        if holes not in HOLE_POLICIES:
            raise ValueError(f"holes must be one of {HOLE_POLICIES}, got {holes!r}")
        batch, _, height, width = depth.shape
        if height < 2 or width < 2:
            raise ValueError(f"depth must be at least 2x2 pixels, got {(height, width)}")
        valid = torch.isfinite(depth) & (depth > 0)
        mask: Tensor | None = None
        if not bool(valid.all()):
            n_bad = int((~valid).sum())
            if holes == "error":
                raise ValueError(
                    f"depth has {n_bad} pixels that are <= 0, NaN or Inf (sensor holes?); "
                    "pass holes='fill' to fill them and mask them out, or fix the depth")
            if bool((valid.flatten(1).sum(dim=1) == 0).any()):
                raise ValueError("depth has an image without any valid (finite, > 0) pixel")
            depth = fill_depth_holes(depth, valid)
            mask = valid
        if K is not None and fov_deg is not None:
            raise ValueError("give K or fov_deg, not both")
        if K is not None:
            K = check_intrinsics("K", K, batch)
        elif fov_deg is not None:
            fov = fov_deg if isinstance(fov_deg, Tensor) else torch.tensor(float(fov_deg))
            fov = fov.detach().reshape(-1).to(device=depth.device, dtype=depth.dtype)
            if fov.numel() not in (1, batch):
                raise ValueError(f"fov_deg has {fov.numel()} values; depth has batch size "
                                 f"{batch}, expected 1 or {batch} values")
            if not bool(((fov > 0) & (fov < 180)).all()):
                raise ValueError(f"fov_deg must lie in (0, 180) degrees, got {fov.tolist()}")
            K = intrinsics_from_fov(fov, height, width, batch_size=batch)
        self.depth = depth
        self.K = K
        self.is_metric = bool(is_metric)
        self.mask = mask
        self._identity: str | None = None

    @property
    def identity(self) -> str:
        """``given@v<VERSION>:<hash of depth, K, mask>``."""
        if self._identity is None:
            self._identity = f"given@v{VERSION}:{tensor_hash(self.depth, self.K, self.mask)}"
        return self._identity

    def __call__(self, image: Tensor) -> DepthPrediction:
        """The stored depth for ``image`` ``(B,3,H,W)``, on its device and dtype.

        Raises:
            ValueError: when the spatial size or batch size does not match the image.
        """
        batch, _, height, width = image.shape
        if tuple(self.depth.shape[-2:]) != (height, width):
            raise ValueError(f"GivenDepth: depth has size {tuple(self.depth.shape[-2:])}, image "
                             f"has {(height, width)}; resize the depth (and K) to the image")
        sizes = {self.depth.shape[0]} | ({self.K.shape[0]} if self.K is not None else set())
        if not sizes <= {1, batch}:
            raise ValueError(f"GivenDepth: depth/K have batch size {sorted(sizes)}, image has "
                             f"{batch}; expected {batch} or 1 (shared)")

        def fit(value: Tensor) -> Tensor:
            if value.is_floating_point():
                value = value.to(device=image.device, dtype=image.dtype)
            else:
                value = value.to(device=image.device)
            return value.expand(batch, *value.shape[1:])

        return DepthPrediction(
            depth=fit(self.depth),
            K=None if self.K is None else fit(self.K),
            is_metric=self.is_metric,
            mask=None if self.mask is None else fit(self.mask),
        )
