"""``PhysicsRelight``: the augmentation users put in their pipelines.

One call: estimate the scene (or take the one given), fit the image's own lighting, draw new
lighting parameters at the configured severity (:mod:`physlit_aug.lighting`), re-shade by the
quotient of two renders of the lighting model, and return the image in the type it came in.
Sampling and applying are separate halves (``make_params`` / ``transform``), the draw of the last
call is kept in ``last_params``, and ``t(x, params=t.last_params)`` replays it exactly.

Randomness: one ``torch.Generator`` per transform and process. Seeded with ``seed=`` it repeats
run after run; inside a DataLoader worker the seed is combined with the worker's own seed (which
the DataLoader derives from its base seed), so workers draw different streams that still repeat
when the DataLoader is seeded (``torch.manual_seed`` or ``DataLoader(generator=...)``).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from physlit_aug.estimators.api import DEFAULT_DECOMPOSER, DEFAULT_DEPTH_ESTIMATOR, estimate
from physlit_aug.estimators.base import (
    DepthEstimator,
    IntrinsicDecomposer,
    get_decomposer,
    get_depth_estimator,
)
from physlit_aug.image_types import from_batch, to_batch
from physlit_aug.lighting import (
    RelightParams,
    ambient_floor,
    mean_sh_basis,
    ratio_scene,
    relight_visibility,
    relit_lighting,
    sample_relight_params,
    severity_level,
)
from physlit_aug.physics.cached import PreparedRelight, prepare_relight, relight_prepared
from physlit_aug.physics.color import linear_to_srgb, srgb_to_linear
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.relighting import fit_lighting, match_scene


@dataclass(frozen=True)
class RelightContext:
    """Draw-independent state of relighting one batch: the floored fitted lighting, the mean SH
    basis used for metering, and the cached shading buffers (:class:`PreparedRelight`)."""

    image: Tensor
    scene: SceneEstimate
    base: Lighting
    mean_basis: Tensor
    prepared: PreparedRelight


def combined_seed(seed: int, worker_seed: int | None) -> int:
    """A 63-bit seed mixing the transform's seed with a DataLoader worker's seed."""
    if worker_seed is None:
        return seed % (1 << 63)
    digest = hashlib.sha256(f"{seed}:{worker_seed}".encode()).digest()
    return int.from_bytes(digest[:8], "little") % (1 << 63)


class PhysicsRelight(nn.Module):
    """Relight images physically: same scene and materials, new plausible light.

    Args:
        severity: 1..5, how far the new light departs from the image's own (physical units, see
            :mod:`physlit_aug.lighting.severity`).
        p: probability that each image is relit (decided per sample).
        seed: seed of the transform's generator (None: drawn from torch's global RNG once).
        depth: depth source for scene estimation (name such as ``"bundled"``, ``"midas:/dir"``,
            ``"hf:/dir"``, or an estimator object); see :func:`physlit_aug.estimators.api.estimate`.
        intrinsics: intrinsic decomposer (name or object).
        fov_deg: horizontal field of view assumed when the camera is unknown.
        shadows: cast screen-space shadows from the added lamp and sun.
        max_side: working resolution of the estimators.

    Example:
        >>> t = PhysicsRelight(severity=2, seed=0)
        >>> img = torch.rand(3, 32, 32)
        >>> out = t(img, depth=torch.full((1, 32, 32), 3.0))
        >>> out.shape, out.dtype, t.last_params.batch_size
        (torch.Size([3, 32, 32]), torch.float32, 1)
    """

    def __init__(self, severity: int = 3, p: float = 1.0, seed: int | None = None,
                 depth: Any = None, intrinsics: Any = None, fov_deg: float | None = None,
                 shadows: bool = True, max_side: int = 512) -> None:
        super().__init__()
        severity_level(severity)
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be a number in [0, 1], got {p!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        if fov_deg is not None and not 1.0 <= float(fov_deg) <= 179.0:
            raise ValueError(f"fov_deg must be in [1, 179] degrees, got {fov_deg}")
        self.severity = severity
        self.p = float(p)
        self.seed = int(torch.randint(0, 2**62, (1,)).item()) if seed is None else seed
        self.depth = depth
        self.intrinsics = intrinsics
        self.fov_deg = fov_deg
        self.shadows = shadows
        self.max_side = max_side
        self.last_params: RelightParams | None = None
        self._depth_estimator: DepthEstimator | None = None
        self._decomposer: IntrinsicDecomposer | None = None
        self._generator: torch.Generator | None = None
        self._generator_key: tuple[int, int | None] | None = None

    def extra_repr(self) -> str:
        return f"severity={self.severity}, p={self.p}, seed={self.seed}, shadows={self.shadows}"

    @property
    def generator(self) -> torch.Generator:
        """This process's generator (re-seeded in each DataLoader worker, see module docs)."""
        info = torch.utils.data.get_worker_info()
        key = (os.getpid(), None if info is None else int(info.seed))
        if self._generator is None or self._generator_key != key:
            self._generator = torch.Generator().manual_seed(
                combined_seed(self.seed, None if info is None else int(info.seed)))
            self._generator_key = key
        return self._generator

    @property
    def depth_estimator(self) -> DepthEstimator:
        """The depth estimator, resolved once (weights load on first use)."""
        if self._depth_estimator is None:
            self._depth_estimator = get_depth_estimator(
                self.depth if self.depth is not None else DEFAULT_DEPTH_ESTIMATOR)
        return self._depth_estimator

    @property
    def decomposer(self) -> IntrinsicDecomposer:
        """The intrinsic decomposer, resolved once."""
        if self._decomposer is None:
            self._decomposer = get_decomposer(
                self.intrinsics if self.intrinsics is not None else DEFAULT_DECOMPOSER)
        return self._decomposer

    def estimator_identity(self, given_depth: bool = False) -> str:
        """Identity of everything scene estimation depends on (a cache key component)."""
        depth = "given" if given_depth else self.depth_estimator.identity
        return (f"depth={depth};intrinsics={self.decomposer.identity};"
                f"fov={self.fov_deg};max_side={self.max_side}")

    def estimate_scene(self, image: Tensor,
                       depth: Tensor | DepthEstimator | None = None) -> SceneEstimate:
        """Scene estimate of a float ``(B,3,H,W)`` sRGB batch with this transform's estimators.

        ``depth`` (a tensor or an estimator such as ``GivenDepth``) replaces the depth estimator
        for this call.
        """
        depth_source: Any = depth if depth is not None else self.depth_estimator
        return estimate(image, depth=depth_source, intrinsics=self.decomposer,
                        fov_deg=self.fov_deg, max_side=self.max_side)

    def make_params(self, scene: SceneEstimate) -> RelightParams:
        """Draw parameters for a batch (the 'sample' half)."""
        return sample_relight_params(scene, self.severity, self.generator, self.p)

    def prepare(self, image: Tensor, scene: SceneEstimate,
                base: Lighting | None = None) -> RelightContext:
        """Everything about a batch that does not depend on the draw (reuse it across draws)."""
        if base is None:
            base = fit_lighting(image, scene)
        mean_basis = mean_sh_basis(scene)
        base = ambient_floor(base, mean_basis)
        prepared = prepare_relight(srgb_to_linear(image), ratio_scene(scene, base))
        return RelightContext(image=image, scene=scene, base=base, mean_basis=mean_basis,
                              prepared=prepared)

    def transform(self, image: Tensor, scene: SceneEstimate, params: RelightParams,
                  base: Lighting | None = None,
                  context: RelightContext | None = None) -> Tensor:
        """Relight a float ``(B,3,H,W)`` sRGB batch with given parameters (the 'apply' half;
        named like torchvision v2's ``transform``, since ``nn.Module.apply`` is taken).

        ``base`` is the images' own fitted lighting (computed when not given); ``context`` (from
        :meth:`prepare` on the same image and scene) skips all draw-independent work.
        """
        if params.batch_size != image.shape[0]:
            raise ValueError(f"params has batch size {params.batch_size}, image has "
                             f"{image.shape[0]}")
        params = params.to(image.device)
        if context is None:
            context = self.prepare(image, scene, base)
        lighting = relit_lighting(context.base, params, context.mean_basis)
        visibility = relight_visibility(scene, params) if self.shadows else None
        relit = relight_prepared(context.prepared, lighting, visibility)
        out = linear_to_srgb(relit.clamp(0.0, 1.0))
        applied = params.applied.view(-1, 1, 1, 1)
        return torch.where(applied, out, image)

    @torch.no_grad()
    def forward(self, image: Any, params: RelightParams | None = None,
                scene: SceneEstimate | None = None,
                depth: Tensor | DepthEstimator | None = None) -> Any:
        """Relight ``image`` (tensor, PIL image or numpy array); returns the same kind.

        Args:
            image: ``(3,H,W)``/``(B,3,H,W)`` tensor (float in [0, 1] or uint8; 1 or 4 channels
                handled as documented in :mod:`physlit_aug.image_types`), a PIL image or an
                ``(H,W,C)`` numpy array.
            params: replay these parameters instead of drawing new ones.
            scene: the image's scene estimate, skipping estimation.
            depth: depth for this call (``(B,1,H,W)``), overriding the transform's estimator.
        """
        rgb, alpha, fmt = to_batch("image", image)
        if scene is None:
            scene = self.estimate_scene(rgb, depth)
        else:
            scene = match_scene(scene, rgb.shape[0], rgb.shape[2], rgb.shape[3], rgb.device,
                                rgb.dtype)
        if params is None:
            params = self.make_params(scene)
        elif not isinstance(params, RelightParams):
            raise TypeError(f"params must be RelightParams (e.g. t.last_params), got "
                            f"{type(params).__name__}")
        self.last_params = params
        out = self.transform(rgb, scene, params)
        return from_batch(out, alpha, fmt)
