"""The bundled estimators' networks: the U-Net, its two configurations (depth + normals,
intrinsics), their inputs (normalised image, camera ray channels) and the decoding of their outputs
(log depth, camera-facing unit normals, albedo, log shading and tint).

:mod:`physlit_aug.estimators.bundled` wraps them into estimators (weights on disk, working
resolution, refinement); training (:mod:`training.train_estimators`) builds them from here.

References:
    O. Ronneberger, P. Fischer, T. Brox, "U-Net: Convolutional Networks for Biomedical Image
    Segmentation", MICCAI 2015.
    W. Liu, A. Rabinovich, A. Berg, "ParseNet: Looking Wider to See Better", 2015 (global context).
    R. Liu et al., "An intriguing failing of convolutional neural networks and the CoordConv
    solution", NeurIPS 2018 (coordinate input channels).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug.physics.color import luminance
from physlit_aug.physics.geometry import intrinsics_from_fov  # noqa: F401  (doctests)

RAY_CHANNELS = 2
"""Extra input channels of the depth net: :func:`ray_channels`."""
EPS = 1e-6
LOG_DEPTH_RANGE = (-4.0, 5.0)
"""Clamp of the predicted log depth: depth in ``[0.018, 148]`` scene units."""
LOG_SHADING_RANGE = (-9.0, 4.0)
"""Clamp of log shading in image units (linear RGB)."""
TINT_LOG_RANGE = 1.0
"""The tint's log channel ratios are bounded by ``+-`` this (``tanh``), a saturation bound."""
FACING_COSINE = 1e-3
"""Normals are made to satisfy ``dot(n, ray) <= -FACING_COSINE`` (strictly facing)."""
INPUT_STD_FLOOR = 0.05
"""Floor of the per-image standard deviation used to normalise the network input."""
SKY_HEAD = "sky"
"""Name of the depth net's optional head: the logit that a pixel shows no surface (sky, void)."""
SKY_LEVEL = 1
"""The sky head predicts at the stride of this level (1/4 of the input: the sky is smooth)."""


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of a bundled U-Net (stored in the weight file's metadata).

    Args:
        in_channels: input channels.
        channels: feature channels per level; level ``i`` has stride ``2**(i + 1)`` (the first
            convolution already halves the resolution: nothing runs at the input resolution).
        heads: decoder name -> ``(out_channels, finest_level)``; a head predicts at the stride of
            its finest level (``0``: half the input resolution) and the caller upsamples.
    """

    in_channels: int
    channels: tuple[int, ...] = (16, 32, 64, 96)
    heads: dict[str, tuple[int, int]] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> UNetConfig:
        raw = json.loads(text)
        return cls(in_channels=int(raw["in_channels"]),
                   channels=tuple(int(c) for c in raw["channels"]),
                   heads={k: (int(v[0]), int(v[1])) for k, v in raw["heads"].items()})


def _conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """Stride-2 encoder levels, global context at the bottleneck, one decoder per head.

    The input size must be a multiple of ``2 ** len(channels)``.

    Example:
        >>> net = UNet(UNetConfig(3, (8, 16), {"out": (2, 0)}))
        >>> net(torch.rand(1, 3, 16, 16))["out"].shape  # half resolution
        torch.Size([1, 2, 8, 8])
    """

    def __init__(self, config: UNetConfig) -> None:
        super().__init__()
        self.config = config
        channels = config.channels
        self.encoder = nn.ModuleList()
        previous = config.in_channels
        for level, width in enumerate(channels):
            if level == 0:  # a single strided convolution: the cheap stem
                self.encoder.append(_conv_bn_relu(previous, width, stride=2))
            else:
                self.encoder.append(nn.Sequential(_conv_bn_relu(previous, width, stride=2),
                                                  _conv_bn_relu(width, width)))
            previous = width
        self.context = nn.Conv2d(channels[-1], channels[-1], 1)
        self.decoders = nn.ModuleDict()
        self.outputs = nn.ModuleDict()
        for name, (out_channels, finest) in config.heads.items():
            blocks = nn.ModuleList()
            previous = channels[-1]
            for level in range(len(channels) - 2, finest - 1, -1):
                blocks.append(_conv_bn_relu(previous + channels[level], channels[level]))
                previous = channels[level]
            self.decoders[name] = blocks
            self.outputs[name] = nn.Conv2d(previous, out_channels, 3, 1, 1)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        skips = []
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        # Image-level context: every pixel sees a summary of the whole image (ParseNet).
        x = x + self.context(x.mean(dim=(2, 3), keepdim=True))
        out: dict[str, Tensor] = {}
        for name, blocks in self.decoders.items():
            y = x
            assert isinstance(blocks, nn.ModuleList)
            for index, block in enumerate(blocks):
                skip = skips[len(skips) - 2 - index]
                y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
                y = block(torch.cat([y, skip], dim=1))
            out[name] = self.outputs[name](y)
        return out


def depth_net_config(channels: Sequence[int] = (16, 32, 64, 96, 128),
                     sky: bool = False) -> UNetConfig:
    """Depth + normals: sRGB and the 2 ray channels in (:func:`ray_channels`), one head of 4
    channels (log depth, normal xyz) at 1/2 res; with ``sky`` also the :data:`SKY_HEAD` (one
    logit at 1/4 res: the pixel shows no surface, sky or void)."""
    heads = {"geometry": (4, 0)}
    if sky:
        heads[SKY_HEAD] = (1, SKY_LEVEL)
    return UNetConfig(in_channels=3 + RAY_CHANNELS, channels=tuple(channels), heads=heads)


def ray_channels(K: Tensor, height: int, width: int) -> Tensor:
    """Where each pixel looks: ``((u - cx) / fx, (v - cy) / fy)``, ``(B,2,H,W)``.

    The depth net gets them as input (CoordConv, Liu et al. 2018, with camera meaning): the
    camera-frame orientation of a surface depends on where in the field of view it is seen, which
    a translation-equivariant net cannot know otherwise (and a crop would not tell it).

    Example:
        >>> ray_channels(intrinsics_from_fov(90.0, 2, 2), 2, 2)[0, 0].tolist()  # fx = 1
        [[-0.5, 0.5], [-0.5, 0.5]]
    """
    v, u = torch.meshgrid(torch.arange(height, device=K.device, dtype=K.dtype),
                          torch.arange(width, device=K.device, dtype=K.dtype), indexing="ij")
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy, skew = K[:, 0, 2, None, None], K[:, 1, 2, None, None], K[:, 0, 1, None, None]
    y = (v - cy) / fy
    return torch.stack([(u - cx - skew * y) / fx, y], dim=1)


def depth_net_input(net: UNet, image_srgb: Tensor, rays: Tensor) -> Tensor:
    """The depth net's input: normalised image, plus the ray channels if the net takes them."""
    x = normalize_input(image_srgb)
    if net.config.in_channels == 3:
        return x
    return torch.cat([x, rays.to(x.dtype).expand(x.shape[0], -1, -1, -1)], dim=1)


def intrinsic_net_config(channels: Sequence[int] = (16, 32, 64, 96)) -> UNetConfig:
    """Intrinsics: sRGB + normals in; albedo head (3, 1/2 res), shading head (4, 1/4 res)."""
    return UNetConfig(in_channels=6, channels=tuple(channels),
                      heads={"albedo": (3, 0), "shading": (4, 1)})


def unit_vectors(vectors: Tensor) -> Tensor:
    """Normalise ``(B,3,H,W)`` vectors over dim 1 (``rsqrt`` of the summed squares: several times
    faster on a CPU than ``Tensor.norm(dim=1)`` for channel-first maps).

    Example:
        >>> unit_vectors(torch.tensor([3.0, 0.0, -4.0]).view(1, 3, 1, 1)).flatten().tolist()
        [0.6000000238418579, 0.0, -0.800000011920929]
    """
    return vectors * torch.rsqrt((vectors * vectors).sum(dim=1, keepdim=True)
                                 .clamp_min(EPS * EPS))


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return a[:, 0:1] * b[:, 0:1] + a[:, 1:2] * b[:, 1:2] + a[:, 2:3] * b[:, 2:3]


def normalize_input(image_srgb: Tensor) -> Tensor:
    """Per-image standardisation ``(x - mean) / max(std, floor)`` (exposure/contrast invariance).

    Example:
        >>> x = torch.tensor([0.25, 0.5, 0.75]).view(1, 3, 1, 1)  # mean 0.5, std 0.25
        >>> normalize_input(x).flatten().tolist()
        [-1.0, 0.0, 1.0]
    """
    mean = image_srgb.mean(dim=(1, 2, 3), keepdim=True)
    std = image_srgb.std(dim=(1, 2, 3), keepdim=True).clamp_min(INPUT_STD_FLOOR)
    return (image_srgb - mean) / std


def camera_rays(K: Tensor, height: int, width: int) -> Tensor:
    """Unit camera-frame viewing rays ``K^-1 (u, v, 1)`` normalised, ``(B,3,H,W)``.

    Example:
        >>> K = intrinsics_from_fov(60.0, 3, 3)
        >>> camera_rays(K, 3, 3)[0, :, 1, 1].tolist()
        [0.0, 0.0, 1.0]
    """
    xy = ray_channels(K, height, width)
    return unit_vectors(torch.cat([xy, torch.ones_like(xy[:, :1])], dim=1))


def face_camera(normals: Tensor, rays: Tensor, min_cosine: float = FACING_COSINE) -> Tensor:
    """Unit normals with ``dot(n, ray) <= -min_cosine``: the offending ray component is removed.

    ``n' = normalize(n - (dot(n, r) + c) r)`` where ``dot(n, r) > -c``; other normals unchanged.
    Continuous in ``n``.

    Shape:
        normals ``(B,3,H,W)`` unit, rays ``(B,3,H,W)`` unit -> ``(B,3,H,W)``.

    Example:
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)  # facing away
        >>> r = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> (face_camera(n, r) * r).sum(1).item() < 0
        True
    """
    excess = (_dot(normals, rays) + min_cosine).clamp_min(0.0)
    fixed = normals - excess * rays
    # A normal exactly along the ray has nothing left: fall back to facing the camera.
    fixed = torch.where(_dot(fixed, fixed) < EPS * EPS, -rays, fixed)
    return unit_vectors(fixed)


def decode_geometry(raw: Tensor) -> tuple[Tensor, Tensor]:
    """Network geometry head ``(B,4,h,w)`` -> log depth ``(B,1,h,w)``, unit normals ``(B,3,h,w)``.

    Normals are normalised here but not yet made camera-facing (that needs the rays at the output
    size, :func:`face_camera`).

    Example:
        >>> log_depth, normals = decode_geometry(torch.randn(2, 4, 5, 5))
        >>> log_depth.shape, torch.allclose(normals.norm(dim=1), torch.ones(2, 5, 5))
        (torch.Size([2, 1, 5, 5]), True)
    """
    log_depth = raw[:, :1].clamp(*LOG_DEPTH_RANGE)
    normals = unit_vectors(raw[:, 1:4])
    return log_depth, normals


def decode_intrinsics(albedo_raw: Tensor, shading_raw: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Intrinsic heads -> albedo ``(B,3,h,w)`` in (0, 1), log shading ``(B,1,h',w')``, tint.

    The tint ``(B,3,h',w')`` has luminance 1 (Rec. 709 weights); shading = ``exp(log) * tint``.

    Example:
        >>> a, log_s, tint = decode_intrinsics(torch.zeros(1, 3, 4, 4), torch.zeros(1, 4, 2, 2))
        >>> a.mean().item(), log_s.mean().item(), round(luminance(tint).mean().item(), 6)
        (0.5, 0.0, 1.0)
    """
    albedo = torch.sigmoid(albedo_raw)
    log_shading = shading_raw[:, :1].clamp(*LOG_SHADING_RANGE)
    tint = torch.exp(TINT_LOG_RANGE * torch.tanh(shading_raw[:, 1:4]))
    tint = tint / luminance(tint).clamp_min(EPS)
    return albedo, log_shading, tint


__all__ = [
    "FACING_COSINE",
    "LOG_DEPTH_RANGE",
    "LOG_SHADING_RANGE",
    "RAY_CHANNELS",
    "UNet",
    "UNetConfig",
    "camera_rays",
    "decode_geometry",
    "decode_intrinsics",
    "depth_net_config",
    "depth_net_input",
    "face_camera",
    "intrinsic_net_config",
    "normalize_input",
    "ray_channels",
    "unit_vectors",
]
