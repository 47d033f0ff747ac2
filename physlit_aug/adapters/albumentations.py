"""``PhysicsRelight`` as an albumentations ``ImageOnlyTransform``.

The image is an ``(H,W,3)`` numpy array, uint8 or float32 in ``[0, 1]`` (also ``(H,W)`` grey and
``(H,W,4)`` RGBA, see :mod:`physlit_aug.image_types`); the result has the same shape and dtype.
Masks, bounding boxes, keypoints and labels pass through untouched.

Randomness comes from the transform's own albumentations generator (``random_generator``, which
``A.Compose(seed=...)`` seeds): each call draws one integer seed from it, and that seed drives the
physical sampler (:func:`physlit_aug.lighting.sample_relight_params`). Two composes with the same
seed therefore give identical outputs, and torch's global RNG is never touched.

Replay: the drawn :class:`~physlit_aug.lighting.RelightParams` are stored in the transform's
params as plain lists (``relight_params``, next to ``relight_seed``; JSON-able), so
``A.ReplayCompose`` records them and ``ReplayCompose.replay(saved, image=..., depth=...)``
reproduces the relit image bit for bit (pass the same ``depth`` again: the scene is re-estimated
from the replayed image and depth, deterministically). Replayed on another image, the same light
(direction, exposure, colour, lamp position, sun) is applied to that image's scene.

Depth: register the depth map as a mask so that spatial transforms keep it aligned,
``A.Compose([...], additional_targets={"depth": "mask"})``, and pass ``depth=`` (``(H,W)`` or
``(H,W,1)``, floating point, positive; ``0`` where rotation or padding filled pixels is a hole,
see ``depth_holes``). The transform reads it through ``get_params_dependent_on_data`` and uses it
instead of its depth estimator; the depth itself comes back unchanged.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Literal

import numpy as np
import torch
from albumentations.core.transforms_interface import ImageOnlyTransform
from torch import Tensor

from physlit_aug import transforms as core
from physlit_aug.config import RelightConfig
from physlit_aug.estimators.depth import GivenDepth
from physlit_aug.image_types import to_batch
from physlit_aug.lighting import RelightParams, sample_relight_params
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import FIT_SMOOTHNESS

__all__ = ["PhysicsRelight", "params_from_dict", "robust_lighting"]

SEED_BOUND = 2**63 - 1
"""Exclusive upper bound of the integer seed drawn per call (a torch generator seed)."""

_BOOL_FIELDS = frozenset({"applied", "lamp_on", "sun_on"})


def params_from_dict(values: dict[str, Any], dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None) -> RelightParams:
    """:class:`RelightParams` from :meth:`RelightParams.as_dict` (inverse, bit exact in float32).

    Example:
        >>> from physlit_aug.lighting import identity_params
        >>> params = identity_params(2)
        >>> params_from_dict(params.as_dict()).as_dict() == params.as_dict()
        True
    """
    names = {f.name for f in fields(RelightParams)}
    required = names - {"environment"}  # present only for draws from a lighting prior
    if not required <= set(values) <= names:
        raise ValueError(f"relight_params must have the keys {sorted(required)} (and optionally "
                         f"'environment'); missing {sorted(required - set(values))}, unknown "
                         f"{sorted(set(values) - names)}")
    return RelightParams(**{
        name: torch.tensor(values[name], dtype=torch.bool if name in _BOOL_FIELDS else dtype,
                           device=device)
        for name in names if name in values})


def depth_tensor(depth: np.ndarray) -> Tensor:
    """An ``(H,W)``/``(H,W,1)`` depth array as a ``(1,1,H,W)`` tensor (shares memory if it can).

    Example:
        >>> depth_tensor(np.ones((4, 6), dtype=np.float32)).shape
        torch.Size([1, 1, 4, 6])
    """
    if not isinstance(depth, np.ndarray):
        raise TypeError(f"depth must be a numpy array, got {type(depth).__name__}")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H,W) or (H,W,1), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise TypeError(f"depth must be floating point, got {depth.dtype} (convert to float and "
                        "to scene units first, e.g. millimetres / 1000)")
    return torch.from_numpy(np.ascontiguousarray(depth))[None, None]


class PhysicsRelight(ImageOnlyTransform):
    """Physical relighting (:class:`physlit_aug.transforms.PhysicsRelight`) for albumentations.

    Args:
        severity: 1..5, how far the new light departs from the image's own
            (:mod:`physlit_aug.lighting.severity`).
        depth: depth estimator used when no ``depth`` target is given (name or object).
        intrinsics: intrinsic decomposer (name or object).
        fov_deg: horizontal field of view assumed when the camera is unknown, in [1, 179].
        shadows: cast screen-space shadows from the added lamp and sun.
        max_side: working resolution of the estimators (>= 16).
        depth_holes: what a ``depth`` pixel ``<= 0`` means: ``"fill"`` (a hole, filled from its
            neighbours and marked invalid in the scene's mask) or ``"error"``.
        p: probability of applying the transform (albumentations' convention, default 0.5).
        auto_exposure: re-expose after an added lamp or sun (see
            :class:`physlit_aug.PhysicsRelight`).
        fit_smoothness: the smoothness prior of the fit of the image's own lighting (see
            :class:`physlit_aug.PhysicsRelight`).
        compiled: shade and trace shadows with the ``torch.compile``'d stages (see
            :class:`physlit_aug.PhysicsRelight`).

    Targets:
        image (volume and images: each slice or image with the same parameters)

    Image types:
        uint8, float32 (in [0, 1])

    Serialisation: ``A.to_dict``/``A.from_dict`` (and ``A.save``/``A.load``) round-trip the
    arguments; the result is JSON-able when ``depth`` and ``intrinsics`` are names or ``None``
    (estimator objects are kept as objects). Import this module before ``A.from_dict`` so that the
    class is registered.

    Depth: a ``depth`` target registered as a mask is moved exactly by crops, flips and
    transpositions, but resampling transforms (``RandomResizedCrop``, ``Rotate``, ``Affine``...)
    resize masks with nearest interpolation, which turns smooth depth into terraces and the
    relit image into faint stripes; prefer crops from larger images for depth-carrying samples.

    Example:
        >>> import albumentations as A
        >>> from physlit_aug.estimators.retinex import RetinexDecomposer
        >>> t = PhysicsRelight(intrinsics=RetinexDecomposer(iterations=3, levels=1), p=1.0)
        >>> pipeline = A.Compose([A.HorizontalFlip(p=1.0), t], seed=0,
        ...                      additional_targets={"depth": "mask"})
        >>> image = np.full((32, 32, 3), 128, dtype=np.uint8)
        >>> out = pipeline(image=image, depth=np.full((32, 32), 2.0, dtype=np.float32))
        >>> out["image"].shape, out["image"].dtype, sorted(t.params)
        ((32, 32, 3), dtype('uint8'), ['relight_params', 'relight_seed', 'shape'])
    """

    def __init__(self, severity: int = 3, depth: Any = None, intrinsics: Any = None,
                 fov_deg: float | None = None, shadows: bool = True, max_side: int = 512,
                 depth_holes: Literal["error", "fill"] = "fill", p: float = 0.5,
                 auto_exposure: bool = True, compiled: bool = False,
                 fit_smoothness: float = FIT_SMOOTHNESS,
                 severity_scale: int = SEVERITY_SCALE_VERSION) -> None:
        # Checked by the configuration every adapter shares (physlit_aug.config), before
        # albumentations sees p: the same arguments are refused with the same messages.
        config = RelightConfig(severity=severity, severity_scale=severity_scale, p=p,
                               depth=depth, intrinsics=intrinsics,
                               fov_deg=fov_deg, shadows=shadows, max_side=max_side,
                               auto_exposure=auto_exposure, fit_smoothness=fit_smoothness,
                               compiled=compiled, depth_holes=depth_holes)
        super().__init__(p=config.p)
        self.config = config
        for name in self.get_transform_init_args_names():  # what A.to_dict serialises
            setattr(self, name, getattr(config, name))
        # The core transform estimates and applies; its own generator (seed=0) is never used:
        # draws come from this transform's random_generator (see get_params).
        self._relight = core.PhysicsRelight.from_config(config.replace(p=1.0, seed=0))
        # The scene estimated for the draw, reused by apply() when it receives the same array.
        self._scene_cache: tuple[np.ndarray, SceneEstimate] | None = None

    def get_transform_init_args_names(self) -> tuple[str, ...]:
        return ("severity", "depth", "intrinsics", "fov_deg", "shadows", "max_side",
                "depth_holes", "auto_exposure", "compiled", "fit_smoothness", "severity_scale")

    def _scene(self, image: np.ndarray, depth: np.ndarray | None) -> SceneEstimate:
        rgb, _, _ = to_batch("image", image)
        source = None if depth is None else GivenDepth(depth_tensor(depth),
                                                       holes=self.config.depth_holes)
        return self._relight.estimate_scene(rgb, source)

    def get_params(self) -> dict[str, Any]:
        """The per-call integer seed, drawn from this transform's (Compose-seeded) generator."""
        return {"relight_seed": int(self.random_generator.integers(0, SEED_BOUND))}

    def get_params_dependent_on_data(self, params: dict[str, Any],
                                     data: dict[str, Any]) -> dict[str, Any]:
        """Estimate the image's scene (with ``data["depth"]`` if given) and draw the light."""
        image = data["image"] if "image" in data else data["images"][0]
        depth = data.get("depth")
        scene = self._scene(image, depth)
        generator = torch.Generator().manual_seed(params["relight_seed"])
        drawn = sample_relight_params(scene, self.config.severity, generator, p=1.0,
                                      scale=self.config.severity_scale)
        self._scene_cache = (image, scene) if "image" in data else None
        return {"relight_params": drawn.as_dict()}

    def apply_with_params(self, params: dict[str, Any], *args: Any,
                          **kwargs: Any) -> dict[str, Any]:
        """Hand the call's ``depth`` target to :meth:`apply` (also when replaying), keeping it out
        of the recorded params (which stay plain, JSON-able values)."""
        if kwargs.get("depth") is not None:
            params = {**params, "depth": kwargs["depth"]}
        return super().apply_with_params(params, *args, **kwargs)

    def apply(self, img: np.ndarray, relight_params: dict[str, Any],
              depth: np.ndarray | None = None, **params: Any) -> np.ndarray:
        cache, self._scene_cache = self._scene_cache, None
        scene = cache[1] if cache is not None and cache[0] is img else self._scene(img, depth)
        relight = params_from_dict(relight_params, dtype=scene.depth.dtype, device=scene.device)
        return self._relight(img, params=relight, scene=scene)


def robust_lighting(severity: int = 3, physics_p: float = 0.8, p_2d: float = 0.5,
                    **relight_kwargs: Any) -> Any:
    """The lighting augmentation that held best against real lighting shifts, as one
    ``A.Compose``: :class:`PhysicsRelight` (severity 3, applied with probability 0.8) followed
    by albumentations' own lighting transforms (``Illumination``, ``RandomShadow``,
    ``PlanckianJitter``, ``RandomBrightnessContrast``, library defaults, each with ``p_2d``).

    In the value study (``docs/value_study.md``: Mitsuba 3 path traces, trained under lamps,
    tested under sun and sky, coloured light, night and a side lamp) this is the best arm on
    both tasks, on both scene sets: colour-class accuracy 0.821 / 0.826 (the 2D transforms alone
    0.660 / 0.674, no augmentation 0.394 / 0.447) and segmentation mIoU 0.431 / 0.424 (0.387 /
    0.386, 0.145 / 0.151; ``benchmarks/results/value_study_phase4_*.md``, at the severity
    scale's version 1, whose 5 is this 3). Use it
    inside a larger ``A.Compose`` like any transform; ``relight_kwargs`` go to
    :class:`PhysicsRelight` (``depth=``, ``intrinsics=``, ``shadows=``...).

    Example:
        >>> import albumentations as A
        >>> from physlit_aug.estimators.retinex import RetinexDecomposer
        >>> pipeline = A.Compose([A.HorizontalFlip(p=0.5), robust_lighting(
        ...     intrinsics=RetinexDecomposer(iterations=3, levels=1))], seed=0)
        >>> pipeline(image=np.full((32, 32, 3), 128, dtype=np.uint8))["image"].shape
        (32, 32, 3)
    """
    import albumentations as A

    if not 0.0 <= p_2d <= 1.0:
        raise ValueError(f"p_2d must be in [0, 1], got {p_2d!r}")
    return A.Compose([PhysicsRelight(severity=severity, p=physics_p, **relight_kwargs),
                      A.Illumination(p=p_2d), A.RandomShadow(p=p_2d),
                      A.PlanckianJitter(p=p_2d), A.RandomBrightnessContrast(p=p_2d)])
