"""``PhysicsRelight`` as a ``torchvision.transforms.v2`` transform, and a ``Depth`` tv_tensor.

Inside a ``v2.Compose`` the transform relights the sample's images and passes everything else
through untouched (the very same objects): ``tv_tensors.Mask``, ``BoundingBoxes``, ``KeyPoints``,
labels, strings, ... Which inputs are images follows the v2 convention: ``tv_tensors.Image`` and
PIL images; a plain tensor only when the sample holds no ``Image``/``Video``/PIL image, and then
only the first plain tensor (``tv_tensors.Video`` passes through unchanged).

Depth that belongs to the image travels as a :class:`Depth`: a subclass of ``tv_tensors.Mask``,
so every geometric v2 transform (flips, crops, ``RandomResizedCrop``, rotations, affine,
perspective, elastic, padding) moves it with the same geometry as masks and it stays aligned with
the image through the pipeline; colour transforms and ``ToDtype`` leave it alone. When a sample
holds a ``Depth``, ``PhysicsRelight`` uses it as the images' depth (instead of its depth
estimator) and returns it unchanged. Pixels that padding or rotation uncover are ``0``: holes
(``depth_holes="fill"``, see :class:`~physlit_aug.estimators.depth.GivenDepth`).

Unlike a mask (always nearest neighbour), a floating-point ``Depth`` is resampled with the
interpolation the transform uses for the image (bilinear by default for resizes, resized crops,
perspective and elastic; nearest by default for ``RandomRotation``/``RandomAffine``; bicubic is
done as bilinear, which cannot overshoot at depth edges), so each depth pixel comes from the
same place as the colour it belongs to. Nearest-neighbour enlarging would turn a smooth surface
into terraces, and normals differentiated from terraces are wrong by several degrees on average
and by tens of degrees at the steps, which shows as stripes in the relit image. The kernels
registered here (``torchvision.transforms.v2.functional.register_kernel``) resample by
normalised convolution (Knutsson & Westin 1993): depth and validity (``depth > 0``) are warped
alike (antialiased when shrinking) with ``0`` outside, and the output is their ratio where at
least half the footprint was valid, else a hole, so holes never blend into valid depth. Flips,
crops and padding move pixels without resampling, exactly as for masks; an integer ``Depth`` is
resampled exactly as a mask; the transforms' ``fill`` is not used for a ``Depth`` (uncovered
and constant-padded pixels are holes, ``0``).

Randomness is the wrapped transform's own seeded ``torch.Generator``: the adapter never touches
torch's global RNG, so the random geometric transforms around it draw exactly what they would draw
without it. A batched image ``(B,3,H,W)`` is relit per sample from one draw of ``B`` parameter
sets; ``t.last_params`` holds the draw and ``t(sample, params=t.last_params)`` replays it.

Put ``PhysicsRelight`` before ``v2.Normalize``: it expects sRGB in ``[0, 1]`` (float) or uint8.
"""

from __future__ import annotations

from typing import Any

import PIL.Image
from torch import Tensor
from torchvision import tv_tensors
from torchvision.transforms import InterpolationMode, v2
from torchvision.transforms.v2 import functional as F

from physlit_aug import transforms as core
from physlit_aug.adapters.depth_resampling import resample_depth
from physlit_aug.adapters.scene_maps import SceneMaps, maps_to_scene
from physlit_aug.config import RelightConfig
from physlit_aug.estimators.depth import GivenDepth
from physlit_aug.image_types import to_batch
from physlit_aug.lighting import RelightParams
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import FIT_SMOOTHNESS

__all__ = ["Depth", "PhysicsRelight", "depth_batch", "resample_depth"]


class Depth(tv_tensors.Mask):
    """Per-pixel z-depth of an image, ``(H,W)``, ``(1,H,W)``, ``(B,H,W)`` or ``(B,1,H,W)``.

    A ``tv_tensors.Mask`` subclass: geometric v2 transforms move it with the image (``0`` where
    padding or rotation uncovers pixels), so it stays aligned; where they resample, floating-point
    depth is interpolated like the image, hole-aware (see the module docstring). Values are
    floating point, positive, in the units of light positions (metres for RGB-D data; any
    consistent unit works, the new lights are placed relative to the depth).

    Example:
        >>> import torch
        >>> d = Depth(torch.linspace(1.0, 2.0, 6).expand(1, 4, 6))
        >>> type(v2.RandomHorizontalFlip(p=1.0)(d)).__name__, v2.Resize((2, 3))(d).shape
        ('Depth', torch.Size([1, 2, 3]))
    """


def _smooth_interpolation(interpolation: Any) -> InterpolationMode:
    """The image's interpolation, with bicubic (which overshoots at depth edges) as bilinear."""
    mode = InterpolationMode(interpolation) if isinstance(interpolation, str) else interpolation
    if mode in (InterpolationMode.NEAREST, InterpolationMode.NEAREST_EXACT):
        return mode
    return InterpolationMode.BILINEAR


def _depth_kernel(inpt: Depth, mask_kernel: Any, warp: Any, **mask_kwargs: Any) -> Depth:
    plain = inpt.as_subclass(Tensor)
    if not plain.is_floating_point():
        return tv_tensors.wrap(mask_kernel(plain, **mask_kwargs), like=inpt)
    return tv_tensors.wrap(resample_depth(plain, warp), like=inpt)


@F.register_kernel(F.resize, Depth)
def resize_depth(inpt: Depth, size: list[int] | None, interpolation: Any = "bilinear",
                 max_size: int | None = None, antialias: bool | None = True,
                 **kwargs: Any) -> Depth:
    mode = _smooth_interpolation(interpolation)
    return _depth_kernel(
        inpt, F.resize_mask, lambda x: F.resize_image(x, size, interpolation=mode,
                                                      max_size=max_size, antialias=antialias),
        size=size, max_size=max_size)


@F.register_kernel(F.resized_crop, Depth)
def resized_crop_depth(inpt: Depth, top: int, left: int, height: int, width: int,
                       size: list[int], interpolation: Any = "bilinear",
                       antialias: bool | None = True, **kwargs: Any) -> Depth:
    mode = _smooth_interpolation(interpolation)
    return _depth_kernel(
        inpt, F.resized_crop_mask,
        lambda x: F.resized_crop_image(x, top, left, height, width, size, interpolation=mode,
                                       antialias=antialias),
        top=top, left=left, height=height, width=width, size=size)


@F.register_kernel(F.affine, Depth)
def affine_depth(inpt: Depth, angle: float, translate: list[float], scale: float,
                 shear: list[float], interpolation: Any = "nearest", fill: Any = None,
                 center: list[float] | None = None, **kwargs: Any) -> Depth:
    mode = _smooth_interpolation(interpolation)
    return _depth_kernel(
        inpt, F.affine_mask,
        lambda x: F.affine_image(x, angle, translate, scale, shear, interpolation=mode,
                                 fill=None, center=center),
        angle=angle, translate=translate, scale=scale, shear=shear, fill=fill, center=center)


@F.register_kernel(F.rotate, Depth)
def rotate_depth(inpt: Depth, angle: float, interpolation: Any = "nearest", expand: bool = False,
                 center: list[float] | None = None, fill: Any = None, **kwargs: Any) -> Depth:
    mode = _smooth_interpolation(interpolation)
    return _depth_kernel(
        inpt, F.rotate_mask,
        lambda x: F.rotate_image(x, angle, interpolation=mode, expand=expand, center=center,
                                 fill=None),
        angle=angle, expand=expand, center=center, fill=fill)


@F.register_kernel(F.perspective, Depth)
def perspective_depth(inpt: Depth, startpoints: list[list[int]] | None,
                      endpoints: list[list[int]] | None, interpolation: Any = "bilinear",
                      fill: Any = None, coefficients: list[float] | None = None,
                      **kwargs: Any) -> Depth:
    mode = _smooth_interpolation(interpolation)
    return _depth_kernel(
        inpt, F.perspective_mask,
        lambda x: F.perspective_image(x, startpoints, endpoints, interpolation=mode, fill=None,
                                      coefficients=coefficients),
        startpoints=startpoints, endpoints=endpoints, fill=fill, coefficients=coefficients)


@F.register_kernel(F.pad, Depth)
def pad_depth(inpt: Depth, padding: list[int], fill: Any = None, padding_mode: str = "constant",
              **kwargs: Any) -> Depth:
    """Constant padding makes holes (``0``) whatever the transform's ``fill``."""
    out = F.pad_mask(inpt.as_subclass(Tensor), padding, fill=0, padding_mode=padding_mode)
    return tv_tensors.wrap(out, like=inpt)


@F.register_kernel(F.elastic, Depth)
def elastic_depth(inpt: Depth, displacement: Tensor, interpolation: Any = "bilinear",
                  fill: Any = None, **kwargs: Any) -> Depth:
    mode = _smooth_interpolation(interpolation)
    return _depth_kernel(
        inpt, F.elastic_mask,
        lambda x: F.elastic_image(x, displacement, interpolation=mode, fill=None),
        displacement=displacement, fill=fill)


def is_pure_tensor(inpt: Any) -> bool:
    """Whether ``inpt`` is a ``torch.Tensor`` that is no ``tv_tensor`` (v2's plain-image rule)."""
    return isinstance(inpt, Tensor) and not isinstance(inpt, tv_tensors.TVTensor)


def depth_batch(depth: Tensor) -> Tensor:
    """A :class:`Depth` (or any depth tensor) as a plain ``(B,1,H,W)`` tensor.

    ``(H,W)`` becomes ``(1,1,H,W)``, ``(D,H,W)`` becomes ``(D,1,H,W)`` (one map per image, or one
    shared map when ``D == 1``), ``(B,1,H,W)`` stays.

    Example:
        >>> import torch
        >>> depth_batch(Depth(torch.ones(4, 6))).shape, depth_batch(torch.ones(2, 4, 6)).shape
        (torch.Size([1, 1, 4, 6]), torch.Size([2, 1, 4, 6]))
    """
    plain = depth.as_subclass(Tensor)
    if not plain.is_floating_point():
        raise TypeError(f"depth must be floating point, got {plain.dtype} (convert to float and "
                        "to scene units first, e.g. millimetres / 1000)")
    if plain.ndim == 2:
        return plain[None, None]
    if plain.ndim == 3:
        return plain[:, None]
    if plain.ndim == 4 and plain.shape[1] == 1:
        return plain
    raise ValueError(f"depth must have shape (H,W), (B,H,W) or (B,1,H,W), got "
                     f"{tuple(plain.shape)}")


def _plain(inpt: Any) -> Any:
    """The image without its tv_tensor wrapper (the core transform works on plain tensors)."""
    return inpt.as_subclass(Tensor) if isinstance(inpt, Tensor) else inpt


class PhysicsRelight(v2.Transform):
    """Physical relighting as a ``torchvision.transforms.v2`` transform.

    Takes the arguments of :class:`physlit_aug.transforms.PhysicsRelight` (held as ``.relight``)
    plus ``depth_holes``. Relights ``tv_tensors.Image``, PIL images and plain image tensors
    ``(3,H,W)``/``(B,3,H,W)`` (uint8 or float in ``[0, 1]``), returning each in its own type and
    dtype; a :class:`Depth` in the sample is the images' depth. All other inputs pass untouched.

    Args:
        severity: 1..5, see :mod:`physlit_aug.lighting.severity`.
        p: probability that each image (each sample of a batch) is relit.
        seed: seed of the transform's generator (None: drawn from torch's global RNG once, here).
        depth: depth estimator used when the sample holds no :class:`Depth` (name or object).
        intrinsics: intrinsic decomposer (name or object).
        fov_deg: horizontal field of view assumed when the camera is unknown.
        shadows: cast screen-space shadows from the added lamp and sun.
        max_side: working resolution of the estimators.
        depth_holes: what a :class:`Depth` pixel ``<= 0`` means: ``"fill"`` (default: a hole,
            e.g. uncovered by rotation or padding, filled from its neighbours and marked invalid
            in the scene's ``mask``) or ``"error"``.
        auto_exposure: re-expose after an added lamp or sun (see
            :class:`physlit_aug.PhysicsRelight`).
        fit_smoothness: the smoothness prior of the fit of the image's own lighting (see
            :class:`physlit_aug.PhysicsRelight`).
        compiled: shade and trace shadows with the ``torch.compile``'d stages (see
            :class:`physlit_aug.PhysicsRelight`).

    Example:
        >>> import torch
        >>> from physlit_aug.estimators.retinex import RetinexDecomposer
        >>> t = PhysicsRelight(seed=0, intrinsics=RetinexDecomposer(iterations=3, levels=1))
        >>> pipeline = v2.Compose([v2.RandomHorizontalFlip(), t])
        >>> image = tv_tensors.Image(torch.randint(0, 256, (3, 32, 32), dtype=torch.uint8))
        >>> mask = tv_tensors.Mask(torch.zeros(32, 32, dtype=torch.uint8))
        >>> depth = Depth(torch.full((32, 32), 2.0))
        >>> out = pipeline({"image": image, "mask": mask, "depth": depth})
        >>> type(out["image"]).__name__, out["image"].dtype, t.last_params.batch_size
        ('Image', torch.uint8, 1)
    """

    _transformed_types = (tv_tensors.Image, PIL.Image.Image, is_pure_tensor, Depth, SceneMaps)

    def __init__(self, severity: int = 3, p: float = 1.0, seed: int | None = None,
                 depth: Any = None, intrinsics: Any = None, fov_deg: float | None = None,
                 shadows: bool = True, max_side: int = 512, depth_holes: str = "fill", *,
                 auto_exposure: bool = True, compiled: bool = False,
                 fit_smoothness: float = FIT_SMOOTHNESS,
                 severity_scale: int = SEVERITY_SCALE_VERSION) -> None:
        super().__init__()
        config = RelightConfig(severity=severity, severity_scale=severity_scale, p=p, seed=seed,
                               depth=depth,
                               intrinsics=intrinsics, fov_deg=fov_deg, shadows=shadows,
                               max_side=max_side, auto_exposure=auto_exposure,
                               fit_smoothness=fit_smoothness, compiled=compiled,
                               depth_holes=depth_holes)
        self.relight = core.PhysicsRelight.from_config(config)
        self.depth_holes = config.depth_holes
        self.last_params: RelightParams | None = None
        self._replay_params: RelightParams | None = None

    @property
    def severity(self) -> int:
        return self.relight.severity

    @property
    def p(self) -> float:
        return self.relight.p

    @property
    def seed(self) -> int:
        return self.relight.seed

    def extra_repr(self) -> str:
        return f"{self.relight.extra_repr()}, depth_holes={self.depth_holes!r}"

    def forward(self, *inputs: Any, params: RelightParams | None = None) -> Any:
        """Transform a sample (any nesting of lists, tuples and dicts, as every v2 transform).

        Args:
            *inputs: the sample.
            params: replay these parameters (e.g. ``t.last_params``) instead of drawing new ones.
        """
        if params is not None and not isinstance(params, RelightParams):
            raise TypeError(f"params must be RelightParams (e.g. t.last_params), got "
                            f"{type(params).__name__}")
        self._replay_params = params
        try:
            return super().forward(*inputs)
        finally:
            self._replay_params = None

    def _depth_source(self, depths: list[Depth]) -> GivenDepth | None:
        if not depths:
            return None
        if len(depths) > 1:
            raise ValueError(f"the sample holds {len(depths)} Depth tensors; PhysicsRelight "
                             "takes at most one (the images' depth)")
        return GivenDepth(depth_batch(depths[0]), holes=self.depth_holes)

    def make_params(self, flat_inputs: list[Any]) -> dict[str, Any]:
        """Estimate each image's scene (or build it from the sample's :class:`~physlit_aug.
        adapters.scene_maps.SceneMaps`) and draw the parameters (from the first image's scene)."""
        depth = self._depth_source([x for x in flat_inputs if isinstance(x, Depth)])
        maps = [x for x in flat_inputs if isinstance(x, SceneMaps)]
        if len(maps) > 1:
            raise ValueError(f"the sample holds {len(maps)} SceneMaps; PhysicsRelight takes at "
                             "most one (the images' scene)")
        scenes: dict[int, SceneEstimate] = {}
        params = self._replay_params
        for inpt in flat_inputs:
            if isinstance(inpt, (Depth, SceneMaps)):
                continue
            rgb, _, _ = to_batch("image", _plain(inpt))
            if maps:  # the scene travelled with the sample: no estimation
                scene = maps_to_scene(rgb, maps[0], self.relight.fov_deg)
            else:
                scene = self.relight.estimate_scene(rgb, depth)
            scenes[id(inpt)] = scene
            if params is None:
                params = self.relight.make_params(scene)
        self.last_params = params
        return {"relight": params, "scenes": scenes}

    def transform(self, inpt: Any, params: dict[str, Any]) -> Any:
        """Relight one image with the sample's parameters; a :class:`Depth` comes back as is."""
        if isinstance(inpt, (Depth, SceneMaps)):
            return inpt
        out = self.relight(_plain(inpt), params=params["relight"],
                           scene=params["scenes"][id(inpt)])
        if isinstance(inpt, tv_tensors.TVTensor):
            return tv_tensors.wrap(out, like=inpt)
        return out
