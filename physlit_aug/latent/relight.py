"""The latent path's user-facing transform: :class:`LatentRelight`, a
:class:`~physlit_aug.latent.editing.LatentEditor` whose ``"shading"`` banks follow the product's
physics transform (:class:`~physlit_aug.transforms.PhysicsRelight`).

Everything else of the latent path (priors, draws, :class:`GeneratedRelit`) is
:mod:`physlit_aug.latent.editing`, re-exported here.
"""

from __future__ import annotations

import os

from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.editing import (
    DEFAULT_ALPHA_RANGE,
    DEFAULT_DIRECTIONS_PATH,
    UNRECORDED_FIT_SMOOTHNESS,
    BankPhysics,
    GeneratedRelit,
    LatentEditor,
    LatentParams,
    bank_prior,
    load_bank,
    physics_draw,
    sample_prior_sh,
    trained_physics,
)
from physlit_aug.latent.inversion import DEFAULT_STEPS
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.transforms import PhysicsRelight


class LatentRelight(LatentEditor):
    """Relight generated scenes by moving their W+ latents along a trained direction bank; a
    ``"shading"`` bank follows :class:`~physlit_aug.transforms.PhysicsRelight` (see
    :class:`~physlit_aug.latent.editing.LatentEditor` for the arguments and calls).

    ``t(ws=ws)`` with ``ws (B, num_ws, w_dim)`` or ``t(image)`` with in-domain images returns
    relit images ``(B,3,R,R)`` in ``[0, 1]``; ``params=`` replays ``t.last_params``.
    """

    def __init__(self, directions: str | os.PathLike[str] | DirectionBank | None = None,
                 generator: Generator | str | os.PathLike[str] | None = None,
                 alpha_range: tuple[float, float] = DEFAULT_ALPHA_RANGE, seed: int | None = None,
                 invert_steps: int = DEFAULT_STEPS) -> None:
        super().__init__(directions, generator, alpha_range, seed=seed,
                         invert_steps=invert_steps, relighter_factory=PhysicsRelight)


__all__ = [
    "DEFAULT_ALPHA_RANGE",
    "DEFAULT_DIRECTIONS_PATH",
    "UNRECORDED_FIT_SMOOTHNESS",
    "BankPhysics",
    "GeneratedRelit",
    "LatentEditor",
    "LatentParams",
    "LatentRelight",
    "bank_prior",
    "load_bank",
    "physics_draw",
    "sample_prior_sh",
    "trained_physics",
]
