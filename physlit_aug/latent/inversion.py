"""Project an in-domain image into a StyleGAN2 generator's W+ space by optimisation.

Starting from ``w_avg`` broadcast to every layer, the ``(B, num_ws, w_dim)`` latents are optimised
with Adam to minimise

    lambda_1 |x - y|_1 + lambda_2 |x - y|_2^2 + lambda_s (1 - SSIM_ms(x, y)) + lambda_p P(x, y)

between the rendering ``x = (G.synthesis(ws) + 1) / 2`` and the target ``y`` in ``[0, 1]``, where
``SSIM_ms`` is the mean SSIM over three dyadic scales and ``P`` an optional perceptual distance
(:class:`VGGPerceptualLoss` from local VGG16 weights, or any callable). As in the StyleGAN2
projector, Gaussian noise of decaying strength is added to ``ws`` early on and the learning rate
is ramped up, then down with a cosine.

References:
    T. Karras et al., "Analyzing and Improving the Image Quality of StyleGAN", CVPR 2020,
    Sec. 5 / Appendix D (projection: w_avg start, latent noise ramp, lr schedule).
    R. Abdal, Y. Qin, P. Wonka, "Image2StyleGAN", ICCV 2019 (optimisation in W+).
    Z. Wang, A. C. Bovik, H. R. Sheikh, E. P. Simoncelli, "Image quality assessment: from error
    visibility to structural similarity", IEEE TIP 2004 (SSIM).
    Z. Wang, E. P. Simoncelli, A. C. Bovik, "Multiscale structural similarity for image quality
    assessment", Asilomar 2003 (SSIM over scales).
    R. Zhang et al., "The Unreasonable Effectiveness of Deep Features as a Perceptual Metric",
    CVPR 2018 (channel-normalised deep feature distance; LPIPS).
    K. Simonyan, A. Zisserman, "Very Deep Convolutional Networks for Large-Scale Image
    Recognition", ICLR 2015 (VGG16, configuration D).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import safetensors.torch
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug import checks
from physlit_aug.latent.stylegan2 import Generator, estimate_w_avg

DEFAULT_STEPS = 200
DEFAULT_LR = 0.05
SSIM_SCALES = 3
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
LR_RAMPUP = 0.05  # fraction of the steps with a linear warm-up
LR_RAMPDOWN = 0.25  # fraction of the steps with a cosine decay to zero
NOISE_RAMP = 0.75  # latent noise falls to zero (quadratically) over this fraction of the steps
DEFAULT_W_NOISE = 0.05  # initial latent noise, in units of the spread of w
W_STD_SAMPLES = 1000
FEATURE_EPS = 1e-10

# ImageNet statistics the torchvision VGG16 weights expect (RGB in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# VGG16 (configuration D): conv widths per stage; ``features.{i}`` indices as in torchvision.
VGG16_STAGES = ((64, 64), (128, 128), (256, 256, 256), (512, 512, 512), (512, 512, 512))
VGG16_TAPS = ("relu1_2", "relu2_2", "relu3_3", "relu4_3", "relu5_3")
LPIPS_MIN_SIDE = 32
"""Smallest image side :class:`LPIPS` takes: ``relu5_3`` then has at least 2x2 pixels."""
DEFAULT_VGG_TAPS = ("relu1_2", "relu2_2", "relu3_3", "relu4_3")

Perceptual = Callable[[Tensor, Tensor], Tensor]


def gaussian_window(size: int, sigma: float = SSIM_SIGMA, dtype: torch.dtype = torch.float32,
                    device: torch.device | None = None) -> Tensor:
    """Sampled, normalised 1-D Gaussian of ``size`` taps (the SSIM window, Wang et al. 2004).

    Example:
        >>> gaussian_window(11).sum().item()
        1.0
    """
    offsets = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    window = torch.exp(-offsets.square() / (2.0 * sigma**2))
    return window / window.sum()


def ssim_map(x: Tensor, y: Tensor, window_size: int = SSIM_WINDOW, max_val: float = 1.0) -> Tensor:
    """Per-pixel SSIM of ``x`` and ``y`` (Wang, Bovik, Sheikh & Simoncelli 2004, Eq. 13).

    ``SSIM = (2 mu_x mu_y + c1)(2 s_xy + c2) / ((mu_x^2 + mu_y^2 + c1)(s_x^2 + s_y^2 + c2))`` with
    local moments under a Gaussian window (sigma 1.5), reflect padding, ``c1 = (0.01 L)^2``,
    ``c2 = (0.03 L)^2``: the convention of ``kornia.metrics.ssim`` (with ``eps=0``), computed with
    one separable filtering of the five moment maps.

    Args:
        x: ``(B,C,H,W)``.
        y: same shape.
        window_size: odd number of taps, at most ``min(H, W)``.
        max_val: data range ``L``.

    Returns:
        ``(B,C,H,W)``.

    Example:
        >>> ssim_map(torch.ones(1, 3, 8, 8), torch.ones(1, 3, 8, 8), 7).mean().item()
        1.0
    """
    channels = x.shape[1]
    c1, c2 = (0.01 * max_val) ** 2, (0.03 * max_val) ** 2
    window = gaussian_window(window_size, dtype=x.dtype, device=x.device)
    moments = torch.cat([x, y, x * x, y * y, x * y], dim=1)
    pad = window_size // 2
    moments = F.pad(moments, (pad, pad, pad, pad), mode="reflect")
    groups = 5 * channels
    moments = F.conv2d(moments, window.reshape(1, 1, 1, -1).expand(groups, 1, 1, -1),
                       groups=groups)
    moments = F.conv2d(moments, window.reshape(1, 1, -1, 1).expand(groups, 1, -1, 1),
                       groups=groups)
    mu_x, mu_y, e_xx, e_yy, e_xy = moments.chunk(5, dim=1)
    mu_xy = mu_x * mu_y
    mu_xx, mu_yy = mu_x.square(), mu_y.square()
    numerator = (2.0 * mu_xy + c1) * (2.0 * (e_xy - mu_xy) + c2)
    denominator = (mu_xx + mu_yy + c1) * ((e_xx - mu_xx) + (e_yy - mu_yy) + c2)
    return numerator / denominator


def multiscale_ssim_loss(x: Tensor, y: Tensor, scales: int = SSIM_SCALES,
                         window_size: int = SSIM_WINDOW) -> Tensor:
    """``1 - mean_s SSIM(x_s, y_s)`` over dyadic scales (2x2 average pooling between scales).

    At each scale the window shrinks to the largest odd size that fits the image; scales smaller
    than 3 pixels are skipped.

    Args:
        x: ``(B,C,H,W)`` in ``[0, 1]``.
        y: same shape.
        scales: number of scales.
        window_size: SSIM window at full resolution.

    Returns:
        Scalar; 0 for identical images.

    Example:
        >>> multiscale_ssim_loss(torch.ones(1, 3, 16, 16), torch.ones(1, 3, 16, 16)).abs().item()
        0.0
    """
    losses = []
    for scale in range(scales):
        if scale:
            x, y = F.avg_pool2d(x, 2), F.avg_pool2d(y, 2)
        size = min(x.shape[-2:])
        if size < 3:
            break
        window = min(window_size, size if size % 2 else size - 1)
        losses.append(1.0 - ssim_map(x, y, window).mean())
    return torch.stack(losses).mean()


class VGGPerceptualLoss(nn.Module):
    """Channel-normalised VGG16 feature distance from local weights (no download).

    Args:
        weights: path of a torchvision ``vgg16`` state dict (``.pth``/``.pt`` read with
            ``weights_only=True``, or ``.safetensors``); keys ``features.{i}.weight/bias``
            (classifier keys are ignored). Only the layers up to the deepest tap are needed.
        taps: activations compared, from :data:`VGG16_TAPS`.

    Example (random weights, for shape only)::

        loss = VGGPerceptualLoss("vgg16.pth")
        loss(x, y)  # scalar, 0 for x == y
    """

    def __init__(self, weights: str | os.PathLike[str],
                 taps: Sequence[str] = DEFAULT_VGG_TAPS) -> None:
        super().__init__()
        unknown = [t for t in taps if t not in VGG16_TAPS]
        if unknown or not taps:
            raise ValueError(f"taps must be a non-empty subset of {VGG16_TAPS}, got {list(taps)}")
        self.taps = tuple(taps)
        depth = max(VGG16_TAPS.index(t) for t in taps) + 1
        layers: list[nn.Module] = []
        self._tap_after: dict[int, str] = {}
        in_channels = 3
        for stage, widths in enumerate(VGG16_STAGES[:depth]):
            if stage:
                layers.append(nn.MaxPool2d(2))
            for width in widths:
                layers += [nn.Conv2d(in_channels, width, 3, padding=1), nn.ReLU()]
                in_channels = width
            self._tap_after[len(layers) - 1] = VGG16_TAPS[stage]
        self.features = nn.Sequential(*layers)
        self._load(Path(weights))
        self.requires_grad_(False).eval()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1))

    mean: Tensor
    std: Tensor

    def _load(self, path: Path) -> None:
        state = _read_state(path)
        needed = {f"features.{k}": v for k, v in self.features.state_dict().items()}
        missing = [k for k in needed if k not in state]
        wrong = [k for k in needed if k in state and state[k].shape != needed[k].shape]
        if missing or wrong:
            raise ValueError(f"{path}: not VGG16 weights for taps {self.taps}: missing "
                             f"{missing[:4]}, wrong shapes {wrong[:4]}")
        self.features.load_state_dict({k[len("features."):]: state[k] for k in needed})

    def activations(self, x: Tensor) -> list[Tensor]:
        """The VGG16 activations of sRGB images ``x`` in ``[0, 1]`` at :attr:`taps`, in order
        (fewer when the image is too small for the deeper stages)."""
        out = (x - self.mean.to(x)) / self.std.to(x)
        taps = []
        for index, layer in enumerate(self.features):
            out = layer(out)
            if self._tap_after.get(index) in self.taps:
                taps.append(out)
            if min(out.shape[-2:]) < 2 and index < len(self.features) - 1:
                break  # image too small for the deeper stages
        return taps

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """Mean over taps of the squared distance of unit-normalised features."""
        total = x.new_zeros(())
        for both in self.activations(torch.cat([x, y])):
            feats = both / (both.square().sum(dim=1, keepdim=True) + FEATURE_EPS).sqrt()
            fx, fy = feats.chunk(2)
            total = total + (fx - fy).square().sum(dim=1).mean()
        return total / len(self.taps)


class LPIPS(nn.Module):
    """The LPIPS distance, VGG16 variant (Zhang et al. 2018), from local weights (no download).

    ``d(x, y) = sum_l mean_hw sum_c w_lc (u_l(x) - u_l(y))^2`` over the VGG16 activations at
    :data:`VGG16_TAPS` (``relu1_2`` .. ``relu5_3``) of the ImageNet-normalised images, ``u_l`` each
    activation divided by its channel norm at every pixel, ``w_l`` the metric's calibrated
    non-negative channel weights. The paper's input scaling (``[-1, 1]`` images shifted by
    ``(-0.030, -0.088, -0.188)`` and divided by ``(0.458, 0.448, 0.450)``) is the ImageNet
    normalisation of ``[0, 1]`` images, which is what is applied.

    Args:
        vgg_weights: a torchvision ``vgg16`` state dict, as for :class:`VGGPerceptualLoss`.
        linear_weights: the calibrated linear layers released with the metric (its v0.1
            ``vgg.pth``): keys ``lin{l}.model.1.weight`` (or ``lin{l}.model.0.weight``, saved
            without dropout) of shape ``(1, C_l, 1, 1)``, ``l = 0..4``. ``None``: every weight 1,
            the paper's uncalibrated baseline.

    ``forward(x, y)`` returns the ``(B,)`` distances of sRGB batches in ``[0, 1]`` at least
    :data:`LPIPS_MIN_SIDE` pixels on a side (``relu5_3`` is at 1/16 of the resolution).

    Example (random weights, for shape only)::

        metric = LPIPS("vgg16.pth", "lpips_vgg_v0.1.pth")
        metric(x, y)  # (B,), 0 where x == y
    """

    def __init__(self, vgg_weights: str | os.PathLike[str],
                 linear_weights: str | os.PathLike[str] | None = None) -> None:
        super().__init__()
        self.backbone = VGGPerceptualLoss(vgg_weights, taps=VGG16_TAPS)
        channels = [stage[-1] for stage in VGG16_STAGES]
        weights = [torch.ones(1, c, 1, 1) for c in channels]
        if linear_weights is not None:
            weights = _lpips_linear_weights(Path(linear_weights), channels)
        for index, weight in enumerate(weights):
            self.register_buffer(f"lin{index}", weight)
        self.requires_grad_(False).eval()

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        if (x.shape != y.shape or x.ndim != 4 or x.shape[1] != 3
                or min(x.shape[-2:]) < LPIPS_MIN_SIDE):
            raise ValueError(f"LPIPS needs two (B,3,H,W) batches of one shape with H, W >= "
                             f"{LPIPS_MIN_SIDE}, got {tuple(x.shape)} and {tuple(y.shape)}")
        checks.check_finite("LPIPS x", x)
        checks.check_finite("LPIPS y", y)
        distance = x.new_zeros(x.shape[0])
        for index, both in enumerate(self.backbone.activations(torch.cat([x, y]))):
            unit = both / (both.square().sum(dim=1, keepdim=True).sqrt() + FEATURE_EPS)
            ux, uy = unit.chunk(2)
            weight = getattr(self, f"lin{index}").to(ux)
            distance = distance + (weight * (ux - uy).square()).sum(dim=1).mean(dim=(1, 2))
        return distance


def _read_state(path: Path) -> dict[str, Tensor]:
    """A state dict from ``.safetensors``, or from ``.pth``/``.pt`` read with ``weights_only``."""
    if path.suffix == ".safetensors":
        return safetensors.torch.load_file(str(path))
    state: dict[str, Tensor] = torch.load(path, map_location="cpu", weights_only=True)
    return state


def _lpips_linear_weights(path: Path, channels: Sequence[int]) -> list[Tensor]:
    """The ``(1, C, 1, 1)`` channel weights of LPIPS's five linear layers from ``path``."""
    state = _read_state(path)
    weights = []
    for index, width in enumerate(channels):
        keys = [f"lin{index}.model.1.weight", f"lin{index}.model.0.weight"]
        found = [state[k] for k in keys if k in state]
        if not found or tuple(found[0].shape) != (1, width, 1, 1):
            raise ValueError(f"{path}: not LPIPS VGG linear weights: needs {keys[0]} (or "
                             f"{keys[1]}) of shape (1, {width}, 1, 1), got "
                             f"{tuple(found[0].shape) if found else 'nothing'}")
        weight = found[0].float()
        if not torch.isfinite(weight).all() or (weight < 0).any():
            raise ValueError(f"{path}: {keys[0]} must be finite and non-negative")
        weights.append(weight)
    return weights


def _learning_rate(step: int, steps: int, lr: float) -> float:
    t = step / max(steps, 1)
    ramp_down = min(1.0, (1.0 - t) / LR_RAMPDOWN)
    ramp_down = 0.5 - 0.5 * math.cos(ramp_down * math.pi)
    return lr * ramp_down * min(1.0, t / LR_RAMPUP)


@torch.no_grad()
def _w_spread(G: Generator, w_avg: Tensor, seed: int) -> float:
    rng = torch.Generator().manual_seed(seed)
    z = torch.randn(W_STD_SAMPLES, G.z_dim, generator=rng).to(w_avg)
    w = G.mapping(z)[:, 0]
    return float((w - w_avg).square().sum(dim=1).mean().sqrt())


def invert(image: Tensor, G: Generator, steps: int = DEFAULT_STEPS, lr: float = DEFAULT_LR,
           seed: int = 0, perceptual: Perceptual | str | os.PathLike[str] | None = None, *,
           l1_weight: float = 1.0, l2_weight: float = 1.0, ssim_weight: float = 1.0,
           perceptual_weight: float = 1.0, w_noise: float = DEFAULT_W_NOISE,
           noise_mode: str = "const") -> Tensor:
    """Find W+ latents whose rendering reproduces ``image``.

    Args:
        image: ``(B,3,H,W)`` or ``(3,H,W)`` in ``[0, 1]`` (resized to the generator's resolution
            with antialiasing when the size differs).
        G: the generator (not modified; its parameters receive no gradients).
        steps: Adam steps.
        lr: peak learning rate.
        seed: seeds the latent noise (and the samples estimating the spread of ``w``).
        perceptual: None, a callable ``(x, y) -> scalar`` on ``[0, 1]`` images, or the path of
            local VGG16 weights (see :class:`VGGPerceptualLoss`).
        l1_weight: weight of the mean absolute pixel error.
        l2_weight: weight of the mean squared pixel error.
        ssim_weight: weight of :func:`multiscale_ssim_loss`.
        perceptual_weight: weight of the perceptual term.
        w_noise: initial latent noise relative to the spread of ``w`` (0 disables it).
        noise_mode: the generator's noise inputs during the fit.

    Returns:
        ``ws (B, num_ws, w_dim)`` (detached), on the generator's device and dtype.

    Example:
        >>> G = Generator(8, 0, 8, 8, 3, mapping_kwargs={"num_layers": 1},
        ...               synthesis_kwargs={"channel_base": 64, "channel_max": 8})
        >>> invert(torch.rand(1, 3, 8, 8), G, steps=2).shape
        torch.Size([1, 4, 8])
    """
    image = checks.check_tensor("image", image)
    checks.check_floating("image", image)
    if image.ndim == 3:
        image = image.unsqueeze(0)
    checks.check_shape("image", image, ("B", G.img_channels, "H", "W"))
    checks.check_finite("image", image)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    param = G.synthesis.b4.const
    target = image.to(device=param.device, dtype=param.dtype)
    resolution = G.img_resolution
    if target.shape[-2:] != (resolution, resolution):
        target = F.interpolate(target, size=(resolution, resolution), mode="bilinear",
                               align_corners=False, antialias=True)
    if perceptual is not None and not callable(perceptual):
        perceptual = VGGPerceptualLoss(perceptual).to(device=param.device, dtype=param.dtype)

    w_avg = getattr(G.mapping, "w_avg", None)
    if w_avg is None:
        w_avg = estimate_w_avg(G, seed=seed)
    w_avg = w_avg.detach().to(param)
    spread = _w_spread(G, w_avg, seed) if w_noise > 0 else 0.0
    ws = w_avg.expand(target.shape[0], G.num_ws, G.w_dim).clone().requires_grad_(True)
    optimizer = torch.optim.Adam([ws], lr=lr, betas=(0.9, 0.999))
    rng = torch.Generator(device=param.device).manual_seed(seed)

    for step in range(steps):
        for group in optimizer.param_groups:
            group["lr"] = _learning_rate(step, steps, lr)
        noise_scale = spread * w_noise * max(0.0, 1.0 - step / (NOISE_RAMP * steps)) ** 2
        ws_in = ws
        if noise_scale > 0:
            ws_in = ws + noise_scale * torch.randn(ws.shape, generator=rng, device=ws.device,
                                                   dtype=ws.dtype)
        rendering = (G.synthesis(ws_in, noise_mode=noise_mode) + 1.0) * 0.5
        loss = (l1_weight * (rendering - target).abs().mean()
                + l2_weight * (rendering - target).square().mean()
                + ssim_weight * multiscale_ssim_loss(rendering.clamp(0, 1), target))
        if perceptual is not None:
            loss = loss + perceptual_weight * perceptual(rendering, target)
        (grad,) = torch.autograd.grad(loss, [ws])
        ws.grad = grad
        optimizer.step()
    return ws.detach()
