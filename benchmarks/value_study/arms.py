"""The study's arms (lighting augmentations) and its two small models.

An arm gives, per training step, float images in [0, 1] for a batch of training items; all arms
also flip horizontally (image and mask together, in the training loop).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from benchmarks.value_study.scenes import TEST_FAMILIES, TRAIN_FAMILY

ARMS = ("none", "physics", "physics_true_scene", "albumentations", "colorjitter",
        "physics+albumentations", "upper_bound")
PHYSICS_P = 0.8
"""Probability that a step sees a cached relit variant instead of the original image."""
COLOR_JITTER = 0.4
"""Brightness, contrast and saturation strength of the ColorJitter arm (no hue jitter: the
global task's label is the object's hue)."""

Augment = Callable[[Tensor, torch.Generator], Tensor]
"""``(item indices (B,), generator) -> float batch (B,3,H,W) in [0, 1]``."""


def albumentations_pipeline(seed: int) -> Any:
    """The peer library's lighting transforms, library defaults, each with p = 0.5."""
    import albumentations as A

    return A.Compose([A.Illumination(p=0.5), A.RandomShadow(p=0.5), A.PlanckianJitter(p=0.5),
                      A.RandomBrightnessContrast(p=0.5)], seed=seed)


def _albumentations(images: Tensor, pipeline: Any) -> Tensor:
    arrays = images.permute(0, 2, 3, 1).numpy()
    out = np.stack([pipeline(image=np.ascontiguousarray(a))["image"] for a in arrays])
    return torch.from_numpy(out).permute(0, 3, 1, 2)


def training_pool(arm: str, images: dict[str, Tensor]) -> list[Tensor]:
    """The image sets an arm draws its training images from: the training family only, except
    for the upper bound, which sees the training scenes under every family (test ones too)."""
    if arm == "upper_bound":
        return [images[TRAIN_FAMILY], *(images[f] for f in TEST_FAMILIES)]
    return [images[TRAIN_FAMILY]]


def make_augment(arm: str, images: dict[str, Tensor], variants: dict[str, Tensor],
                 seed: int) -> Augment:
    """The arm's batch function over the training items."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {ARMS}, got {arm!r}")
    pool = training_pool(arm, images)
    base = pool[0]

    def physics(indices: Tensor, generator: torch.Generator, name: str) -> Tensor:
        cached = variants[name]
        pick = torch.randint(0, cached.shape[1], (len(indices),), generator=generator)
        use = torch.rand(len(indices), generator=generator) < PHYSICS_P
        return torch.where(use[:, None, None, None], cached[indices, pick], base[indices])

    if arm == "none":
        return lambda indices, generator: base[indices].float() / 255.0
    if arm in ("physics", "physics_true_scene"):
        return lambda indices, generator: physics(indices, generator, arm).float() / 255.0
    if arm == "upper_bound":
        stacked = torch.stack(pool, dim=1)  # (N,F,3,H,W)

        def upper(indices: Tensor, generator: torch.Generator) -> Tensor:
            family = torch.randint(0, stacked.shape[1], (len(indices),), generator=generator)
            return stacked[indices, family].float() / 255.0
        return upper
    if arm == "colorjitter":
        from torchvision.transforms import v2

        jitter = v2.ColorJitter(brightness=COLOR_JITTER, contrast=COLOR_JITTER,
                                saturation=COLOR_JITTER)
        return lambda indices, generator: torch.stack(
            [jitter(image) for image in base[indices].float() / 255.0])
    pipeline = albumentations_pipeline(seed)
    if arm == "albumentations":
        return lambda indices, generator: _albumentations(base[indices], pipeline).float() / 255.0
    return lambda indices, generator: _albumentations(
        physics(indices, generator, "physics"), pipeline).float() / 255.0


ARCHITECTURES = ("small", "wide")
"""The study's model families: ``small`` (:func:`small_classifier`, :class:`TinyUNet` with
BatchNorm) and ``wide`` (:func:`max_pool_classifier`, the wider :class:`TinyUNet` with
GroupNorm): models of different architectures for the benchmarks' rank correlation."""


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


INPUT_POOL = 2
"""Both models average-pool their 64-px input by this factor first: the arms act on the
rendered 64-px images, the networks see 32 px (four times cheaper on the study's 2 shared
cores; the 2x2 average also halves the path tracer's noise)."""


def small_classifier(classes: int) -> nn.Module:
    """Average pooling (:data:`INPUT_POOL`), four 3x3 conv layers (16-32-64-64, strides
    1-2-2-2), global pooling, a linear layer."""
    return nn.Sequential(nn.AvgPool2d(INPUT_POOL), _block(3, 16), _block(16, 32, 2),
                         _block(32, 64, 2), _block(64, 64, 2), nn.AdaptiveAvgPool2d(1),
                         nn.Flatten(), nn.Linear(64, classes))


def _group_block(cin: int, cout: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False),
                         nn.GroupNorm(4, cout), nn.GELU())


def max_pool_classifier(classes: int) -> nn.Module:
    """The second architecture (:data:`ARCHITECTURES`): average pooling
    (:data:`INPUT_POOL`), a 5x5 stem and two 3x3 layers (24-48-96) with GroupNorm and GELU,
    max pooling between them and over the whole image, a linear layer. GroupNorm normalises
    each image by its own statistics (BatchNorm by the training batches'), a different
    relation to an image's brightness."""
    return nn.Sequential(nn.AvgPool2d(INPUT_POOL), _group_block(3, 24, kernel=5), nn.MaxPool2d(2),
                         _group_block(24, 48), nn.MaxPool2d(2), _group_block(48, 96),
                         nn.AdaptiveMaxPool2d(1), nn.Flatten(), nn.Linear(96, classes))


class TinyUNet(nn.Module):
    """A three-level U-Net (8-16-32 channels; ``wide``: 12-24-48 with GroupNorm and GELU, the
    second architecture) on the input average-pooled by :data:`INPUT_POOL`, its per-pixel class
    logits upsampled (bilinear) to the input's size."""

    def __init__(self, classes: int, wide: bool = False) -> None:
        super().__init__()
        block = _group_block if wide else _block
        c1, c2, c3 = (12, 24, 48) if wide else (8, 16, 32)
        self.pool = nn.AvgPool2d(INPUT_POOL)
        self.enc1, self.enc2 = block(3, c1), block(c1, c2, 2)
        self.enc3 = nn.Sequential(block(c2, c3, 2), block(c3, c3))
        self.up2, self.dec2 = nn.Upsample(scale_factor=2), block(c3 + c2, c2)
        self.up1, self.dec1 = nn.Upsample(scale_factor=2), block(c2 + c1, c1)
        self.head = nn.Conv2d(c1, classes, 1)

    def forward(self, x: Tensor) -> Tensor:
        e1 = self.enc1(self.pool(x))
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat([self.up2(e3), e2], dim=1))
        d1 = self.dec1(torch.cat([self.up1(d2), e1], dim=1))
        return nn.functional.interpolate(self.head(d1), size=x.shape[-2:], mode="bilinear",
                                         align_corners=False)
