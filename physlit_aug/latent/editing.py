"""Relighting in W+ with a trained direction bank: the latent path, beside the physics transform.

``LatentEditor(directions, generator)`` edits latents ``ws`` (or in-domain images, inverted to
W+ first) by ``ws + alpha Delta W+(L)`` with the bank's condition ``L`` drawn from the bank's
learnt prior (:func:`sample_prior_sh`, :func:`bank_prior`) and ``alpha`` drawn from
``alpha_range``; ``GeneratedRelit`` is a map-style dataset of generated scenes, each with ``K``
relit variants.

A bank conditioned on the target lighting (``condition == "lighting"``) samples its lighting
prior, what the trainer's light encoder ``g(z)`` produces over ``z ~ N(0, I)``; a bank
conditioned on the lighting change (``"change"``) samples the distribution of changes it was
trained on (``bank.condition_prior``). Both are Gaussians over 27 SH coefficients stored in the
bank's metadata (``mean`` and ``cholesky``).

A bank conditioned on the shading change (``"shading"``) follows a physics relighting of each
generated image instead, as in training: the image's scene is estimated, a new lighting drawn
from the product's prior (:func:`physics_draw`, at the severity the bank was trained with) and
rendered by a physics relighter (``relighter_factory``: the user-facing
:class:`~physlit_aug.latent.relight.LatentRelight` and ``PhysicsRelight(mode="latent")`` pass
:class:`~physlit_aug.transforms.PhysicsRelight`), and the bank reads that lighting
change and where the rendering changes the image; the generator then redraws the relighting
in its own image space.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from physlit_aug import checks
from physlit_aug.latent.directions import DirectionBank, scene_centre
from physlit_aug.latent.inversion import DEFAULT_STEPS, invert
from physlit_aug.latent.loaders import load_generator
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.lighting import SEVERITY_SCALE_VERSION, RelightParams, relit_lighting
from physlit_aug.physics.fitting import FIT_SMOOTHNESS
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.scene import SceneEstimate
from physlit_aug.physics.sh import SH_COEFFICIENTS

DEFAULT_ALPHA_RANGE = (1.0, 2.0)
"""Edit strengths drawn uniformly (the range the bundled bank was trained on)."""
DEFAULT_DIRECTIONS_PATH = Path(__file__).resolve().parent.parent / "assets" / (
    "directions.safetensors")
"""The bundled bank, trained by ``training/configs/impl2.yaml`` on the embedded generator."""

@dataclass(frozen=True)
class BankPhysics:
    """The physics targets a direction bank is trained to follow: the severity of the draws, cast
    shadows, the scene's assumed uniform ``roughness`` and ``f0`` (Cook-Torrance), draws that
    keep the image's exposure, and the smoothness of the fit of each image's own lighting. The
    direction trainer's ``physics`` section takes its defaults from these."""

    severity: int = 4
    severity_scale: int = SEVERITY_SCALE_VERSION
    shadows: bool = True
    roughness: float = 0.4
    f0: float = 0.04
    keep_exposure: bool = False
    fit_smoothness: float = FIT_SMOOTHNESS


UNRECORDED_FIT_SMOOTHNESS = 0.0
"""``fit_smoothness`` of a bank whose training config does not record one: such banks were
trained with the plain ridge fit, before the fit had its smoothness prior."""

UNRECORDED_SEVERITY_SCALE = 1
"""``severity_scale`` of a bank whose training config does not record one: such banks were
trained before the severity table had versions (version 1)."""


class RelightContextLike(Protocol):
    """What :func:`physics_draw` reads of a :class:`~physlit_aug.transforms.RelightContext`."""

    @property
    def base(self) -> Lighting: ...

    @property
    def mean_basis(self) -> Tensor: ...


class PhysicsRelighter(Protocol):
    """The physics transform a ``"shading"`` bank follows (what
    :class:`~physlit_aug.transforms.PhysicsRelight` provides)."""

    @property
    def generator(self) -> torch.Generator: ...

    def estimate_scene(self, image: Tensor) -> SceneEstimate: ...

    def prepare(self, image: Tensor, scene: SceneEstimate) -> Any: ...

    def make_params(self, scene: SceneEstimate, *, context: Any = None) -> RelightParams: ...

    def transform(self, image: Tensor, scene: SceneEstimate, params: RelightParams, *,
                  context: Any = None) -> Tensor: ...


RelighterFactory = Callable[..., PhysicsRelighter]
"""Builds the relighter of a ``"shading"`` bank: called with ``severity``, ``shadows``,
``fit_smoothness`` and ``seed`` keywords (``PhysicsRelight`` itself is one)."""


def sample_prior_sh(prior: Mapping[str, Any], count: int, generator: torch.Generator,
                    dtype: torch.dtype = torch.float32) -> Tensor:
    """Draw ``count`` SH lightings ``(count, 9, 3)`` from a bank's Gaussian lighting prior.

    Example:
        >>> prior = {"kind": "gaussian_sh", "mean": [0.0] * 27,
        ...          "cholesky": torch.eye(27).tolist()}
        >>> sample_prior_sh(prior, 2, torch.Generator().manual_seed(0)).shape
        torch.Size([2, 9, 3])
    """
    if prior.get("kind") != "gaussian_sh" or "mean" not in prior or "cholesky" not in prior:
        raise ValueError("the direction bank carries no lighting prior (train it with "
                         "method.light_encoder: true, e.g. training/configs/impl2.yaml)")
    mean = torch.tensor(prior["mean"], dtype=torch.float64)
    cholesky = torch.tensor(prior["cholesky"], dtype=torch.float64)
    features = SH_COEFFICIENTS * 3
    if mean.shape != (features,) or cholesky.shape != (features, features):
        raise ValueError(f"lighting prior must have mean ({features},) and cholesky "
                         f"({features}, {features}), got {tuple(mean.shape)} and "
                         f"{tuple(cholesky.shape)}")
    noise = torch.randn(count, features, generator=generator, dtype=torch.float64)
    return (mean + noise @ cholesky.T).view(count, SH_COEFFICIENTS, 3).to(dtype)


def bank_prior(bank: DirectionBank) -> dict[str, Any]:
    """The prior of what ``bank`` is conditioned on: its ``condition_prior`` for a ``"change"``
    bank, its ``lighting_prior`` otherwise (refused when the bank has none)."""
    if bank.condition == "change":
        if not bank.condition_prior:
            raise ValueError("the direction bank is conditioned on the lighting change but carries "
                             "no condition_prior (train it with training/train_directions.py)")
        return dict(bank.condition_prior)
    return dict(bank.lighting_prior)


def physics_draw(relighter: PhysicsRelighter, scene: SceneEstimate,
                 context: RelightContextLike,
                 keep_exposure: bool = True) -> tuple[RelightParams, Lighting, Tensor]:
    """A draw from ``relighter``'s lighting prior for images with ``scene`` (``context`` from
    ``relighter.prepare``), the new lighting it makes and the scenes' centres ``(B,3)`` (what a
    ``"change"`` or ``"shading"`` bank's condition is measured from). With ``keep_exposure``
    the draw keeps the images' exposure (stops 0): the embedded generator renders auto-exposed
    rooms, so an exposure change lies outside what any edit of it can make."""
    params = relighter.make_params(scene, context=context)
    if keep_exposure:
        params = dataclasses.replace(params, stops=torch.zeros_like(params.stops))
    lighting = relit_lighting(context.base, params, context.mean_basis)
    return params, lighting, scene_centre(scene.depth, scene.K)


def trained_physics(bank: DirectionBank) -> dict[str, Any]:
    """The physics targets ``bank`` was trained with, as a dict of :class:`BankPhysics`'s fields:
    those its training config records, :class:`BankPhysics`'s defaults for the others, and
    :data:`UNRECORDED_FIT_SMOOTHNESS` where it records no ``fit_smoothness``,
    :data:`UNRECORDED_SEVERITY_SCALE` where it records no ``severity_scale``."""
    recorded = bank.training_config.get("config", {}).get("physics", {})
    physics = dataclasses.asdict(BankPhysics(fit_smoothness=UNRECORDED_FIT_SMOOTHNESS,
                                             severity_scale=UNRECORDED_SEVERITY_SCALE))
    if isinstance(recorded, Mapping):
        physics.update({k: recorded[k] for k in physics if k in recorded})
    return physics


def load_bank(directions: str | os.PathLike[str] | DirectionBank | None,
              generator: Generator) -> DirectionBank:
    """A bank object, or the bank file at ``directions`` checked against ``generator`` (None:
    the bundled bank)."""
    if isinstance(directions, DirectionBank):
        return directions
    path = Path(directions) if directions is not None else DEFAULT_DIRECTIONS_PATH
    if directions is None and not path.exists():
        raise FileNotFoundError(f"the bundled direction bank {path} is not installed; train it "
                                "with `python -m training.train_directions --config "
                                "training/configs/impl2.yaml` and copy directions.safetensors "
                                "(+ .json) into physlit_aug/assets/")
    return DirectionBank.load(path, generator=generator)


@dataclass(frozen=True)
class LatentParams:
    """A latent relighting draw: the bank's condition ``sh`` (target SH or SH change
    ``(B,9,3)``; for a ``"shading"`` bank its ``(B, condition_features)`` numbers) and
    strengths ``alpha (B,)``."""

    sh: Tensor
    alpha: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.alpha.shape[0])


class LatentEditor(nn.Module):
    """Relight generated scenes by moving their W+ latents along a trained direction bank.

    Args:
        directions: a :class:`DirectionBank`, the path of a bank file, or None (bundled bank).
        generator: the generator the bank was trained for (None: the embedded generator); a
            bank made for another generator is refused.
        alpha_range: ``(low, high)`` of the uniformly drawn edit strength.
        seed: seeds the draws (None: nondeterministic).
        invert_steps: optimisation steps when images without latents are given.
        relighter_factory: builds the physics relighter a ``"shading"`` bank follows (see
            :data:`RelighterFactory`); needed for such banks only.

    Call ``t(ws=ws)`` with ``ws (B, num_ws, w_dim)`` or ``t(image)`` with in-domain images
    ``(B,3,H,W)`` in ``[0, 1]`` (inverted to W+ first: slow); ``params=`` replays a draw
    (``t.last_params``). Returns relit images ``(B,3,R,R)`` in ``[0, 1]``.
    """

    def __init__(self, directions: str | os.PathLike[str] | DirectionBank | None = None,
                 generator: Generator | str | os.PathLike[str] | None = None,
                 alpha_range: tuple[float, float] = DEFAULT_ALPHA_RANGE, seed: int | None = None,
                 invert_steps: int = DEFAULT_STEPS,
                 relighter_factory: RelighterFactory | None = None) -> None:
        super().__init__()
        G = generator if isinstance(generator, Generator) else load_generator(generator)
        self.G = G.eval().requires_grad_(False)
        self.bank = load_bank(directions, self.G).eval().requires_grad_(False)
        low, high = (float(a) for a in alpha_range)
        if not 0.0 <= low <= high:
            raise ValueError(f"alpha_range must be (low, high) with 0 <= low <= high, got "
                             f"{alpha_range}")
        self.alpha_range = (low, high)
        self.invert_steps = int(invert_steps)
        self._generator = torch.Generator()
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))
        self.last_params: LatentParams | None = None
        self.relighter: PhysicsRelighter | None = None
        self.physics = trained_physics(self.bank)
        if self.bank.condition == "shading":  # the physics it was trained to follow
            if relighter_factory is None:
                raise TypeError("a bank conditioned on the shading change follows a physics "
                                "relighter: give relighter_factory (e.g. PhysicsRelight) or use "
                                "physlit_aug.latent.relight.LatentRelight")
            # Seeded afresh from the caller's stream before every draw (conditions).
            self.relighter = relighter_factory(
                severity=int(self.physics["severity"]),
                severity_scale=int(self.physics["severity_scale"]),
                shadows=bool(self.physics["shadows"]),
                fit_smoothness=float(self.physics["fit_smoothness"]), seed=0)

    @torch.no_grad()
    def conditions(self, batch: int, generator: torch.Generator,
                   ws: Tensor | None = None) -> Tensor:
        """``batch`` conditions of the bank: drawn from its prior, or for a ``"shading"`` bank
        from a physics relighting of each image ``G(ws)`` (``ws`` needed, ``(batch, ...)`` or
        ``(1, ...)``: one image relit ``batch`` times, its scene estimated once; the
        relighter's stream seeded from ``generator``)."""
        if self.relighter is None:
            return sample_prior_sh(bank_prior(self.bank), batch, generator)
        if ws is None:
            raise TypeError("a bank conditioned on the shading change draws its conditions from "
                            "the images: give ws")
        if ws.shape[0] not in (1, batch):
            raise ValueError(f"ws has batch size {ws.shape[0]}; expected 1 or {batch}")
        self.relighter.generator.manual_seed(
            int(torch.randint(0, 2**62, (1,), generator=generator)))
        physics = self.physics
        image = self.synthesize(ws)
        scene = self.relighter.estimate_scene(image).with_uniform_materials(
            physics["roughness"], physics["f0"])
        if image.shape[0] != batch:  # one image, `batch` draws
            image = image.expand(batch, -1, -1, -1)
            scene = scene.select(torch.zeros(batch, dtype=torch.long, device=image.device))
        context = self.relighter.prepare(image, scene)
        params, lighting, centre = physics_draw(self.relighter, scene, context,
                                                bool(physics["keep_exposure"]))
        relit = self.relighter.transform(image, scene, params, context=context)
        return self.bank.condition_of(lighting, context.base, centre, image=image, relit=relit)

    def make_params(self, batch: int, ws: Tensor | None = None) -> LatentParams:
        """Draw the bank's conditions (:meth:`conditions`; a ``"shading"`` bank needs the
        latents ``ws``) and strengths from ``alpha_range``."""
        sh = self.conditions(batch, self._generator, ws)
        low, high = self.alpha_range
        alpha = low + (high - low) * torch.rand(batch, generator=self._generator)
        return LatentParams(sh=sh, alpha=alpha)

    def synthesize(self, ws: Tensor) -> Tensor:
        """``G(ws)`` as images in ``[0, 1]``."""
        return ((self.G.synthesis(ws, noise_mode="const") + 1.0) * 0.5).clamp(0.0, 1.0)

    @torch.no_grad()
    def forward(self, image: Tensor | None = None, ws: Tensor | None = None,
                params: LatentParams | None = None) -> Tensor:
        if ws is None:
            if image is None:
                raise TypeError("give ws (B, num_ws, w_dim) or an image to invert")
            with torch.enable_grad():
                ws = invert(image, self.G, steps=self.invert_steps)
        ws = checks.check_tensor("ws", ws)
        checks.check_floating("ws", ws)
        checks.check_shape("ws", ws, ("B", self.G.num_ws, self.G.w_dim))
        checks.check_finite("ws", ws)
        if params is None:
            params = self.make_params(ws.shape[0], ws)
        if params.batch_size != ws.shape[0]:
            raise ValueError(f"params has batch size {params.batch_size}, ws has {ws.shape[0]}")
        self.last_params = params
        device = ws.device
        edited = self.bank.to(device).apply(ws, params.sh.to(device), params.alpha.to(device))
        return self.synthesize(edited)


class GeneratedRelit(Dataset):
    """Generated scenes with ``num_variants`` latent relightings each.

    Item ``i`` draws ``z`` from seed ``seed + i`` and returns ``{"original": (3,R,R),
    "variants": (K,3,R,R), "ws": (num_ws, w_dim), "z": (z_dim,), "sh": (K,9,3), "alpha": (K,)}``,
    the same on every call and in every DataLoader worker.

    Args:
        relight: the :class:`LatentEditor` (generator + bank + prior).
        n: number of scenes.
        num_variants: K.
        seed: seed of item 0 (item ``i`` uses ``seed + i``).
    """

    def __init__(self, relight: LatentEditor, n: int, num_variants: int = 4,
                 seed: int = 0) -> None:
        if n < 1 or num_variants < 1:
            raise ValueError(f"n and num_variants must be >= 1, got {n}, {num_variants}")
        self.relight = relight
        self.n = int(n)
        self.num_variants = int(num_variants)
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.n

    @torch.no_grad()
    def __getitem__(self, index: int) -> dict[str, Tensor]:
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} scenes")
        G = self.relight.G
        gen = torch.Generator().manual_seed(self.seed + index)
        z = torch.randn(1, G.z_dim, generator=gen)
        ws = G.mapping(z)
        original = self.relight.synthesize(ws)
        sh = self.relight.conditions(self.num_variants, gen, ws)
        low, high = self.relight.alpha_range
        alpha = low + (high - low) * torch.rand(self.num_variants, generator=gen)
        variants = self.relight(ws=ws.expand(self.num_variants, -1, -1),
                                params=LatentParams(sh=sh, alpha=alpha))
        return {"original": original[0], "variants": variants, "ws": ws[0], "z": z[0],
                "sh": sh, "alpha": alpha}


__all__ = [
    "DEFAULT_ALPHA_RANGE",
    "DEFAULT_DIRECTIONS_PATH",
    "UNRECORDED_FIT_SMOOTHNESS",
    "BankPhysics",
    "GeneratedRelit",
    "LatentEditor",
    "LatentParams",
    "PhysicsRelighter",
    "RelighterFactory",
    "bank_prior",
    "load_bank",
    "physics_draw",
    "sample_prior_sh",
    "trained_physics",
]
