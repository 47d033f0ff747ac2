"""StyleGAN2 generator in plain PyTorch, parameter-compatible with stylegan2-ada-pytorch ``G_ema``.

The network is the config-F generator of StyleGAN2: an MLP mapping network ``z -> w`` with a
tracked average ``w_avg`` (truncation trick), and a synthesis network of modulated, demodulated
3x3 convolutions with per-layer noise inputs and the "skip" output architecture (one toRGB per
resolution, the running image upsampled with a [1,3,3,1] FIR filter and summed).

Parameter and buffer names and shapes follow ``G_ema`` of NVIDIA's stylegan2-ada-pytorch, so a
state dict taken from one of its snapshots loads key for key (``strict=True``). As there, the
equalized-learning-rate scales (``1/sqrt(fan_in)`` and the mapping lr multiplier) are applied at
run time and never stored. Only standard PyTorch operators are used: no custom CUDA kernels, the
same code runs on CPU and CUDA. Everything runs in the parameters' dtype (``num_fp16_res`` is
accepted for configuration compatibility but mixed precision is not used).

Images come out in ``[-1, 1]`` like StyleGAN's; :func:`to_unit_range` maps them to ``[0, 1]``.

References:
    T. Karras, S. Laine, T. Aila, "A Style-Based Generator Architecture for Generative Adversarial
    Networks", CVPR 2019 (mapping network, styles, noise inputs, truncation trick, the [1,3,3,1]
    binomial filter for resampling).
    T. Karras, S. Laine, M. Aittala, J. Hellsten, J. Lehtinen, T. Aila, "Analyzing and Improving
    the Image Quality of StyleGAN", CVPR 2020 (weight modulation/demodulation, Eq. 1-3, and the
    skip generator, Fig. 7).
    T. Karras, T. Aila, S. Laine, J. Lehtinen, "Progressive Growing of GANs", ICLR 2018
    (equalized learning rate, pixelwise feature normalisation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug import checks

NORMALIZE_EPS = 1e-8  # second-moment normalisation of z (Karras et al. 2018, Eq. 1)
DEMODULATION_EPS = 1e-8  # epsilon of the demodulation (Karras et al. 2020, Eq. 3)
LRELU_SLOPE = 0.2
# Activation gains that keep the signal's second moment (He et al. 2015): sqrt(2) for (leaky) ReLU.
ACTIVATION_GAINS = {"linear": 1.0, "relu": math.sqrt(2.0), "lrelu": math.sqrt(2.0)}
DEFAULT_RESAMPLE_FILTER = (1, 3, 3, 1)
NOISE_MODES = ("const", "random", "none")
UPSAMPLE_FACTOR = 2
MIN_RESOLUTION = 4


def normalize_2nd_moment(x: Tensor, dim: int = 1, eps: float = NORMALIZE_EPS) -> Tensor:
    """Scale ``x`` to unit mean square along ``dim`` (pixel norm, Karras et al. 2018, Eq. 1).

    Args:
        x: any tensor.
        dim: dimension to normalise over.
        eps: added to the mean square.

    Returns:
        ``x / sqrt(mean(x^2) + eps)``, same shape.

    Example:
        >>> round(normalize_2nd_moment(torch.tensor([[3.0, 4.0]])).square().mean().item(), 6)
        1.0
    """
    return x * (x.square().mean(dim=dim, keepdim=True) + eps).rsqrt()


def setup_filter(taps: Sequence[float] | Tensor) -> Tensor:
    """Build the normalised 2-D FIR filter of a 1-D (separable) or 2-D kernel.

    Args:
        taps: 1-D taps (outer product taken) or a 2-D kernel.

    Returns:
        float32 ``(k, k)`` kernel summing to 1 (unit DC gain).

    Example:
        >>> setup_filter([1, 3, 3, 1]).sum().item()
        1.0
    """
    f = torch.as_tensor(taps, dtype=torch.float32)
    if f.ndim == 1:
        f = torch.outer(f, f)
    if f.ndim != 2 or f.numel() == 0:
        raise ValueError(f"resample filter must be 1-D or 2-D taps, got shape {tuple(f.shape)}")
    return f / f.sum()


def fir_filter_2d(x: Tensor, f: Tensor, padding: tuple[int, int, int, int],
                  gain: float = 1.0) -> Tensor:
    """Pad (negative values crop) and convolve every channel with the 2-D FIR filter ``f``.

    Args:
        x: ``(B,C,H,W)`` signal.
        f: ``(kh,kw)`` filter (true convolution: the filter is flipped before correlating).
        padding: ``(left, right, top, bottom)``.
        gain: scale applied to the filter.

    Returns:
        ``(B,C,H+top+bottom-kh+1,W+left+right-kw+1)``.

    Example:
        >>> fir_filter_2d(torch.ones(1, 2, 4, 4), setup_filter([1, 1]), (0, 1, 0, 1)).shape
        torch.Size([1, 2, 4, 4])
    """
    channels = x.shape[1]
    x = F.pad(x, list(padding))
    kernel = (f.to(x.dtype) * gain).flip((0, 1))
    kernel = kernel[None, None].expand(channels, 1, *f.shape)
    return F.conv2d(x, kernel, groups=channels)


def upsample_2d(x: Tensor, f: Tensor, factor: int = UPSAMPLE_FACTOR) -> Tensor:
    """Upsample by zero insertion followed by the FIR filter ``f`` with gain ``factor**2``.

    The padding ``((k + factor - 1) // 2, (k - factor) // 2)`` per axis keeps the sample grid of
    stylegan2-ada-pytorch's ``upsample2d``.

    Args:
        x: ``(B,C,H,W)``.
        f: ``(k,k)`` normalised filter (:func:`setup_filter`).
        factor: integer upsampling factor.

    Returns:
        ``(B,C,factor*H,factor*W)``; a constant signal stays constant away from the border.

    Example:
        >>> upsample_2d(torch.ones(1, 1, 4, 4), setup_filter([1, 3, 3, 1]))[0, 0, 3, 3].item()
        1.0
    """
    batch, channels, height, width = x.shape
    upsampled = x.new_zeros(batch, channels, height * factor, width * factor)
    upsampled[:, :, ::factor, ::factor] = x
    kh, kw = f.shape
    pad_x = ((kw + factor - 1) // 2, (kw - factor) // 2)
    pad_y = ((kh + factor - 1) // 2, (kh - factor) // 2)
    return fir_filter_2d(upsampled, f, (*pad_x, *pad_y), gain=float(factor * factor))


def modulated_conv2d(x: Tensor, weight: Tensor, styles: Tensor, demodulate: bool = True,
                     up: int = 1, padding: int = 0,
                     resample_filter: Tensor | None = None) -> Tensor:
    """Convolution whose weights are scaled per sample by ``styles`` (Karras et al. 2020, Eq. 1-3).

    ``w'_oihw = s_i w_oihw`` (modulation); with ``demodulate`` each output channel is divided by
    ``sqrt(sum_ihw w'^2 + eps)``. Runs as one grouped convolution over the batch. With ``up=2``
    the input is upsampled by a stride-2 transposed convolution followed by the FIR filter
    (gain 4), which equals zero insertion, filtering and convolution.

    Args:
        x: ``(B,I,H,W)`` activations.
        weight: ``(O,I,k,k)``.
        styles: ``(B,I)`` modulation coefficients.
        demodulate: normalise the modulated weights.
        up: 1 or 2.
        padding: zero padding of the (upsampled) input.
        resample_filter: ``(f,f)`` FIR filter, required when ``up > 1``.

    Returns:
        ``(B,O,up*H,up*W)`` for odd ``k`` with ``padding = k // 2``.

    Example:
        >>> modulated_conv2d(torch.ones(2, 3, 4, 4), torch.ones(5, 3, 3, 3), torch.ones(2, 3),
        ...                  padding=1).shape
        torch.Size([2, 5, 4, 4])
    """
    batch, in_channels, height, width = x.shape
    out_channels, _, kh, kw = weight.shape
    w = weight.unsqueeze(0) * styles.reshape(batch, 1, in_channels, 1, 1)
    if demodulate:
        w = w * (w.square().sum(dim=(2, 3, 4)) + DEMODULATION_EPS).rsqrt().reshape(
            batch, out_channels, 1, 1, 1)
    x = x.reshape(1, batch * in_channels, height, width)
    if up == 1:
        out = F.conv2d(x, w.reshape(batch * out_channels, in_channels, kh, kw),
                       padding=padding, groups=batch)
    else:
        if resample_filter is None:
            raise ValueError("modulated_conv2d with up > 1 needs a resample_filter")
        w_t = w.transpose(1, 2).reshape(batch * in_channels, out_channels, kh, kw)
        out = F.conv_transpose2d(x, w_t, stride=up, groups=batch)
        fh, fw = resample_filter.shape
        # Padding of the filtered transposed-convolution output so that the result lies on the
        # same grid as "zero-insert, pad by `padding`, FIR filter, k x k convolution".
        pad_x = (padding + (fw + up - 1) // 2 - (kw - 1), padding + (fw - up) // 2 - (kw - up))
        pad_y = (padding + (fh + up - 1) // 2 - (kh - 1), padding + (fh - up) // 2 - (kh - up))
        out = fir_filter_2d(out, resample_filter, (*pad_x, *pad_y), gain=float(up * up))
    return out.reshape(batch, out_channels, *out.shape[2:])


def bias_activation(x: Tensor, bias: Tensor | None, activation: str = "linear",
                    gain: float = 1.0, clamp: float | None = None) -> Tensor:
    """Add a per-channel bias (dim 1), apply the activation, scale by ``gain``, optionally clamp.

    Args:
        x: ``(B,C,...)``.
        bias: ``(C,)`` or None.
        activation: ``'linear'``, ``'relu'`` or ``'lrelu'`` (slope 0.2).
        gain: output scale.
        clamp: clamp the result to ``[-clamp, clamp]`` when given.

    Returns:
        Same shape as ``x``.

    Example:
        >>> bias_activation(torch.tensor([[-1.0, 1.0]]), None, "lrelu", gain=2.0).tolist()
        [[-0.4000...,  2.0]]
    """
    if bias is not None:
        x = x + bias.to(x.dtype).reshape(1, -1, *([1] * (x.ndim - 2)))
    if activation == "lrelu":
        x = F.leaky_relu(x, LRELU_SLOPE)
    elif activation == "relu":
        x = F.relu(x)
    if gain != 1.0:
        x = x * gain
    if clamp is not None:
        x = x.clamp(-clamp, clamp)
    return x


def _check_activation(activation: str) -> None:
    if activation not in ACTIVATION_GAINS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATION_GAINS)}, got "
                         f"{activation!r}")


class FullyConnectedLayer(nn.Module):
    """Dense layer with equalized learning rate: stored ``W ~ N(0, 1/lr^2)``, used ``W lr/sqrt(n)``.

    Parameters: ``weight (out, in)``, ``bias (out,)``.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True,
                 activation: str = "linear", lr_multiplier: float = 1.0,
                 bias_init: float = 0.0) -> None:
        super().__init__()
        _check_activation(activation)
        self.activation = activation
        self.weight = nn.Parameter(torch.randn(out_features, in_features) / lr_multiplier)
        self.bias = nn.Parameter(torch.full((out_features,), float(bias_init))) if bias else None
        self.weight_gain = lr_multiplier / math.sqrt(in_features)
        self.bias_gain = lr_multiplier

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight.to(x.dtype) * self.weight_gain
        bias = None if self.bias is None else self.bias * self.bias_gain
        return bias_activation(x @ w.t(), bias, self.activation, ACTIVATION_GAINS[self.activation])


class MappingNetwork(nn.Module):
    """MLP ``(z, c) -> w`` broadcast to ``num_ws`` layers, with the tracked average ``w_avg``.

    Args:
        z_dim: latent size (0: no latent, labels only).
        c_dim: label size (0: unconditional).
        w_dim: size of ``w``.
        num_ws: number of broadcast copies (the synthesis network's ``num_ws``).
        num_layers: number of dense layers (8 in StyleGAN2 config F).
        embed_features: label embedding size (default ``w_dim``).
        layer_features: hidden size (default ``w_dim``).
        activation: ``'lrelu'``, ``'relu'`` or ``'linear'``.
        lr_multiplier: equalized-lr multiplier of the dense layers (0.01).
        w_avg_beta: decay of the moving average of ``w`` updated in training mode; ``None``
            disables tracking (and truncation).

    Parameters: ``fc{i}.weight/bias``, ``embed.weight/bias`` when ``c_dim > 0``; buffer ``w_avg``.
    """

    fc0: FullyConnectedLayer
    embed: FullyConnectedLayer
    w_avg: Tensor

    def __init__(self, z_dim: int, c_dim: int, w_dim: int, num_ws: int, num_layers: int = 8,
                 embed_features: int | None = None, layer_features: int | None = None,
                 activation: str = "lrelu", lr_multiplier: float = 0.01,
                 w_avg_beta: float | None = 0.995) -> None:
        super().__init__()
        if z_dim < 0 or c_dim < 0 or z_dim + c_dim == 0:
            raise ValueError(f"MappingNetwork needs z_dim > 0 or c_dim > 0, got {z_dim}, {c_dim}")
        if num_layers < 1:
            raise ValueError(f"MappingNetwork.num_layers must be >= 1, got {num_layers}")
        self.z_dim = z_dim
        self.c_dim = c_dim
        self.w_dim = w_dim
        self.num_ws = num_ws
        self.num_layers = num_layers
        self.w_avg_beta = w_avg_beta
        embed = (w_dim if embed_features is None else embed_features) if c_dim > 0 else 0
        hidden = w_dim if layer_features is None else layer_features
        features = [z_dim + embed] + [hidden] * (num_layers - 1) + [w_dim]
        if c_dim > 0:
            self.embed = FullyConnectedLayer(c_dim, embed)
        for idx in range(num_layers):
            self.add_module(f"fc{idx}", FullyConnectedLayer(
                features[idx], features[idx + 1], activation=activation,
                lr_multiplier=lr_multiplier))
        if w_avg_beta is not None:
            self.register_buffer("w_avg", torch.zeros(w_dim))

    def forward(self, z: Tensor | None, c: Tensor | None = None, truncation_psi: float = 1.0,
                truncation_cutoff: int | None = None) -> Tensor:
        """Map latents to ``(B, num_ws, w_dim)``.

        Truncation (Karras et al. 2019, Sec. 3): ``w' = w_avg + psi (w - w_avg)`` on the first
        ``truncation_cutoff`` layers (all when None). In training mode ``w_avg`` moves toward the
        batch mean with decay ``w_avg_beta``.
        """
        dtype = self.fc0.weight.dtype
        x = None
        if self.z_dim > 0:
            z = checks.check_tensor("z", z)
            checks.check_shape("z", z, ("B", self.z_dim))
            x = normalize_2nd_moment(z.to(dtype))
        if self.c_dim > 0:
            c = checks.check_tensor("c", c)
            checks.check_shape("c", c, ("B", self.c_dim))
            y = normalize_2nd_moment(self.embed(c.to(dtype)))
            x = y if x is None else torch.cat([x, y], dim=1)
        assert x is not None
        for idx in range(self.num_layers):
            x = getattr(self, f"fc{idx}")(x)
        if self.w_avg_beta is not None and self.training:
            self.w_avg.copy_(x.detach().mean(dim=0).lerp(self.w_avg, self.w_avg_beta))
        ws = x.unsqueeze(1).repeat(1, self.num_ws, 1)
        if truncation_psi != 1:
            if self.w_avg_beta is None:
                raise ValueError("truncation needs w_avg, but this mapping network tracks none "
                                 "(w_avg_beta=None)")
            cutoff = self.num_ws if truncation_cutoff is None else truncation_cutoff
            head = self.w_avg.lerp(ws[:, :cutoff], truncation_psi)
            ws = torch.cat([head, ws[:, cutoff:]], dim=1)
        return ws


class SynthesisLayer(nn.Module):
    """Modulated 3x3 convolution, noise input, bias and activation (Karras et al. 2020, Fig. 2d).

    Parameters: ``affine.weight (in, w_dim)``, ``affine.bias (in,)`` (initialised to 1),
    ``weight (out, in, k, k)``, ``bias (out,)``, ``noise_strength ()``; buffers
    ``resample_filter (f, f)`` and ``noise_const (res, res)``.
    """

    resample_filter: Tensor
    noise_const: Tensor

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, resolution: int,
                 kernel_size: int = 3, up: int = 1, use_noise: bool = True,
                 activation: str = "lrelu",
                 resample_filter: Sequence[float] = DEFAULT_RESAMPLE_FILTER,
                 conv_clamp: float | None = None) -> None:
        super().__init__()
        _check_activation(activation)
        self.resolution = resolution
        self.up = up
        self.use_noise = use_noise
        self.activation = activation
        self.conv_clamp = conv_clamp
        self.padding = kernel_size // 2
        self.act_gain = ACTIVATION_GAINS[activation]
        self.register_buffer("resample_filter", setup_filter(resample_filter))
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1.0)
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size,
                                               kernel_size))
        if use_noise:
            self.register_buffer("noise_const", torch.randn(resolution, resolution))
            self.noise_strength = nn.Parameter(torch.zeros(()))
        self.bias = nn.Parameter(torch.zeros(out_channels))

    def forward(self, x: Tensor, w: Tensor, noise_mode: str = "const",
                noise_generator: torch.Generator | None = None, gain: float = 1.0) -> Tensor:
        styles = self.affine(w)
        out = modulated_conv2d(x, self.weight.to(x.dtype), styles, demodulate=True, up=self.up,
                               padding=self.padding, resample_filter=self.resample_filter)
        if self.use_noise and noise_mode == "random":
            shape = (x.shape[0], 1, self.resolution, self.resolution)
            source = x.device if noise_generator is None else noise_generator.device
            noise = torch.randn(shape, generator=noise_generator, device=source, dtype=x.dtype)
            noise = noise.to(x.device)
            out = out + noise * self.noise_strength
        elif self.use_noise and noise_mode == "const":
            out = out + self.noise_const.to(x.dtype) * self.noise_strength
        clamp = None if self.conv_clamp is None else self.conv_clamp * gain
        return bias_activation(out, self.bias, self.activation, self.act_gain * gain, clamp)


class ToRGBLayer(nn.Module):
    """Modulated 1x1 convolution to image channels, without demodulation (Karras et al. 2020).

    Parameters: ``affine.weight/bias``, ``weight (img_channels, in, k, k)``, ``bias``.
    """

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, kernel_size: int = 1,
                 conv_clamp: float | None = None) -> None:
        super().__init__()
        self.conv_clamp = conv_clamp
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1.0)
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size,
                                               kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.weight_gain = 1.0 / math.sqrt(in_channels * kernel_size**2)

    def forward(self, x: Tensor, w: Tensor) -> Tensor:
        styles = self.affine(w) * self.weight_gain
        out = modulated_conv2d(x, self.weight.to(x.dtype), styles, demodulate=False)
        return bias_activation(out, self.bias, "linear", 1.0, self.conv_clamp)


class SynthesisBlock(nn.Module):
    """One resolution of the skip generator: (const or 2x upsampling conv), conv, toRGB.

    The first block (``in_channels == 0``) starts from the learned ``const (C, 4, 4)``.
    Parameters: ``const``, ``conv0``, ``conv1``, ``torgb``; buffer ``resample_filter``.
    """

    resample_filter: Tensor

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, resolution: int,
                 img_channels: int, is_last: bool, architecture: str = "skip",
                 resample_filter: Sequence[float] = DEFAULT_RESAMPLE_FILTER,
                 conv_clamp: float | None = None, use_fp16: bool = False,
                 fp16_channels_last: bool = False, **layer_kwargs: Any) -> None:
        super().__init__()
        if architecture != "skip":
            raise ValueError(f"only the 'skip' synthesis architecture is implemented, got "
                             f"{architecture!r}")
        del use_fp16, fp16_channels_last  # mixed precision is not used; see the module docstring
        self.in_channels = in_channels
        self.w_dim = w_dim
        self.resolution = resolution
        self.img_channels = img_channels
        self.is_last = is_last
        self.architecture = architecture
        self.register_buffer("resample_filter", setup_filter(resample_filter))
        self.num_conv = 0
        self.num_torgb = 0
        if in_channels == 0:
            self.const = nn.Parameter(torch.randn(out_channels, resolution, resolution))
        else:
            self.conv0 = SynthesisLayer(in_channels, out_channels, w_dim, resolution,
                                        up=UPSAMPLE_FACTOR, resample_filter=resample_filter,
                                        conv_clamp=conv_clamp, **layer_kwargs)
            self.num_conv += 1
        self.conv1 = SynthesisLayer(out_channels, out_channels, w_dim, resolution,
                                    resample_filter=resample_filter, conv_clamp=conv_clamp,
                                    **layer_kwargs)
        self.num_conv += 1
        self.torgb = ToRGBLayer(out_channels, img_channels, w_dim, conv_clamp=conv_clamp)
        self.num_torgb += 1

    def forward(self, x: Tensor | None, img: Tensor | None, ws: Tensor, noise_mode: str = "const",
                noise_generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        layer_ws = iter(ws.unbind(dim=1))
        if self.in_channels == 0:
            x = self.const.to(ws.dtype).unsqueeze(0).repeat(ws.shape[0], 1, 1, 1)
            x = self.conv1(x, next(layer_ws), noise_mode, noise_generator)
        else:
            assert x is not None
            x = self.conv0(x, next(layer_ws), noise_mode, noise_generator)
            x = self.conv1(x, next(layer_ws), noise_mode, noise_generator)
        rgb = self.torgb(x, next(layer_ws))
        img = rgb if img is None else upsample_2d(img, self.resample_filter) + rgb
        return x, img


def channels_per_resolution(img_resolution: int, channel_base: int = 32768,
                            channel_max: int = 512,
                            channels: Mapping[int | str, int] | None = None) -> dict[int, int]:
    """Feature channels of each block: ``min(channel_base // res, channel_max)`` (or explicit).

    Args:
        img_resolution: output resolution (power of two >= 4).
        channel_base: overall channel multiplier.
        channel_max: channel cap.
        channels: explicit ``{resolution: channels}`` (keys may be strings, as read from JSON);
            overrides the formula and must cover every resolution.

    Returns:
        ``{4: c4, 8: c8, ..., img_resolution: c}``.

    Example:
        >>> channels_per_resolution(16, channel_base=256, channel_max=32)
        {4: 32, 8: 32, 16: 16}
    """
    resolutions = [2**i for i in range(2, int(math.log2(img_resolution)) + 1)]
    if channels is None:
        return {res: min(channel_base // res, channel_max) for res in resolutions}
    given = {int(res): int(ch) for res, ch in channels.items()}
    if sorted(given) != resolutions or min(given.values()) < 1:
        raise ValueError(f"channels must give a positive count for each resolution {resolutions}, "
                         f"got {given}")
    return given


class SynthesisNetwork(nn.Module):
    """Blocks ``b4, b8, ..., b{img_resolution}``; consumes ``ws (B, num_ws, w_dim)``.

    ``num_ws = 2 log2(img_resolution) - 2``: one ``w`` per convolution plus one for the last toRGB;
    block ``b{res}`` reads its convolutions' ``w`` and shares its toRGB ``w`` with the next
    block's first convolution (stylegan2-ada-pytorch's layout).

    Args:
        w_dim: size of ``w``.
        img_resolution: output resolution, a power of two >= 4.
        img_channels: output channels.
        channel_base: see :func:`channels_per_resolution`.
        channel_max: see :func:`channels_per_resolution`.
        num_fp16_res: accepted for compatibility; ignored (no mixed precision).
        channels: explicit channels per resolution (used for rosinality checkpoints).
        **block_kwargs: ``architecture``, ``resample_filter``, ``conv_clamp``, ``use_noise``,
            ``activation``, ``kernel_size``, ``fp16_channels_last`` (ignored).
    """

    b4: SynthesisBlock

    def __init__(self, w_dim: int, img_resolution: int, img_channels: int,
                 channel_base: int = 32768, channel_max: int = 512, num_fp16_res: int = 0,
                 channels: Mapping[int | str, int] | None = None, **block_kwargs: Any) -> None:
        super().__init__()
        if img_resolution < MIN_RESOLUTION or img_resolution & (img_resolution - 1):
            raise ValueError(f"img_resolution must be a power of two >= {MIN_RESOLUTION}, got "
                             f"{img_resolution}")
        del num_fp16_res
        self.w_dim = w_dim
        self.img_resolution = img_resolution
        self.img_channels = img_channels
        self.channels = channels_per_resolution(img_resolution, channel_base, channel_max,
                                                channels)
        self.block_resolutions = sorted(self.channels)
        self.num_ws = 0
        for res in self.block_resolutions:
            is_last = res == img_resolution
            block = SynthesisBlock(self.channels[res // 2] if res > MIN_RESOLUTION else 0,
                                   self.channels[res], w_dim, res, img_channels, is_last,
                                   **block_kwargs)
            self.num_ws += block.num_conv + (block.num_torgb if is_last else 0)
            self.add_module(f"b{res}", block)

    def forward(self, ws: Tensor, noise_mode: str = "const",
                noise_generator: torch.Generator | None = None) -> Tensor:
        """Render ``ws (B, num_ws, w_dim)`` to images ``(B, img_channels, R, R)`` in ~[-1, 1].

        ``noise_mode``: ``'const'`` (the stored noise, deterministic), ``'random'`` (fresh
        Gaussian noise from ``noise_generator``) or ``'none'``.
        """
        ws = checks.check_tensor("ws", ws)
        checks.check_shape("ws", ws, ("B", self.num_ws, self.w_dim))
        if noise_mode not in NOISE_MODES:
            raise ValueError(f"noise_mode must be one of {NOISE_MODES}, got {noise_mode!r}")
        ws = ws.to(self.b4.const.dtype)
        x = img = None
        w_idx = 0
        for res in self.block_resolutions:
            block = getattr(self, f"b{res}")
            block_ws = ws.narrow(1, w_idx, block.num_conv + block.num_torgb)
            x, img = block(x, img, block_ws, noise_mode, noise_generator)
            w_idx += block.num_conv
        assert img is not None
        return img


class Generator(nn.Module):
    """StyleGAN2 generator ``G(z, c) = synthesis(mapping(z, c))`` with ada-pytorch's ``G_ema`` keys.

    Args:
        z_dim: latent size.
        c_dim: label size (0 for unconditional).
        w_dim: intermediate latent size.
        img_resolution: output resolution (power of two >= 4).
        img_channels: output channels.
        mapping_kwargs: :class:`MappingNetwork` options (``num_layers``, ``lr_multiplier``, ...).
        synthesis_kwargs: :class:`SynthesisNetwork` options (``channel_base``, ``channel_max``,
            ``conv_clamp``, ...).

    Attributes:
        z_dim, c_dim, w_dim, num_ws, img_resolution, img_channels; ``mapping`` and ``synthesis``
        (callable as ``G.mapping(z, c=None, truncation_psi=1, truncation_cutoff=None)`` and
        ``G.synthesis(ws, noise_mode='const')``).

    Example:
        >>> G = Generator(8, 0, 8, 16, 3, mapping_kwargs={"num_layers": 2},
        ...               synthesis_kwargs={"channel_base": 128, "channel_max": 8})
        >>> G.num_ws, G(torch.zeros(2, 8)).shape
        (6, torch.Size([2, 3, 16, 16]))
    """

    def __init__(self, z_dim: int, c_dim: int, w_dim: int, img_resolution: int,
                 img_channels: int, mapping_kwargs: Mapping[str, Any] | None = None,
                 synthesis_kwargs: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        self.z_dim = z_dim
        self.c_dim = c_dim
        self.w_dim = w_dim
        self.img_resolution = img_resolution
        self.img_channels = img_channels
        self._mapping_kwargs = dict(mapping_kwargs or {})
        self._synthesis_kwargs = dict(synthesis_kwargs or {})
        self.synthesis = SynthesisNetwork(w_dim=w_dim, img_resolution=img_resolution,
                                          img_channels=img_channels, **self._synthesis_kwargs)
        self.num_ws = self.synthesis.num_ws
        self.mapping = MappingNetwork(z_dim=z_dim, c_dim=c_dim, w_dim=w_dim, num_ws=self.num_ws,
                                      **self._mapping_kwargs)

    @property
    def config(self) -> dict[str, Any]:
        """Constructor arguments as a JSON-serialisable dict: ``Generator(**G.config)`` rebuilds it.

        Explicit ``channels`` are written with string keys (JSON); the constructor accepts both.
        """
        synthesis = dict(self._synthesis_kwargs)
        if synthesis.get("channels") is not None:
            synthesis["channels"] = {str(k): int(v) for k, v in synthesis["channels"].items()}
        if "resample_filter" in synthesis:
            synthesis["resample_filter"] = [float(t) for t in synthesis["resample_filter"]]
        return {"z_dim": self.z_dim, "c_dim": self.c_dim, "w_dim": self.w_dim,
                "img_resolution": self.img_resolution, "img_channels": self.img_channels,
                "mapping_kwargs": dict(self._mapping_kwargs), "synthesis_kwargs": synthesis}

    def forward(self, z: Tensor | None, c: Tensor | None = None, truncation_psi: float = 1.0,
                truncation_cutoff: int | None = None, noise_mode: str = "const",
                noise_generator: torch.Generator | None = None) -> Tensor:
        """Images ``(B, img_channels, R, R)`` in ~[-1, 1] from ``z (B, z_dim)``."""
        ws = self.mapping(z, c, truncation_psi=truncation_psi,
                          truncation_cutoff=truncation_cutoff)
        return self.synthesis(ws, noise_mode=noise_mode, noise_generator=noise_generator)


def to_unit_range(images: Tensor) -> Tensor:
    """Map generator output from ``[-1, 1]`` to ``[0, 1]`` (clamped), the library's image range.

    Example:
        >>> to_unit_range(torch.tensor([-1.0, 0.0, 1.0, 3.0])).tolist()
        [0.0, 0.5, 1.0, 1.0]
    """
    return ((images + 1.0) * 0.5).clamp(0.0, 1.0)


def from_unit_range(images: Tensor) -> Tensor:
    """Map ``[0, 1]`` images to the generator's ``[-1, 1]`` range.

    Example:
        >>> from_unit_range(torch.tensor([0.0, 0.5, 1.0])).tolist()
        [-1.0, 0.0, 1.0]
    """
    return images * 2.0 - 1.0


@torch.no_grad()
def estimate_w_avg(G: Generator, num_samples: int = 10_000, seed: int = 0,
                   batch_size: int = 1000) -> Tensor:
    """Monte Carlo estimate of ``E_z[mapping(z)]`` with ``z ~ N(0, I)`` from a seeded generator.

    Used where a checkpoint carries no ``w_avg`` (rosinality's training checkpoints).

    Args:
        G: the generator (unconditional).
        num_samples: number of latents.
        seed: seed of the CPU ``torch.Generator`` that draws them.
        batch_size: latents per mapping call.

    Returns:
        ``(w_dim,)`` on the generator's device and dtype.

    Example:
        >>> G = Generator(8, 0, 8, 8, 3, mapping_kwargs={"num_layers": 1})
        >>> estimate_w_avg(G, num_samples=10).shape
        torch.Size([8])
    """
    if G.c_dim > 0:
        raise ValueError("estimate_w_avg needs an unconditional generator (c_dim == 0)")
    rng = torch.Generator().manual_seed(seed)
    param = G.mapping.fc0.weight
    total = torch.zeros(G.w_dim, dtype=torch.float64, device=param.device)
    done = 0
    was_training = G.mapping.training
    G.mapping.eval()  # no w_avg update while estimating it
    while done < num_samples:
        n = min(batch_size, num_samples - done)
        z = torch.randn(n, G.z_dim, generator=rng, dtype=torch.float64).to(param)
        total += G.mapping(z)[:, 0].double().sum(dim=0)
        done += n
    G.mapping.train(was_training)
    return (total / num_samples).to(param.dtype)
