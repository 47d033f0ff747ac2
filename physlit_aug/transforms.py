"""``PhysicsRelight``: the augmentation users put in their pipelines.

One call: estimate the scene (or take the one given), fit the image's own lighting, draw new
lighting parameters at the configured severity (:mod:`physlit_aug.lighting`), re-shade by the
quotient of two renders of the lighting model, and return the image in the type it came in.
Sampling and applying are separate halves (``make_params`` / ``transform``), the draw of the last
call is kept in ``last_params``, and ``t(x, params=t.last_params)`` replays it exactly.

Speed: everything that does not depend on the draw (the fitted lighting, the mean SH basis, the
cached shading buffers, the shadow depth buffer) is a :class:`RelightContext`, built by
:meth:`PhysicsRelight.prepare`. The transform keeps the context of the last scene it was given
(``t(x, scene=s)``, ``t.transform(x, s, params)``), so a second call with the same scene object
and an equal image only draws and re-shades; images above :data:`CONTEXT_CACHE_MAX_PIXELS` are
not kept (see the memory bound in :class:`PhysicsRelight`).

Randomness: one ``torch.Generator`` per transform and process. Seeded with ``seed=`` it repeats
run after run; inside a DataLoader worker the seed is combined with the worker's own seed (which
the DataLoader derives from its base seed), so workers draw different streams that still repeat
when the DataLoader is seeded (``torch.manual_seed`` or ``DataLoader(generator=...)``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from physlit_aug.config import ConfigError, RelightConfig
from physlit_aug.estimators.api import DEFAULT_DECOMPOSER, DEFAULT_DEPTH_ESTIMATOR, estimate
from physlit_aug.estimators.base import (
    DepthEstimator,
    IntrinsicDecomposer,
    get_decomposer,
    get_depth_estimator,
)
from physlit_aug.image_types import from_batch, image_to_batch, to_batch
from physlit_aug.lighting import (
    MeterGrid,
    RelightParams,
    ShadowGeometry,
    ambient_floor,
    auto_expose,
    base_for_draw,
    lit_lights_only,
    mean_sh_basis,
    meter_grid,
    meter_luminance,
    ratio_scene,
    reference_irradiance,
    relight_visibility,
    relit_lighting,
    sample_relight_params,
    shadow_geometry,
)
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION
from physlit_aug.lighting.shadows import SHADOW_STEPS
from physlit_aug.physics.bounce import SceneBounce
from physlit_aug.physics.cached import (
    PreparedRelight,
    compiled_light_visibility,
    compiled_shade_srgb,
    prepare_relight,
    relight_prepared,
    relight_prepared_pixelwise,
)
from physlit_aug.physics.color import linear_to_srgb_clipped, srgb_to_linear
from physlit_aug.physics.compiling import is_compiling
from physlit_aug.physics.fallback import Fallback
from physlit_aug.physics.fitting import (
    FIT_SMOOTHNESS,
    fit_linear_lighting,
    row_strips,
    scene_rows,
    sh_basis_maps,
)
from physlit_aug.physics.lights import Lighting, match_lighting
from physlit_aug.physics.scene import SceneEstimate, match_scene
from physlit_aug.physics.shadows import screen_space_visibility

CONTEXT_CACHE_MAX_PIXELS = 1 << 21
"""Largest batch (``B*H*W`` pixels) whose shading buffers a :class:`RelightContext` holds (about
110 bytes per pixel; 2**21 pixels is one 1448 x 1448 image, 230 MB) and that a transform keeps
between calls. Larger batches are shaded in strips of rows of at most :data:`STRIP_PIXELS`
pixels, each prepared and shaded in turn, so their memory stays bounded."""

RELIGHT_MODEL_VERSION = 2
"""Version of the relight's image formation (2: the added lights' first bounce); bump it when
the relight of the same image, scene and draw changes, so that stored relights are redone."""

STRIP_PIXELS = 1 << 18
"""Pixels per strip when a batch above :data:`CONTEXT_CACHE_MAX_PIXELS` is shaded in strips."""

CUDA_WHOLE_BATCH_PIXELS = 1 << 25
"""On a CUDA device, batches up to this many pixels (``B*H*W``; a batch of 512 images of
256 x 256, about 3.7 GB of shading buffers) are prepared and shaded whole, in one pass per
stage: strips there would be a Python loop of small kernels. Above it, strips as on the CPU."""


def whole_batch_pixels(device: torch.device) -> int:
    """The largest batch (in pixels) shaded whole on ``device`` (see
    :data:`CONTEXT_CACHE_MAX_PIXELS`, :data:`CUDA_WHOLE_BATCH_PIXELS`)."""
    return CUDA_WHOLE_BATCH_PIXELS if device.type == "cuda" else CONTEXT_CACHE_MAX_PIXELS

MEMORY_BYTES_PER_PIXEL = 64
MEMORY_FLOOR_BYTES = 600_000_000
"""Stated bound of the memory one call with ``scene=`` holds beyond its input and scene: at most
``max(MEMORY_FLOOR_BYTES, MEMORY_BYTES_PER_PIXEL * B*H*W)`` bytes (see :class:`PhysicsRelight`;
tested on a 4096 x 4096 image)."""


@dataclass(frozen=True)
class RelightContext:
    """Draw-independent state of relighting one batch: the floored fitted lighting, the mean SH
    basis used for metering, the cached shading buffers (:class:`PreparedRelight`; None above
    :data:`CONTEXT_CACHE_MAX_PIXELS`, where strips are prepared as they are shaded), the camera
    points (where lamps are placed; None likewise), the shadow depth buffer (None without
    shadows), the grid auto-exposure meters lamps and suns on and the view's metered luminance
    under ``base``."""

    image: Tensor
    scene: SceneEstimate
    base: Lighting
    mean_basis: Tensor
    prepared: PreparedRelight | None
    points: Tensor | None = None
    shadow: ShadowGeometry | None = None
    meter: MeterGrid | None = None
    base_luminance: Tensor | None = None  # meter_luminance(base, meter): no draw changes it
    reference: Tensor | None = None  # reference_irradiance(scene): what new lights are sized by
    fallback: Fallback | None = None  # confidence and surface at work (None: trusted, all surface)
    _bounces: dict[torch.dtype, SceneBounce] = field(default_factory=dict, repr=False,
                                                     compare=False)

    def scene_bounce(self, dtype: torch.dtype) -> SceneBounce:
        """The scene's :class:`~physlit_aug.physics.bounce.SceneBounce` in ``dtype`` (its
        patches and form factors), built at the first draw that adds a light and kept for the
        next draws of this context."""
        setup = self._bounces.get(dtype)
        if setup is None:
            setup = self._bounces[dtype] = SceneBounce.of(self.scene, self.points, dtype=dtype)
        return setup


@dataclass(frozen=True)
class _CachedContext:
    """The context of the last scene a transform was given, with what it was built from."""

    scene: SceneEstimate
    base: Lighting | None
    image: Tensor  # a copy: the caller may reuse its buffer in place
    context: RelightContext

    def matches(self, image: Tensor, scene: SceneEstimate, base: Lighting | None) -> bool:
        return (self.base is base and self.image.shape == image.shape
                and self.image.dtype == image.dtype and self.image.device == image.device
                and same_scene(self.scene, scene) and torch.equal(self.image, image))


def same_scene(kept: SceneEstimate, scene: SceneEstimate) -> bool:
    """Whether ``scene`` is ``kept`` or holds equal maps (the same scene carried by another
    object: rebuilt from a cache entry or a ``SceneMaps`` each call). Comparing reads the maps
    once, far less than preparing them again (the fit, metering and bases)."""
    if scene is kept:
        return True
    ours, theirs = kept.tensors(), scene.tensors()
    return ours.keys() == theirs.keys() and all(
        a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)
        for a, b in ((ours[name], theirs[name]) for name in ours))


def shade_srgb(prepared: PreparedRelight, lighting: Lighting,
               visibility: Tensor | None = None) -> Tensor:
    """The per-pixel stage of a relight: shading from the cached buffers, clipped, in sRGB.

    Eager it uses :func:`~physlit_aug.physics.cached.relight_prepared`; under ``torch.compile``
    the pixelwise arrangement, which inductor fuses with the encoding into one loop over pixels
    (``PhysicsRelight(compiled=True)`` runs that arrangement through
    :func:`~physlit_aug.physics.cached.compiled_shade_srgb`, which keeps one graph).
    """
    if is_compiling():
        relit = relight_prepared_pixelwise(prepared, lighting, visibility)
    else:
        relit = relight_prepared(prepared, lighting, visibility)
    return linear_to_srgb_clipped(relit)


def add_bounce(context: RelightContext, out: Tensor, lighting: Lighting,
               visibility: Tensor | None) -> Tensor:
    """``out`` (sRGB, after :func:`fall_back`) with the first diffuse bounce of the draw's lamp
    and sun added (:class:`~physlit_aug.physics.bounce.Bounce`: the light they add, reflected
    once more by the visible surfaces). After the fallback, not before: the bounce is smooth by
    construction, and in the fallback's ratio of relit to input it would not be."""
    return context.scene_bounce(out.dtype).bounce(lighting, visibility).add_srgb(out)


def fall_back(context: RelightContext, out: Tensor) -> Tensor:
    """``out`` with its change kept only in its smooth part where the scene's confidence is
    low (:func:`~physlit_aug.physics.fallback.smooth_change`) and the input put back where the
    scene has no surface; as it is without either."""
    return out if context.fallback is None else context.fallback(out)


def compiled_visibility(scene: SceneEstimate, params: RelightParams,
                        geometry: ShadowGeometry | None = None) -> Tensor:
    """:func:`~physlit_aug.lighting.relight_visibility` of the lamp and the sun, ``(B,2,H,W)``,
    through the compiled trace (:func:`~physlit_aug.physics.cached.compiled_light_visibility`):
    every light traced, on or off, so shapes never depend on the draw. Where a light is on, the
    same visibility as the eager path (tested); where it is off, its value is not used."""
    geometry = shadow_geometry(scene) if geometry is None else geometry
    traced = compiled_light_visibility(geometry.points, geometry.depth, geometry.K,
                                       geometry.extent, params.lamp_position,
                                       params.sun_direction, steps=SHADOW_STEPS)
    # 1 - strength (1 - traced), before upsampling (affine blend, linear upsampling).
    strength = params.shadow_strength.view(-1, 1, 1, 1).to(traced.dtype)
    traced = traced.sub_(1.0).mul_(strength).add_(1.0)
    if geometry.scaled:
        traced = F.interpolate(traced, size=geometry.size, mode="bilinear", align_corners=False)
    return traced


def _bank_prior(directions: Any) -> dict[str, Any]:
    """The lighting prior of a direction bank (object or file), checked to be present."""
    from physlit_aug.latent.directions import DirectionBank

    bank = directions if isinstance(directions, DirectionBank) else DirectionBank.load(directions)
    if not bank.lighting_prior:
        raise ValueError("the direction bank carries no lighting prior (train it with "
                         "method.light_encoder: true, e.g. training/configs/impl2.yaml)")
    return dict(bank.lighting_prior)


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
        auto_exposure: scale each new lighting so the image's mean luminance changes by exactly
            the draw's ``stops`` (a camera metering the scene, :func:`~physlit_aug.lighting.
            auto_expose`); False: an added lamp or sun also brightens the whole image.
        severity_scale: the version of the severity table (:data:`~physlit_aug.lighting.severity.
            SEVERITY_SCALES`; default the current one): what reproduces a relight, a benchmark
            or a direction bank made at an earlier one.
        fit_smoothness: weight of the smoothness prior in the fit of each image's own lighting
            (:data:`~physlit_aug.relighting.FIT_SMOOTHNESS`, :func:`~physlit_aug.relighting.
            fit_lighting`); 0 is the plain ridge fit.
        mode: ``"physics"`` (relight any image through its estimated scene) or ``"latent"``
            (move W+ latents of a generator along a trained direction bank; see ``forward``).
        directions: a direction bank or its file (``training/train_directions.py``). In physics
            mode its lighting prior (the SH environments its light encoder learnt) proposes
            each draw's environment, metered to the image's own brightness; severity still sets
            exposure, colour temperature, lamp and sun. In latent mode it is the bank to apply
            (None: the bundled one).
        generator: latent mode: the bank's generator (None: the embedded one).
        alpha_range: latent mode: range of the edit strength.
        compiled: shade with the per-pixel stage (relight + sRGB encoding) and trace the
            shadows compiled by ``torch.compile`` (:func:`shade_srgb`,
            :func:`~physlit_aug.physics.shadows.screen_space_visibility`): faster per call once
            compiled, the same image to float rounding (sRGB within 5e-7; the shadow test is the
            eager one's, sample for sample). Needs what inductor needs (a C++
            compiler on CPU, Triton on CUDA). Each process compiles twice, on its first call
            (the shading stage and the shadow trace; seconds, less with inductor's disk cache
            warm), and never again for other image sizes, batch sizes or draws: lamp and sun
            are always shaded and traced (zero power where off) and sizes are dynamic
            (``docs/benchmarks_scale.md``); a scene with roughness and ``f0`` builds one more
            shading graph. In a ``DataLoader``, pass ``persistent_workers=True``: new workers
            each epoch would compile again.

    Images smaller than 16 pixels on a side are refused when the scene is estimated (also with
    ``depth=``; see :mod:`physlit_aug.estimators.api`); with ``scene=`` any size from 1 x 1 works.

    Speed: with ``scene=`` (a cached :class:`SceneEstimate`) the draw-independent work is done
    once per scene object and image and kept (:class:`RelightContext`, module docs); later calls
    cost a draw and one shading pass. ``clear_cache()`` drops what is kept.

    Memory bound (CPU, float32): with ``scene=`` given, one call holds at most
    ``max(0.6 GB, 64 bytes per pixel)`` on top of the input and the scene
    (:data:`MEMORY_BYTES_PER_PIXEL`; 1.07 GB for a 4096 x 4096 image, measured 0.94 GB; tested).
    Batches above :data:`CONTEXT_CACHE_MAX_PIXELS` are shaded in strips (measured: 0.3 GB at
    2048 x 2048, about 90 MB + 50 bytes per pixel), smaller ones whole (at most 0.52 GB, at
    1448 x 1448), and shadows are always traced at 128 pixels. With ``depth=`` (or nothing)
    given, estimation adds its own bound (:mod:`physlit_aug.estimators.api`); measured for one
    4096 x 4096 image with ``depth=``: 1.8 GB in all, about 115 bytes per pixel. Memory grows
    linearly with the batch.

    Example:
        >>> t = PhysicsRelight(severity=2, seed=0)
        >>> img = torch.rand(3, 32, 32)
        >>> out = t(img, depth=torch.full((1, 32, 32), 3.0))
        >>> out.shape, out.dtype, t.last_params.batch_size
        (torch.Size([3, 32, 32]), torch.float32, 1)
    """

    def __init__(self, severity: int = 3, p: float = 1.0, seed: int | None = None,
                 depth: Any = None, intrinsics: Any = None, fov_deg: float | None = None,
                 shadows: bool = True, max_side: int = 512, *, auto_exposure: bool = True,
                 fit_smoothness: float = FIT_SMOOTHNESS, mode: str = "physics",
                 directions: Any = None, generator: Any = None,
                 alpha_range: tuple[float, float] | None = None, compiled: bool = False,
                 severity_scale: int = SEVERITY_SCALE_VERSION) -> None:
        super().__init__()
        if mode not in ("physics", "latent"):
            raise ConfigError(f"mode must be 'physics' or 'latent', got {mode!r}")
        config = RelightConfig(severity=severity, severity_scale=severity_scale, p=p, seed=seed,
                               depth=depth, intrinsics=intrinsics, fov_deg=fov_deg,
                               shadows=shadows, max_side=max_side, auto_exposure=auto_exposure,
                               fit_smoothness=fit_smoothness, compiled=compiled)
        if config.seed is None:
            config = config.replace(seed=int(torch.randint(0, 2**62, (1,)).item()))
        self.severity = config.severity
        self.severity_scale = config.severity_scale
        self.p = config.p
        self.seed: int = config.seed  # type: ignore[assignment]  # drawn above when None
        self.depth = config.depth
        self.intrinsics = config.intrinsics
        self.fov_deg = config.fov_deg
        self.shadows = config.shadows
        self.max_side = config.max_side
        self.auto_exposure = config.auto_exposure
        self.fit_smoothness = config.fit_smoothness
        self.compiled = config.compiled
        self.last_params: Any = None  # RelightParams (physics) or LatentParams (latent mode)
        self._depth_estimator: DepthEstimator | None = None
        self._decomposer: IntrinsicDecomposer | None = None
        self._generator: torch.Generator | None = None
        self._generator_key: tuple[int, int | None] | None = None
        self._context_cache: _CachedContext | None = None
        self.mode = mode
        self.lighting_prior: dict[str, Any] | None = None
        self.latent: nn.Module | None = None
        if mode == "latent":
            from physlit_aug.latent.editing import DEFAULT_ALPHA_RANGE, LatentEditor

            self.latent = LatentEditor(directions, generator, alpha_range or DEFAULT_ALPHA_RANGE,
                                       seed=self.seed, relighter_factory=PhysicsRelight)
        elif directions is not None:
            self.lighting_prior = _bank_prior(directions)

    @classmethod
    def from_config(cls, config: RelightConfig, **kwargs: Any) -> PhysicsRelight:
        """The transform of a :class:`~physlit_aug.config.RelightConfig` (what the adapters
        build theirs from); ``kwargs``: the core-only arguments (``mode``, ``directions``, ...)."""
        return cls(**config.transform_kwargs(), **kwargs)

    @property
    def config(self) -> RelightConfig:
        """The settings as one validated :class:`~physlit_aug.config.RelightConfig`, read from
        the attributes (so an attribute set after construction shows here)."""
        return RelightConfig(severity=self.severity, severity_scale=self.severity_scale, p=self.p,
                             seed=self.seed, depth=self.depth,
                             intrinsics=self.intrinsics, fov_deg=self.fov_deg,
                             shadows=self.shadows, max_side=self.max_side,
                             auto_exposure=self.auto_exposure,
                             fit_smoothness=self.fit_smoothness, compiled=self.compiled)

    def extra_repr(self) -> str:
        return (f"severity={self.severity}, p={self.p}, seed={self.seed}, shadows={self.shadows}, "
                f"auto_exposure={self.auto_exposure}"
                + ("" if self.fit_smoothness == FIT_SMOOTHNESS
                   else f", fit_smoothness={self.fit_smoothness}")
                + (", compiled=True" if self.compiled else "")
                + ("" if self.severity_scale == SEVERITY_SCALE_VERSION
                   else f", severity_scale={self.severity_scale}"))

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
        # estimate() mirrors the image for estimators at the working resolution only.
        mirror = not given_depth and not getattr(self.depth_estimator, "resolution_free", False)
        return (f"depth={depth};intrinsics={self.decomposer.identity};"
                f"fov={self.fov_deg};max_side={self.max_side};mirror={mirror}")

    def estimate_scene(self, image: Tensor,
                       depth: Tensor | DepthEstimator | None = None) -> SceneEstimate:
        """Scene estimate of a float ``(B,3,H,W)`` sRGB batch with this transform's estimators.

        ``depth`` (a tensor or an estimator such as ``GivenDepth``) replaces the depth estimator
        for this call.
        """
        depth_source: Any = depth if depth is not None else self.depth_estimator
        return estimate(image, depth=depth_source, intrinsics=self.decomposer,
                        fov_deg=self.fov_deg, max_side=self.max_side)

    def make_params(self, scene: SceneEstimate, context: RelightContext | None = None,
                    generator: torch.Generator | None = None) -> RelightParams:
        """Draw parameters for a batch (the 'sample' half): the severity's physical draw and,
        with ``directions=``, an environment from the bank's lighting prior.

        Args:
            scene: the batch's scene estimate.
            context: :meth:`prepare` of the same scene, if at hand (its camera points and
                reference irradiance are then not computed again).
            generator: draw from this CPU generator instead of the transform's own (what
                :class:`~physlit_aug.datasets.RelitDataset` does for per-item streams).
        """
        generator = self.generator if generator is None else generator
        params = sample_relight_params(
            scene, self.severity, generator, self.p,
            points=None if context is None else context.points,
            reference=None if context is None else context.reference,
            scale=self.severity_scale)
        if self.lighting_prior is not None:  # environments from the direction bank's prior
            from physlit_aug.latent.editing import sample_prior_sh

            environment = sample_prior_sh(self.lighting_prior, params.batch_size, generator,
                                          dtype=scene.normals.dtype)
            params = dataclasses.replace(params, environment=environment.to(scene.normals.device))
        return params

    def __getstate__(self) -> dict[str, Any]:
        # What is kept for the last scene stays in this process (DataLoader workers and copies
        # start empty).
        state = super().__getstate__()
        return {**state, "_context_cache": None}

    def clear_cache(self) -> None:
        """Drop the context kept for the last scene (see the class docs)."""
        self._context_cache = None

    def prepare(self, image: Tensor, scene: SceneEstimate,
                base: Lighting | None = None) -> RelightContext:
        """Everything about a batch that does not depend on the draw (reuse it across draws).

        The context of the last call is kept: calling again with the same ``scene`` object, the
        same ``base`` object (or None) and an equal ``image`` returns it without recomputing.
        """
        with torch.autocast(image.device.type, enabled=False):  # see forward
            return self._prepare(image, scene, base, key=scene)

    def _prepare(self, image: Tensor, scene: SceneEstimate, base: Lighting | None,
                 key: SceneEstimate | None, checked: bool = False) -> RelightContext:
        """:meth:`prepare`, keeping the result under ``key`` (the caller's scene object, before
        any device or dtype conversion); ``key=None`` neither looks up nor keeps. ``checked``:
        the image was validated and the scene matched to it already (:meth:`forward`)."""
        cached = self._context_cache
        if key is not None and cached is not None and cached.matches(image, key, base):
            return cached.context
        # Released before the next context is built, not after (peak memory).
        self._context_cache = cached = None
        context = self._build_context(image, scene, base, checked)
        batch, _, height, width = image.shape
        if key is not None and batch * height * width <= CONTEXT_CACHE_MAX_PIXELS:
            self._context_cache = _CachedContext(scene=key, base=base, image=image.clone(),
                                                 context=context)
        return context

    def _build_context(self, image: Tensor, scene: SceneEstimate, base: Lighting | None,
                       checked: bool = False) -> RelightContext:
        batch_image = image if checked else image_to_batch("image", image)[0]
        b, _, height, width = batch_image.shape
        if not checked:
            scene = match_scene(scene, b, height, width, batch_image.device, batch_image.dtype)
        shadow = shadow_geometry(scene) if self.shadows else None
        if b * height * width > whole_batch_pixels(batch_image.device):
            # Huge batch: global terms strip by strip, shading buffers only while shading.
            if base is None:
                base = fit_linear_lighting(batch_image, scene, max_pixels=STRIP_PIXELS,
                                           srgb=True, smoothness=self.fit_smoothness)
            else:
                base = match_lighting(base, b, batch_image.device, batch_image.dtype)
            mean_basis = mean_sh_basis(scene, max_pixels=STRIP_PIXELS)
            base = ambient_floor(base, mean_basis)
            meter = meter_grid(scene, batch_image, base, srgb=True) if self.auto_exposure else None
            return RelightContext(image=batch_image, scene=scene, base=base,
                                  mean_basis=mean_basis, prepared=None, shadow=shadow,
                                  meter=meter, base_luminance=self._base_luminance(base, meter),
                                  reference=reference_irradiance(scene),
                                  fallback=Fallback.of_scene(batch_image, scene.confidence,
                                                             scene.mask))
        linear = srgb_to_linear(batch_image)
        # One SH basis serves the fit, the metering and the ratio shading.
        basis = sh_basis_maps(scene.normals)
        if base is None:
            base = fit_linear_lighting(linear, scene, basis=basis,
                                       smoothness=self.fit_smoothness)
        else:
            base = match_lighting(base, b, batch_image.device, batch_image.dtype)
        mean_basis = mean_sh_basis(scene, basis=basis)
        base = ambient_floor(base, mean_basis)
        ratio = ratio_scene(scene, base, basis=basis)
        prepared = prepare_relight(linear, ratio, basis=basis)  # the same basis, not a copy
        meter = None
        if self.auto_exposure:  # metered on the effective albedo just computed
            meter = meter_grid(scene, linear, base, effective_albedo=prepared.effective_albedo
                               .view(b, 3, height, width))
        return RelightContext(image=batch_image, scene=scene, base=base,
                              mean_basis=mean_basis, prepared=prepared,
                              points=prepared.points.view(b, 3, height, width), shadow=shadow,
                              meter=meter, base_luminance=self._base_luminance(base, meter),
                              reference=reference_irradiance(scene),
                              fallback=Fallback.of_scene(batch_image, scene.confidence,
                                                         scene.mask))

    @staticmethod
    def _base_luminance(base: Lighting, meter: MeterGrid | None) -> Tensor | None:
        return None if meter is None else meter_luminance(base, meter)

    @staticmethod
    def _relight_strips(context: RelightContext, lighting: Lighting,
                        visibility: Tensor | None) -> Tensor:
        """The relit sRGB image of a huge batch, strip by strip (see
        :data:`CONTEXT_CACHE_MAX_PIXELS`); the same per-pixel maths as the cached path."""
        image, scene = context.image, context.scene
        batch, _, height, width = image.shape
        out = torch.empty_like(image)
        for rows in row_strips(height, batch * width, STRIP_PIXELS):
            part = scene_rows(scene, rows)
            ratio = ratio_scene(part, context.base, basis=sh_basis_maps(part.normals))
            prepared = prepare_relight(srgb_to_linear(image[:, :, rows]), ratio)
            out[:, :, rows] = shade_srgb(prepared, lighting,
                                         None if visibility is None else visibility[:, :, rows])
        return out

    def transform(self, image: Tensor, scene: SceneEstimate, params: RelightParams,
                  base: Lighting | None = None,
                  context: RelightContext | None = None) -> Tensor:
        """Relight a float ``(B,3,H,W)`` sRGB batch with given parameters (the 'apply' half;
        named like torchvision v2's ``transform``, since ``nn.Module.apply`` is taken).

        ``base`` is the images' own fitted lighting (computed when not given); ``context`` (from
        :meth:`prepare` on the same image and scene) skips all draw-independent work, as does a
        repeated call with the same scene (see :meth:`prepare`).
        """
        if params.batch_size != image.shape[0]:
            raise ValueError(f"params has batch size {params.batch_size}, image has "
                             f"{image.shape[0]}")
        with torch.autocast(image.device.type, enabled=False):  # see forward
            return self._transform(image, scene, params.to(image.device), base, context)

    def _transform(self, image: Tensor, scene: SceneEstimate, params: RelightParams,
                   base: Lighting | None, context: RelightContext | None) -> Tensor:
        # The compiled path has no data-dependent branch (no host synchronisation): a batch
        # that relights nothing is shaded and then not used.
        if not self.compiled and not bool(params.applied.any()):
            return image.clone()
        if context is None:
            context = self.prepare(image, scene, base)
        if self.compiled and context.prepared is not None:
            return self._transform_compiled(image, params, context)
        # A lamp or sun that is off in the whole batch adds nothing: it is not shaded at all.
        lighting, lit = self._drawn_lighting(params, context, lit_only=True)
        visibility = None
        # Visibility multiplies only lights that are on; with none on it is skipped (exactly 1).
        if self.shadows and lit:
            visibility = relight_visibility(context.scene, params, geometry=context.shadow,
                                            lights=lit, trace=screen_space_visibility)
        if context.prepared is None:
            out = self._relight_strips(context, lighting, visibility)
        else:
            out = shade_srgb(context.prepared, lighting, visibility)
        out = fall_back(context, out)
        if lit:
            out = add_bounce(context, out, lighting, visibility)
        if bool(params.applied.all()):
            return out
        return torch.where(params.applied.view(-1, 1, 1, 1), out, image)

    def _drawn_lighting(self, params: RelightParams, context: RelightContext,
                        lit_only: bool) -> tuple[Lighting, list[int]]:
        """The draw's new lighting, auto-exposed when asked, and its lights' channels (0 lamp,
        1 sun); ``lit_only``: without the lamp or sun where no sample has it on
        (:func:`~physlit_aug.lighting.lit_lights_only`, a host synchronisation)."""
        base = base_for_draw(context.base, params, context.mean_basis)
        lighting, lit = relit_lighting(base, params, context.mean_basis), [0, 1]
        if lit_only:
            lighting, lit = lit_lights_only(lighting, params)
        if self.auto_exposure:
            meter, base_luminance = context.meter, context.base_luminance
            if meter is None:  # a context prepared while auto_exposure was off
                meter = meter_grid(context.scene, context.image, context.base, srgb=True)
                base_luminance = None
            if base is not context.base:  # the draw carries its own environment
                base_luminance = None
            lighting = auto_expose(lighting, base, params, meter, base_luminance=base_luminance)
        return lighting, lit

    def _transform_compiled(self, image: Tensor, params: RelightParams,
                            context: RelightContext) -> Tensor:
        """:meth:`transform` through the compiled stages, with shapes that do not depend on
        the draw: the lamp and the sun are always shaded (zero power where off), both are
        always traced (:func:`~physlit_aug.physics.cached.compiled_light_visibility`), and
        samples that are not relit are put back by a mask. One graph per stage serves every
        image size, batch size and draw of the process (tested with torch's counters)."""
        assert context.prepared is not None
        lighting, _ = self._drawn_lighting(params, context, lit_only=False)
        visibility: Tensor | None = None
        channels: tuple[int, ...] = ()
        if self.shadows:
            visibility = compiled_visibility(context.scene, params, context.shadow)
            channels = (0, 1)
        out = fall_back(context, compiled_shade_srgb(context.prepared, lighting, visibility,
                                                     channels))
        # Both lights are always shaded here (zero power when off: their bounce is zero too).
        out = add_bounce(context, out, lighting, visibility)
        return torch.where(params.applied.view(-1, 1, 1, 1), out, image)

    @torch.no_grad()
    def forward(self, image: Any = None, params: Any = None,
                scene: SceneEstimate | None = None,
                depth: Tensor | DepthEstimator | None = None, ws: Tensor | None = None) -> Any:
        """Relight ``image`` (tensor, PIL image or numpy array); returns the same kind.

        In ``mode="latent"`` the input is ``ws=`` (W+ latents of the bank's generator) or a float
        ``(B,3,H,W)`` in-domain image (inverted to W+ first), and the output a float
        ``(B,3,R,R)`` image at the generator's resolution; ``params`` replays
        :class:`~physlit_aug.latent.editing.LatentParams`.

        Args:
            image: ``(3,H,W)``/``(B,3,H,W)`` tensor (float in [0, 1] or uint8; 1 or 4 channels
                handled as documented in :mod:`physlit_aug.image_types`), a PIL image or an
                ``(H,W,C)`` numpy array.
            params: replay these parameters instead of drawing new ones.
            scene: the image's scene estimate, skipping estimation.
            depth: depth for this call (``(B,1,H,W)``), overriding the transform's estimator.
        """
        if self.latent is not None:
            out = self.latent(image, ws=ws, params=params)
            self.last_params = self.latent.last_params
            return out
        if ws is not None:
            raise ValueError("ws= is for mode='latent'; this transform relights by physics")
        rgb, alpha, fmt = to_batch("image", image)
        if params is not None and not isinstance(params, RelightParams):
            raise TypeError(f"params must be RelightParams (e.g. t.last_params), got "
                            f"{type(params).__name__}")
        key = scene  # what the context is kept under: the caller's scene object (or nothing)
        if scene is None:
            scene = self.estimate_scene(rgb, depth)
        scene = match_scene(scene, rgb.shape[0], rgb.shape[2], rgb.shape[3], rgb.device,
                            rgb.dtype)
        if params is not None and params.batch_size != rgb.shape[0]:
            raise ValueError(f"params has batch size {params.batch_size}, image has "
                             f"{rgb.shape[0]}")
        # The relighting maths in the input's own precision (float32 for 8-bit and half
        # inputs) also inside a caller's autocast region, which would otherwise run its
        # matrix products in bfloat16/float16; estimation above runs under it.
        with torch.autocast(rgb.device.type, enabled=False):
            context = self._prepare(rgb, scene, None, key=key, checked=True)
            if params is None:
                params = self.make_params(scene, context=context)
            self.last_params = params
            out = self.transform(rgb, scene, params, context=context)
        del rgb, context  # not needed for the conversion back (peak memory of huge images)
        return from_batch(out, alpha, fmt)
