"""``RetinexDecomposer``: intrinsic images ``I = A * S`` by log-domain optimisation (the seed's
first prototype, section 4.2), with no learned weights.

In the log domain the image is the sum ``l = log I = a + s`` of log-albedo ``a`` (3 channels) and
log-shading ``s`` (1 channel: white light, coloured casts go to albedo). The seed minimises

* reconstruction ``|a + s - l|^2``, here enforced exactly by the substitution ``a = l - s`` (the
  limit of an infinite reconstruction weight: one unknown per pixel instead of four);
* shading smoothness ``lambda_s |grad s|^2``: shading varies slowly (Land & McCann 1971);
* albedo sparsity ``lambda_a |grad a|_1``: reflectance is piecewise constant, its gradients are
  sparse (a Charbonnier ``sqrt(t^2 + eps^2) - eps`` keeps the L1 differentiable);
* geometry-weighted shading smoothness ``lambda_g w |grad s|^2`` with
  ``w = exp(-(1 - n_p . n_q) / sigma_n)`` between neighbouring pixels ``p, q``: variation of
  shading is damped where the normals are continuous and free at normal edges (creases,
  object boundaries), where real shading jumps.

A quadratic penalty puts a log-gradient ``g`` into shading at cost ``~ lambda g^2`` and a sparse
one into albedo at ``~ lambda_a |g|``: small gradients (smooth shading) go to ``s``, large ones
(paint edges) to ``a``, the Retinex thresholding argument (Horn 1974), made global.

The objective is minimised by Adam (Kingma & Ba 2015) for a fixed number of iterations, from
``s = 0``, over a multi-scale parametrisation of ``s`` (a sum of block-upsampled maps at
halving resolutions): plain per-pixel descent moves smooth, large-scale shading one pixel per
step, the coarse blocks move it across the image at once. The learning rate decays linearly to
0. Gradients are analytic (adjoints of finite differences and of the block upsampling), so the
decomposer builds no autograd graph, holds no parameters, works under ``torch.no_grad`` or
``torch.inference_mode`` and never leaks gradients to its inputs. Images in a batch are
optimised independently (the energy is a sum of per-image terms and Adam is element-wise).

The scale of ``A`` against ``S`` is not observable; the white-patch assumption fixes it: the
99th percentile of the per-pixel maximum albedo channel is 1 (Land & McCann 1971), and albedo
is clamped to ``[0, 1]`` (``A * S`` then differs from ``I`` only where that clamp acts).

References:
    E. H. Land, J. J. McCann, "Lightness and Retinex Theory", JOSA 1971.
    B. K. P. Horn, "Determining Lightness from an Image", CGIP 1974.
    R. Grosse et al., "Ground truth dataset and baseline evaluations for intrinsic image
    algorithms", ICCV 2009 (scale-invariant MSE).
    D. P. Kingma, J. Ba, "Adam: A Method for Stochastic Optimization", ICLR 2015.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.estimators.base import settings_hash
from physlit_aug.physics.color import srgb_to_linear
from physlit_aug.physics.vectors import normalize

VERSION = "1"
"""Code version in :attr:`RetinexDecomposer.identity`; bump when the output changes."""

LOG_FLOOR = 1e-4
"""Linear intensity added before the log, so black pixels have a finite log."""

CHARBONNIER_EPS = 1e-3
"""Smoothing of the L1 albedo sparsity term (log units)."""

NORMAL_EDGE_SCALE = 0.01
"""``sigma_n`` of the geometry weight in units of ``1 - cos(angle)`` (~8 degrees: weight 1/e)."""

WHITE_PERCENTILE = 99.0
"""Percentile of the per-pixel max albedo channel that the white-patch normalisation sets to 1."""

MIN_LEVEL_SIDE = 4
"""The coarsest level of the multi-scale parametrisation keeps this many blocks on its shorter
side."""

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


# --- finite differences and their adjoints ------------------------------------------------------

def forward_differences(x: Tensor) -> tuple[Tensor, Tensor]:
    """Forward differences along columns and rows, zero in the last column / row.

    Args:
        x: ``(B,C,H,W)``.

    Returns:
        ``(dx, dy)``, each ``(B,C,H,W)``: ``dx[..., j] = x[..., j+1] - x[..., j]``.

    Example:
        >>> dx, dy = forward_differences(torch.tensor([[[[0.0, 1.0, 3.0]]]]))
        >>> dx.flatten().tolist(), dy.flatten().tolist()
        ([1.0, 2.0, 0.0], [0.0, 0.0, 0.0])
    """
    dx = F.pad(x.diff(dim=-1), (0, 1))
    dy = F.pad(x.diff(dim=-2), (0, 0, 0, 1))
    return dx, dy


def forward_differences_adjoint(gx: Tensor, gy: Tensor) -> Tensor:
    """Adjoint of :func:`forward_differences`: ``<D x, (gx, gy)> = <x, D^T (gx, gy)>``.

    The last column of ``gx`` and last row of ``gy`` are ignored (``D`` never writes them).

    Example:
        >>> g = torch.tensor([[[[1.0, 2.0, 5.0]]]])
        >>> forward_differences_adjoint(g, torch.zeros_like(g)).flatten().tolist()
        [-1.0, -1.0, 2.0]
    """
    hx = gx[..., :-1]
    hy = gy[..., :-1, :]
    return (F.pad(hx, (1, 0)) - F.pad(hx, (0, 1))) + (F.pad(hy, (0, 0, 1, 0))
                                                      - F.pad(hy, (0, 0, 0, 1)))


# --- energy terms -------------------------------------------------------------------------------

def shading_smoothness(log_shading: Tensor, weight_x: Tensor | float = 1.0,
                       weight_y: Tensor | float = 1.0) -> tuple[Tensor, Tensor]:
    """Weighted Dirichlet energy ``sum w |grad s|^2`` per image and its gradient.

    Args:
        log_shading: ``s``, ``(B,1,H,W)``.
        weight_x, weight_y: per-pixel weights of the column / row differences (broadcastable
            to ``s``, e.g. from :func:`geometry_weights`), or constants.

    Returns:
        ``(energy (B,), gradient (B,1,H,W))``.

    Example:
        >>> s = torch.tensor([[[[0.0, 1.0, 3.0]]]])
        >>> shading_smoothness(s)[0].tolist()  # 1^2 + 2^2
        [5.0]
    """
    dx, dy = forward_differences(log_shading)
    wdx, wdy = weight_x * dx, weight_y * dy
    energy = (wdx * dx + wdy * dy).flatten(1).sum(dim=1)
    return energy, 2.0 * forward_differences_adjoint(wdx, wdy)


def albedo_sparsity(log_albedo: Tensor, eps: float = CHARBONNIER_EPS) -> tuple[Tensor, Tensor]:
    """Smoothed L1 norm of albedo gradients ``sum rho(grad a)``, ``rho(t) = sqrt(t^2+eps^2)-eps``.

    Args:
        log_albedo: ``a``, ``(B,C,H,W)``.
        eps: Charbonnier smoothing.

    Returns:
        ``(energy (B,), gradient (B,C,H,W))``.

    Example:
        >>> a = torch.tensor([[[[0.0, 1.0, 3.0]]]])
        >>> round(albedo_sparsity(a, eps=1e-9)[0].item(), 6)  # |1| + |2|
        3.0
    """
    dx, dy = forward_differences(log_albedo)
    rx = torch.sqrt(dx * dx + eps * eps)
    ry = torch.sqrt(dy * dy + eps * eps)
    energy = ((rx - eps) + (ry - eps)).flatten(1).sum(dim=1)
    return energy, forward_differences_adjoint(dx / rx, dy / ry)


def geometry_weights(normals: Tensor, scale: float = NORMAL_EDGE_SCALE) -> tuple[Tensor, Tensor]:
    """Smoothness weights between column / row neighbours, ``exp(-(1 - n_p . n_q) / scale)``.

    1 between parallel normals, ~0 across creases and object boundaries.

    Args:
        normals: unit ``(B,3,H,W)``.
        scale: ``sigma_n`` in units of ``1 - cos(angle)``.

    Returns:
        ``(weight_x, weight_y)``, each ``(B,1,H,W)`` (the last column / row is 1, unused).

    Example:
        >>> n = torch.zeros(1, 3, 1, 2); n[:, 2, :, 0] = -1; n[:, 0, :, 1] = 1  # a 90 deg crease
        >>> [round(v, 6) for v in geometry_weights(n)[0].flatten().tolist()]
        [0.0, 1.0]
    """
    cos_x = (normals[..., :, :-1] * normals[..., :, 1:]).sum(dim=1, keepdim=True)
    cos_y = (normals[..., :-1, :] * normals[..., 1:, :]).sum(dim=1, keepdim=True)
    weight_x = F.pad(torch.exp(-(1.0 - cos_x) / scale), (0, 1), value=1.0)
    weight_y = F.pad(torch.exp(-(1.0 - cos_y) / scale), (0, 0, 0, 1), value=1.0)
    return weight_x, weight_y


def retinex_objective(log_shading: Tensor, log_image: Tensor, smoothness_x: Tensor | float,
                      smoothness_y: Tensor | float, sparsity: float,
                      eps: float = CHARBONNIER_EPS) -> tuple[Tensor, Tensor]:
    """The decomposer's objective with ``a = l - s`` and its gradient with respect to ``s``.

    ``J(s) = sum lambda(p) |grad s|^2 + sparsity * sum rho(grad (l - s))``, where
    ``lambda = lambda_s + lambda_g w`` is given per direction as ``smoothness_x``/``_y``.

    Args:
        log_shading: ``s`` ``(B,1,H,W)``.
        log_image: ``l`` ``(B,3,H,W)``.
        smoothness_x, smoothness_y: ``lambda`` for column / row differences.
        sparsity: ``lambda_a``.
        eps: Charbonnier smoothing.

    Returns:
        ``(J (B,), dJ/ds (B,1,H,W))``.

    Example:
        >>> l = torch.zeros(1, 3, 4, 4)
        >>> J, grad = retinex_objective(torch.zeros(1, 1, 4, 4), l, 1.0, 1.0, 0.5)
        >>> J.tolist(), float(grad.abs().max())
        ([0.0], 0.0)
    """
    smooth, smooth_grad = shading_smoothness(log_shading, smoothness_x, smoothness_y)
    sparse, sparse_grad = albedo_sparsity(log_image - log_shading, eps)
    energy = smooth + sparsity * sparse
    return energy, smooth_grad - sparsity * sparse_grad.sum(dim=1, keepdim=True)


# --- optimisation -------------------------------------------------------------------------------

def block_upsample(coarse: Tensor, size: tuple[int, int]) -> Tensor:
    """Replicate each pixel into a 2x2 block and crop to ``size`` (``ceil(size / 2)`` in).

    Example:
        >>> block_upsample(torch.tensor([[[[1.0, 2.0]]]]), (2, 3)).tolist()
        [[[[1.0, 1.0, 2.0], [1.0, 1.0, 2.0]]]]
    """
    return coarse.repeat_interleave(2, dim=-2).repeat_interleave(2, dim=-1)[
        ..., : size[0], : size[1]]


def block_upsample_adjoint(fine: Tensor, coarse_size: tuple[int, int]) -> Tensor:
    """Adjoint of :func:`block_upsample`: zero-pad to twice ``coarse_size``, sum 2x2 blocks.

    Example:
        >>> block_upsample_adjoint(torch.ones(1, 1, 2, 3), (1, 2)).tolist()
        [[[[4.0, 2.0]]]]
    """
    height, width = fine.shape[-2:]
    padded = F.pad(fine, (0, 2 * coarse_size[1] - width, 0, 2 * coarse_size[0] - height))
    return F.avg_pool2d(padded, 2) * 4.0


def pyramid_shapes(height: int, width: int, levels: int | None = None,
                   min_side: int = MIN_LEVEL_SIDE) -> list[tuple[int, int]]:
    """Grid sizes of the multi-scale parametrisation, finest first, halving (rounded up) while
    the shorter side stays ``>= min_side``; at most ``levels`` of them.

    Example:
        >>> pyramid_shapes(64, 100)
        [(64, 100), (32, 50), (16, 25), (8, 13), (4, 7)]
    """
    shapes = [(height, width)]
    while levels is None or len(shapes) < levels:
        h, w = math.ceil(shapes[-1][0] / 2), math.ceil(shapes[-1][1] / 2)
        if min(h, w) < min_side or (h, w) == shapes[-1]:
            break
        shapes.append((h, w))
    return shapes


def compose_pyramid(params: list[Tensor]) -> Tensor:
    """``s = p_0 + U(p_1 + U(p_2 + ...))`` with ``U`` = :func:`block_upsample` (finest first)."""
    total = params[-1]
    for finer in reversed(params[:-1]):
        total = finer + block_upsample(total, (finer.shape[-2], finer.shape[-1]))
    return total


def compose_pyramid_adjoint(gradient: Tensor, shapes: list[tuple[int, int]]) -> list[Tensor]:
    """Gradients with respect to every level of :func:`compose_pyramid` from ``dJ/ds``."""
    grads = [gradient]
    for shape in shapes[1:]:
        grads.append(block_upsample_adjoint(grads[-1], shape))
    return grads


def multiscale_adam(gradient_fn: Callable[[Tensor], Tensor], start: Tensor, iterations: int,
                    lr: float, levels: int | None = None) -> Tensor:
    """Minimise a function of a map ``s`` ``(B,1,H,W)`` by Adam over a multi-scale
    parametrisation ``s = start + compose_pyramid(p)``, ``p`` initialised to 0.

    Each level's coefficients move a whole ``2^k x 2^k`` block at once, so low-frequency
    changes travel across the image in a few steps instead of diffusing one pixel per step (a
    preconditioner in the spirit of multigrid). The learning rate decays linearly to 0.

    Args:
        gradient_fn: ``s -> dJ/ds``, same shape.
        start: initial ``s``.
        iterations: Adam steps.
        lr: initial learning rate (per level, in the units of ``s``).
        levels: maximum pyramid levels (``None``: down to :data:`MIN_LEVEL_SIDE`).

    Returns:
        The optimised ``s``.

    Reference:
        Kingma & Ba 2015 (Adam); W. L. Briggs et al., "A Multigrid Tutorial", 2000 (why
        single-scale descent is slow on smooth error).
    """
    shapes = pyramid_shapes(start.shape[-2], start.shape[-1], levels)
    params = [start.new_zeros(start.shape[0], start.shape[1], *shape) for shape in shapes]
    first = [torch.zeros_like(p) for p in params]
    second = [torch.zeros_like(p) for p in params]
    beta1, beta2 = ADAM_BETAS
    for step in range(1, iterations + 1):
        gradient = gradient_fn(start + compose_pyramid(params))
        rate = lr * (1.0 - (step - 1) / iterations)
        for k, grad in enumerate(compose_pyramid_adjoint(gradient, shapes)):
            first[k].mul_(beta1).add_(grad, alpha=1.0 - beta1)
            second[k].mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
            m_hat = first[k] / (1.0 - beta1 ** step)
            v_hat = second[k] / (1.0 - beta2 ** step)
            params[k] = params[k] - rate * m_hat / (v_hat.sqrt() + ADAM_EPS)
    return start + compose_pyramid(params)


def white_patch_scale(albedo: Tensor, percentile: float = WHITE_PERCENTILE) -> Tensor:
    """Per-image ``percentile`` of the per-pixel max channel of ``albedo`` (B,3,H,W) -> (B,1,1,1).

    Example:
        >>> a = torch.linspace(0.0, 0.5, 101).view(1, 1, 1, 101).expand(1, 3, 1, 101)
        >>> round(float(white_patch_scale(a, percentile=100.0)), 6)
        0.5
    """
    brightest = albedo.amax(dim=1).flatten(1)
    count = brightest.shape[1]
    k = min(count, max(1, math.ceil(percentile / 100.0 * count)))
    return brightest.kthvalue(k, dim=1).values.view(-1, 1, 1, 1)


class RetinexDecomposer:
    """Log-domain Retinex intrinsic decomposition; see the module docstring.

    Args:
        shading_smoothness: ``lambda_s``, everywhere (small: shading is free at normal edges).
        geometry_smoothness: ``lambda_g``, weighted by normal continuity (without normals the
            weight is 1: continuity is assumed everywhere).
        albedo_sparsity: ``lambda_a``. A log-gradient below about ``3 lambda_a / lambda`` per
            pixel (``lambda`` the local smoothness) is explained as shading, above as paint.
        iterations: Adam iterations.
        levels: maximum levels of the multi-scale parametrisation (``None``: all that fit).
        lr: initial Adam learning rate (log units, per level).

    Example:
        >>> image = torch.rand(2, 3, 32, 32)
        >>> albedo, shading = RetinexDecomposer(iterations=5)(image, None)
        >>> albedo.shape, shading.shape
        (torch.Size([2, 3, 32, 32]), torch.Size([2, 1, 32, 32]))
    """

    def __init__(self, shading_smoothness: float = 0.1, geometry_smoothness: float = 10.0,
                 albedo_sparsity: float = 0.5, iterations: int = 100, levels: int | None = None,
                 lr: float = 0.05) -> None:
        for name, value in (("shading_smoothness", shading_smoothness),
                            ("geometry_smoothness", geometry_smoothness),
                            ("albedo_sparsity", albedo_sparsity), ("lr", lr)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if int(iterations) < 1 or (levels is not None and int(levels) < 1):
            raise ValueError(f"iterations and levels must be >= 1, got {iterations}, {levels}")
        self.shading_smoothness = float(shading_smoothness)
        self.geometry_smoothness = float(geometry_smoothness)
        self.albedo_sparsity = float(albedo_sparsity)
        self.iterations = int(iterations)
        self.levels = None if levels is None else int(levels)
        self.lr = float(lr)

    @property
    def identity(self) -> str:
        """``retinex@v<VERSION>:<settings hash>``."""
        return f"retinex@v{VERSION}:{settings_hash(vars(self))}"

    def smoothness_weights(self, normals: Tensor | None) -> tuple[Tensor | float, Tensor | float]:
        """``lambda_s + lambda_g w`` for column and row differences."""
        if normals is None:
            total = self.shading_smoothness + self.geometry_smoothness
            return total, total
        geo_x, geo_y = geometry_weights(normalize(normals))
        return (self.shading_smoothness + self.geometry_smoothness * geo_x,
                self.shading_smoothness + self.geometry_smoothness * geo_y)

    def log_shading(self, image_linear: Tensor, normals: Tensor | None) -> Tensor:
        """Optimised ``s = log S`` ``(B,1,H,W)`` for a linear image (before normalisation).

        Starts from ``s = 0`` (all variation in albedo) and lets the smooth part flow into the
        shading, coarse blocks first.
        """
        log_image = torch.log(image_linear + LOG_FLOOR)
        weight_x, weight_y = self.smoothness_weights(normals)

        def gradient(s: Tensor) -> Tensor:
            return retinex_objective(s, log_image, weight_x, weight_y, self.albedo_sparsity)[1]

        start = log_image.new_zeros(log_image.shape[0], 1, *log_image.shape[-2:])
        return multiscale_adam(gradient, start, self.iterations, self.lr, self.levels)

    def __call__(self, image: Tensor, normals: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Decompose an sRGB batch.

        Args:
            image: ``(B,3,H,W)`` sRGB in ``[0, 1]`` (``H, W >= 2``).
            normals: unit normals ``(B,3,H,W)`` facing the camera, or ``None``.

        Returns:
            ``albedo`` ``(B,3,H,W)`` in ``[0, 1]`` and ``shading`` ``(B,1,H,W)`` > 0, linear RGB,
            with ``albedo * shading == srgb_to_linear(image)`` wherever the albedo is not clipped
            at 1. Neither requires grad.
        """
        with torch.no_grad():
            image_linear = srgb_to_linear(image.detach())
            normals = None if normals is None else normals.detach().to(image_linear.dtype)
            log_shading = self.log_shading(image_linear, normals)
            shading = torch.exp(log_shading)
            albedo = (image_linear + LOG_FLOOR) / shading
            scale = white_patch_scale(albedo)
            albedo = (albedo / scale).clamp(0.0, 1.0)
            return albedo, shading * scale


def least_squares_shading(image_linear: Tensor, albedo: Tensor, prior: Tensor,
                          ridge: float = 1e-4) -> Tensor:
    """The shading that best explains the image given the albedo, per pixel.

    Single channel: ``S = argmin_S sum_c (A_c S - I_c)^2 + ridge (S - S0)^2 = (sum_c A_c I_c +
    ridge S0) / (sum_c A_c^2 + ridge)``; tinted (3-channel prior): the same per channel without
    the sum. Clamped at 0. Exact (``A S = I``) where ``I`` is a multiple of ``A``; falls back to
    the prior ``S0`` where the albedo is black.

    Args:
        image_linear: ``(B,3,H,W)`` linear RGB.
        albedo: ``(B,3,H,W)``.
        prior: ``S0`` ``(B,1,H,W)`` or ``(B,3,H,W)``.
        ridge: weight of the prior.

    Returns:
        Shading with the prior's shape, ``>= 0``.

    Example:
        >>> a = torch.full((1, 3, 1, 1), 0.5)
        >>> round(least_squares_shading(0.2 * a, a, torch.ones(1, 1, 1, 1), ridge=0.0).item(), 6)
        0.2
    """
    numerator = albedo * image_linear
    denominator = albedo * albedo
    if prior.shape[1] == 1:
        numerator = numerator.sum(dim=1, keepdim=True)
        denominator = denominator.sum(dim=1, keepdim=True)
    numerator = numerator + ridge * prior
    denominator = denominator + ridge
    return (numerator / denominator.clamp_min(1e-12)).clamp_min(0.0)
