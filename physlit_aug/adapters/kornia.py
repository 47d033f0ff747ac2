"""``PhysicsRelight`` as a kornia augmentation, for batches augmented on the device after
collation.

:class:`PhysicsRelight` is a ``kornia.augmentation.IntensityAugmentationBase2D`` (an
``AugmentationBase2D`` that moves no pixel): inside ``kornia.augmentation.AugmentationSequential``
masks, boxes, keypoints and class labels pass through untouched, and ``p``, ``p_batch``,
``same_on_batch`` and ``keepdim`` mean what they mean for every kornia augmentation.

Parameters follow kornia's split: :meth:`PhysicsRelight.generate_parameters` draws, per sample,
the uniform numbers of one relighting draw (``relight_uniforms``, ``(B, DRAWS)``, on the CPU from
torch's global generator, as kornia's own augmentations draw; ``same_on_batch`` repeats the first
row), and :meth:`PhysicsRelight.apply_transform` estimates each image's scene and turns the
numbers into lights for that scene (:func:`~physlit_aug.lighting.sample_relight_params` with
``uniforms=``). The parameters are replayable: ``aug(x, params=aug._params)`` (or
``AugmentationSequential``'s ``params=``) relights the same images the same way, and applied to
other images puts the same draw (direction, exposure, colour, lamp placement) into their scenes.
Sample ``i`` of a batch gets what a one-image call with the same numbers gives (tested).

kornia is imported when this module is (``import physlit_aug`` does not import it).

Input: float ``(B,3,H,W)`` (or ``(3,H,W)``) sRGB in ``[0, 1]`` on any device; the output has the
input's dtype and device. Scenes are estimated with the transform's estimators on every call (a
kornia augmentation sees only the batch); the estimation runs batched on the input's device.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from kornia.augmentation import IntensityAugmentationBase2D
from torch import Tensor

from physlit_aug import transforms as core
from physlit_aug.config import RelightConfig
from physlit_aug.image_types import to_batch
from physlit_aug.lighting.parameters import RelightParams
from physlit_aug.lighting.sampling import DRAWS, sample_relight_params
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION
from physlit_aug.physics.fitting import FIT_SMOOTHNESS

__all__ = ["PhysicsRelight"]


class PhysicsRelight(IntensityAugmentationBase2D):
    """Physical relighting (:class:`physlit_aug.transforms.PhysicsRelight`) as a kornia
    augmentation.

    Args:
        severity: 1..5, how far the new light departs from the image's own.
        p: probability that each sample is relit (kornia's gate, default 0.5 as in kornia).
        depth: depth estimator (name or object; None: the bundled default).
        intrinsics: intrinsic decomposer (name or object).
        fov_deg: horizontal field of view assumed for the camera, in [1, 179].
        shadows: cast screen-space shadows from the added lamp and sun.
        max_side: working resolution of the estimators (>= 16).
        auto_exposure, fit_smoothness, compiled: as for :class:`physlit_aug.PhysicsRelight`.
        p_batch, same_on_batch, keepdim: kornia's.

    The arguments are validated by :class:`~physlit_aug.config.RelightConfig`, as in the core
    transform and the other adapters.

    Example:
        >>> import kornia.augmentation as K
        >>> from physlit_aug.estimators.retinex import RetinexDecomposer
        >>> aug = PhysicsRelight(severity=3, p=1.0,
        ...                      intrinsics=RetinexDecomposer(iterations=3, levels=1))
        >>> pipeline = K.AugmentationSequential(aug, data_keys=["input", "mask"])
        >>> images, masks = torch.rand(2, 3, 32, 32), torch.zeros(2, 1, 32, 32)
        >>> out, out_masks = pipeline(images, masks)
        >>> out.shape, bool(torch.equal(out_masks, masks)), aug._params["relight_uniforms"].shape
        (torch.Size([2, 3, 32, 32]), True, torch.Size([2, 22]))
    """

    def __init__(self, severity: int = 3, p: float = 0.5, depth: Any = None,
                 intrinsics: Any = None, fov_deg: float | None = None, shadows: bool = True,
                 max_side: int = 512, *, auto_exposure: bool = True,
                 fit_smoothness: float = FIT_SMOOTHNESS, compiled: bool = False,
                 p_batch: float = 1.0, same_on_batch: bool = False,
                 keepdim: bool = False, severity_scale: int = SEVERITY_SCALE_VERSION) -> None:
        config = RelightConfig(severity=severity, severity_scale=severity_scale, p=p,
                               depth=depth, intrinsics=intrinsics,
                               fov_deg=fov_deg, shadows=shadows, max_side=max_side,
                               auto_exposure=auto_exposure, fit_smoothness=fit_smoothness,
                               compiled=compiled)
        super().__init__(p=config.p, p_batch=p_batch, same_on_batch=same_on_batch,
                         keepdim=keepdim)
        self.config = config
        # Estimates and relights; its own generator is never used (the draws come from
        # generate_parameters), and kornia's gate decides which samples are relit.
        self.relight = core.PhysicsRelight.from_config(config.replace(p=1.0, seed=0))
        self.flags = {"severity": config.severity, "severity_scale": config.severity_scale}
        self.last_params: RelightParams | None = None  # the lights of the last call

    def __repr__(self) -> str:
        return f"{type(self).__name__}(severity={self.config.severity}, {super().__repr__()})"

    def generate_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        """Per sample, the ``DRAWS`` uniform numbers of one relighting draw (CPU, float32, from
        torch's global generator); with ``same_on_batch`` every sample gets the first row."""
        batch = batch_shape[0]
        rows = 1 if self.same_on_batch else batch
        uniforms = torch.rand(rows, DRAWS, dtype=torch.float32)
        return {"relight_uniforms": uniforms.expand(batch, DRAWS).contiguous()}

    def apply_transform(self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any],
                        transform: Tensor | None = None) -> Tensor:
        """Estimate the batch's scenes, turn the drawn numbers into lights for them and relight
        (samples kornia's gate skipped are not shaded; kornia keeps their input)."""
        rgb, _, _ = to_batch("image", input)
        scene = self.relight.estimate_scene(rgb)
        relight = sample_relight_params(scene, flags["severity"], None, p=1.0,
                                        uniforms=params["relight_uniforms"],
                                        scale=flags["severity_scale"])
        if "batch_prob" in params and not (self.p == 1.0 and self.p_batch == 1.0):
            applied = params["batch_prob"].to(relight.applied.device) > 0.5
            relight = dataclasses.replace(relight, applied=applied)
        self.last_params = relight
        out = self.relight(input, params=relight, scene=scene)
        self.relight.clear_cache()  # a kornia call never sees the same batch twice
        return out
