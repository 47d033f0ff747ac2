"""``SceneEstimate``: what the renderer needs to know about one image, as batch tensors.

All maps are channel-first, in the OpenCV camera frame, linear RGB where they are colours:

=============  ============  ===============================================================
field          shape         meaning
=============  ============  ===============================================================
depth          (B,1,H,W)     z-depth (> 0), in the units of light positions
normals        (B,3,H,W)     unit normals oriented toward the camera
albedo         (B,3,H,W)     diffuse reflectance in [0, 1]
shading        (B,1|3,H,W)   diffuse shading ``E / pi`` explaining the image (``I = A * S``)
K              (B,3,3)       pinhole intrinsics (pixel centres at integer coordinates)
residual       (B,3,H,W)     optional: what ``A * S + specular`` does not explain
specular       (B,3,H,W)     optional: specular radiance present in the image
roughness      (B,1,H,W)     optional: perceptual roughness in [0, 1] (GGX ``alpha = r^2``)
f0             (B,3,H,W)     optional: Fresnel reflectance at normal incidence in [0, 1]
mask           (B,1,H,W)     optional: bool, pixels with a surface (False: sky, void, holes;
                             relights keep those pixels as they are)
confidence     (B,1,H,W)     optional: trust in the estimate per pixel, in [0, 1]; a relight
                             keeps only the smooth part of its change where it is low
                             (:mod:`physlit_aug.physics.fallback`)
=============  ============  ===============================================================

A scene without ``roughness`` and ``f0`` renders diffuse only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from physlit_aug import checks
from physlit_aug.physics.vectors import normalize

_OPTIONAL_CHANNELS = {"residual": 3, "specular": 3, "roughness": 1, "f0": 3, "mask": 1,
                      "confidence": 1}


@dataclass(frozen=True)
class SceneEstimate:
    """Geometry and materials of a batch of images; see the module docstring for the fields.

    Example:
        >>> B, H, W = 1, 4, 5
        >>> normals = torch.zeros(B, 3, H, W); normals[:, 2] = -1
        >>> scene = SceneEstimate(depth=torch.ones(B, 1, H, W), normals=normals,
        ...                       albedo=torch.full((B, 3, H, W), 0.5),
        ...                       shading=torch.ones(B, 1, H, W), K=torch.eye(3)[None])
        >>> scene.batch_size, scene.size, scene.has_materials
        (1, (4, 5), False)
    """

    depth: Tensor
    normals: Tensor
    albedo: Tensor
    shading: Tensor
    K: Tensor
    residual: Tensor | None = None
    specular: Tensor | None = None
    roughness: Tensor | None = None
    f0: Tensor | None = None
    mask: Tensor | None = None
    confidence: Tensor | None = None

    def __post_init__(self) -> None:
        for name in ("depth", "normals", "albedo", "shading", "K"):
            value = checks.check_tensor(f"SceneEstimate.{name}", getattr(self, name))
            checks.check_floating(f"SceneEstimate.{name}", value)
            low = 0.0 if name in ("depth", "shading") else -math.inf
            checks.check_finite_in_range(f"SceneEstimate.{name}", value, low)
        checks.check_shape("SceneEstimate.depth", self.depth, ("B", 1, "H", "W"))
        batch, _, height, width = self.depth.shape
        checks.check_shape("SceneEstimate.normals", self.normals, (batch, 3, height, width))
        checks.check_shape("SceneEstimate.albedo", self.albedo, (batch, 3, height, width))
        checks.check_shape("SceneEstimate.shading", self.shading, (batch, None, height, width))
        checks.check_channels("SceneEstimate.shading", self.shading, (1, 3))
        checks.check_shape("SceneEstimate.K", self.K, (batch, 3, 3))
        valid = None if self.mask is None else self.mask[:, 0]
        checks.check_unit_vectors("SceneEstimate.normals", self.normals, dim=1, mask=valid)
        for name, channels in _OPTIONAL_CHANNELS.items():
            value = getattr(self, name)
            if value is None:
                continue
            checks.check_tensor(f"SceneEstimate.{name}", value)
            checks.check_shape(f"SceneEstimate.{name}", value, (batch, channels, height, width))
            if name == "mask":
                if value.dtype != torch.bool:
                    raise TypeError(f"SceneEstimate.mask must be bool, got {value.dtype}")
                continue
            checks.check_floating(f"SceneEstimate.{name}", value)
            if name in ("roughness", "f0", "confidence"):
                checks.check_finite_in_range(f"SceneEstimate.{name}", value, 0.0, 1.0)
            else:
                checks.check_finite_in_range(f"SceneEstimate.{name}", value)
        if (self.roughness is None) != (self.f0 is None):
            raise ValueError("SceneEstimate.roughness and SceneEstimate.f0 must be given together")

    @property
    def batch_size(self) -> int:
        return int(self.depth.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.depth.shape[2]), int(self.depth.shape[3])

    @property
    def has_materials(self) -> bool:
        """Whether roughness and F0 maps are present (specular rendering possible)."""
        return self.roughness is not None

    @property
    def device(self) -> torch.device:
        return self.depth.device

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> SceneEstimate:
        """Move every tensor; ``dtype`` applies to float tensors (``torch.float16`` halves a cache).

        Normals are re-normalised after a precision change so the result still validates.
        """
        moved: dict[str, Tensor | None] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                moved[f.name] = None
            elif value.is_floating_point():
                moved[f.name] = value.to(device=device, dtype=dtype)
            else:
                moved[f.name] = value.to(device=device)
        normals = moved["normals"]
        assert normals is not None
        if dtype is not None:
            moved["normals"] = normalize(normals.float()).to(dtype)
        return SceneEstimate(**moved)  # type: ignore[arg-type]

    def select(self, index: int | slice | Tensor) -> SceneEstimate:
        """Rows of the batch, keeping batch dims (``scene.select(0)`` has batch size 1)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        picked: dict[str, Tensor | None] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            picked[f.name] = None if value is None else value[index]
        return SceneEstimate(**picked)  # type: ignore[arg-type]

    def with_uniform_materials(self, roughness: float, f0: float) -> SceneEstimate:
        """This scene with one roughness and one F0 everywhere (an assumed material, e.g. for
        physics targets when none is estimated)."""
        return replace(self, roughness=torch.full_like(self.depth, roughness),
                       f0=torch.full_like(self.albedo, f0))

    def tensors(self) -> dict[str, Tensor]:
        """The non-empty fields as a name -> tensor dict (for saving with safetensors)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if getattr(self, f.name) is not None}


def match_scene(scene: object, batch: int, height: int, width: int, device: torch.device,
                dtype: torch.dtype) -> SceneEstimate:
    """Check ``scene`` against an image batch ``(batch, 3, height, width)`` and move it to the
    image's device and dtype (a copy only where needed)."""
    if not isinstance(scene, SceneEstimate):
        raise TypeError(f"scene must be a physlit_aug.SceneEstimate, got {type(scene).__name__}")
    if scene.batch_size != batch:
        raise ValueError(f"scene has batch size {scene.batch_size}, image has {batch}")
    if scene.size != (height, width):
        raise ValueError(f"scene has size {scene.size}, image has {(height, width)}")
    if scene.device != device or scene.depth.dtype != dtype:
        scene = scene.to(device=device, dtype=dtype)
    return scene
