"""Evaluate direction banks on held-out latents: fidelity to physics targets, material stability,
edit strength, diversity, distinction and (embedded generator) the physics residual.

    python -m training.eval_directions BANK.safetensors [BANK ...] [--seeds 200] [--first 0]
        [--alpha A] [--generator PATH] [--out DIR] [--severity 4]

For each held-out latent (seeds ``SEED_START + first..``, never drawn in training; ``--first``
picks a further set, to score a choice made on the default one) the image ``I = G(w+)`` is
estimated (bundled depth + intrinsics) and a target lighting ``L`` is drawn from the product's
prior at ``--severity`` (one seeded draw per latent, the same for every bank), keeping the
image's exposure (stops 0: the embedded generator renders auto-exposed rooms; ``--vary-exposure``
draws stops too); the physics target ``I_phys`` is the product's relight of ``I`` under ``L``.
The edit of a bank is:

* light-conditioned banks (Implementation 2): ``w+ + alpha Delta W+(L)``;
* fixed-direction banks (Implementation 1, the latent baseline): the one of the ``K`` edits
  ``w+ + alpha D_k`` closest to ``I_phys`` (an oracle choice, generous to them).

Metrics (means over latents):

* ``psnr_db``, ``ssim`` of the edit against ``I_phys``, and ``lpips`` with local VGG16 weights
  (``--vgg-weights``, calibrated with ``--lpips-weights``: :class:`~physlit_aug.latent.
  inversion.LPIPS`);
* ``albedo_mse``: mean squared difference of the bundled-intrinsics albedo of ``I`` and of the
  edit (the seed reports 7.2e-3);
* ``edit_strength``: mean absolute change of linear luminance; ``strength_vs_init``: that
  strength over the strength of random directions at the trainer's initial scale (a bank that
  never left its initialisation scores ~1);
* ``direction_similarity``: mean absolute cosine between the effects (``I_k - I``) of different
  directions on the same image (0: all different);
* ``distinction_accuracy``: nearest-centroid accuracy naming ``k`` from the effect ``I_k - I``
  (centroids from the first half of the latents, tested on the second; chance ``1/K``);
* ``photometric_reduction``: ``1 - P(edit) / P(I)`` with ``P`` the trainer's photometric loss
  against ``I_phys`` (log-shading L1 over the albedo of ``I``), means over latents; and
  ``val_photometric_reduction``, the trainer's own on its fixed validation batches;
* ``physics_residual`` (only for the embedded generator, whose latents have ground-truth
  scenes, :mod:`physlit_aug.latent.scene_latent`): the part of the edit that no lighting of the
  true scene explains, ``max(0, r(I_edit) - r(I)) / mean|lin I_edit - lin I|`` with
  ``r(J) = mean|lin J - A S_fit|`` over the true albedo ``A``, ``S_fit`` the best fit of
  ``lin J / A`` by an SH environment plus non-negative lamps and suns with shadows (the scene's
  own lights and a fixed set of candidates: :mod:`training.light_basis`);
  ``sh_residual`` is the same with the SH environment alone (blind to lamps and sun patches).

On the embedded generator an **oracle** row bounds what any edit can reach: for each room the
best of ``--oracle-relightings`` true relightings by the generator itself (the latent's lighting
block replaced, :func:`evaluate_oracle`). Its photometric reduction is the ceiling of an edit that
stays within the lighting the generator learnt; a bank near it has learnt what there is to learn.
A **true-relightings** row scores the generator's own relightings unchosen (each room under the
first ``--true-relightings`` of the oracle's lighting blocks, :func:`evaluate_relightings`): its
physics residual is what the measure gives a true lighting change of the room, the generator's
imperfections included, the reference an edit's residual is read against.

A **fitted** row (``--fitted-seeds``, the first latents only) bounds any bank on the layers banks
edit: a W+ offset on the coarse + mid layers optimised for each image against its own target
(:func:`fit_offsets`). A bank sees only the lighting, never the target, so it stays below this.
For each light-conditioned bank a second row on the same latents keeps the bank's directions and
fits their weights per image instead (:func:`fit_weights`): the gap between the bank and that
row is what its encoder leaves, the gap between that row and the fitted offsets what the span of
its ``K`` directions leaves.

Outputs: ``eval.json`` and ``eval.md`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from physlit_aug.latent import scene_latent
from physlit_aug.latent.directions import DirectionBank, default_layer_ranges
from physlit_aug.latent.inversion import LPIPS, ssim_map
from physlit_aug.latent.loaders import DEFAULT_GENERATOR_PATH, load_generator
from physlit_aug.latent.relight import DEFAULT_DIRECTIONS_PATH, physics_draw
from physlit_aug.latent.stylegan2 import Generator
from physlit_aug.metrics import psnr
from physlit_aug.physics.color import luminance, srgb_to_linear
from physlit_aug.physics.lights import Lighting
from physlit_aug.physics.sh import sh_fit
from physlit_aug.physics.shading import EPS, diffuse_shading
from physlit_aug.relighting import FIT_SMOOTHNESS
from training import losses
from training import train_directions as td
from training.light_basis import light_basis, lighting_residual

SEED_START = 8_000_000
"""First held-out latent seed (training draws come from ``torch.randn`` streams, not seeds)."""
CHUNK = 20
RESIDUAL_RIDGE = 1e-5
"""Ridge of the SH fit in the physics residual (small: the fit should explain all it can)."""
CENTROID_SIZE = 16
"""Effects are compared at this resolution for the nearest-centroid distinction probe."""
ORACLE_SEED = 8_500_000
"""Seed of the oracle's lighting blocks."""
ORACLE_RELIGHTINGS = 64
TRUE_RELIGHTINGS = 4
"""Lighting blocks per room of the true-relighting row (the first of the oracle's)."""
FITTED_SEEDS = 32
"""Latents of the fitted-offset row (its optimisation is the slow part of an evaluation)."""
FIT_STEPS = 150
FIT_LR = 0.02
FIT_WEIGHTS_LR = 0.05
"""Adam steps and rates of the fitted rows (offsets; weights, a few numbers per image)."""
WITH_ERROR = ("psnr_db", "lpips", "physics_residual")
"""Columns shown with the standard error of their mean."""


def sh_residual(image: Tensor, albedo: Tensor, normals: Tensor) -> Tensor:
    """``mean |lin J - A S_fit|`` per image, ``S_fit`` the least-squares SH shading of
    ``lin J / A`` on the true normals (pixels with albedo > 0.02)."""
    linear = srgb_to_linear(image)
    valid = (albedo > 0.02).all(dim=1, keepdim=True)
    observed = linear / albedo.clamp_min(0.02)
    sh = sh_fit(normals, observed, mask=valid, ridge=RESIDUAL_RIDGE)
    shading = diffuse_shading(normals, Lighting(sh=sh))
    predicted = albedo * shading.clamp_min(0.0)
    return ((linear - predicted).abs() * valid).flatten(1).sum(1) / valid.flatten(1).sum(
        1).clamp_min(1)


def light_conditioned(bank: DirectionBank) -> bool:
    """Whether the bank was trained with light-conditioned weights (its training config)."""
    return bool(bank.training_config.get("config", {}).get("method", {}).get(
        "light_conditioned", False))


def _condition(bank: DirectionBank, held_out: dict[str, Any]) -> Tensor:
    """What ``bank`` reads of the chunk's target lighting (:meth:`DirectionBank.condition_of`)."""
    return bank.condition_of(held_out["lighting"], held_out["own_lighting"], held_out["centre"],
                             image=held_out["image"], relit=held_out["target"])


def _alpha(bank: DirectionBank, alpha: float | None) -> float:
    """``alpha``, or the middle of the bank's training range of strengths."""
    if alpha is not None:
        return alpha
    low, high = bank.training_config.get("config", {}).get("train", {}).get("alpha", [1, 2])
    return 0.5 * (float(low) + float(high))


def _name(path: Path) -> str:
    """A bank's row name: ``bundled`` for the product's default bank, its run folder for
    ``<run>/directions.safetensors``, else its stem."""
    if path.resolve() == DEFAULT_DIRECTIONS_PATH.resolve():
        return "bundled"
    return path.parent.name if path.stem == "directions" else path.stem


def _bank_edits(bank: DirectionBank, G: Generator, ws: Tensor, alpha: float,
                held_out: dict[str, Any]) -> tuple[Tensor | None, Tensor]:
    """The light-conditioned edit (or None) and the ``K`` one-hot edits ``(K,B,3,H,W)``; the
    edit reads the target in the form the bank is conditioned on (``bank.condition``)."""
    def synth(w: Tensor) -> Tensor:
        return ((G.synthesis(w, noise_mode="const") + 1.0) * 0.5).clamp(0.0, 1.0)

    light = synth(bank.apply(ws, _condition(bank, held_out), alpha)) if light_conditioned(
        bank) else None
    per_k = torch.stack([synth(ws + alpha * bank.delta(k)) for k in range(bank.num_directions)])
    return light, per_k


def _init_reference(bank: DirectionBank, seed: int) -> DirectionBank:
    """Random directions at the trainer's initial scale (same layers and K)."""
    init_std = float(bank.training_config.get("config", {}).get("method", {}).get(
        "init_std", 0.05))
    with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG untouched
        torch.manual_seed(seed)
        return DirectionBank(bank.num_directions, bank.num_ws, bank.w_dim, bank.coarse_layers,
                             bank.mid_layers, bank.hidden_features, init_std=init_std)


class HeldOutTargets:
    """Held-out latents, their images, scene estimates and physics targets, chunk by chunk: the
    same for every bank (and the oracle) of an evaluation."""

    def __init__(self, G: Generator, severity: int, embedded: bool, keep_exposure: bool,
                 offset: int = 0, lpips: LPIPS | None = None,
                 fit_smoothness: float = td.PhysicsConfig.fit_smoothness,
                 severity_scale: int = td.PhysicsConfig.severity_scale) -> None:
        self.G, self.embedded, self.offset, self.lpips = G, embedded, offset, lpips
        self.config = td.Config(physics=td.PhysicsConfig(severity=severity,
                                                         severity_scale=severity_scale,
                                                         keep_exposure=keep_exposure,
                                                         fit_smoothness=fit_smoothness))
        self.estimators = td.make_estimators(self.config, seed=0)  # the trainer's (impl2) targets
        self._chunks: dict[tuple[int, int], dict[str, Any]] = {}

    def latents(self, first: int, stop: int) -> Tensor:
        seeds = list(range(SEED_START + self.offset + first, SEED_START + self.offset + stop))
        if self.embedded:
            return scene_latent.latent_seed_z(seeds)
        return torch.stack([torch.randn(self.G.z_dim, generator=torch.Generator().manual_seed(s))
                            for s in seeds])

    def chunk(self, first: int, stop: int) -> dict[str, Any]:
        """Latents ``first..stop-1`` (offsets from :data:`SEED_START` + ``offset``) with their
        targets and, on the embedded generator, their true scenes (``render``), the scenes'
        light basis (:func:`training.light_basis.light_basis`) and the residuals of the unedited
        images; kept, so that every bank of an evaluation reuses them."""
        if (first, stop) not in self._chunks:
            self._chunks[(first, stop)] = self._chunk(first, stop)
        return self._chunks[(first, stop)]

    def _chunk(self, first: int, stop: int) -> dict[str, Any]:
        z = self.latents(first, stop)
        ws = self.G.mapping(z)
        image = _synth(self.G, ws)
        scene = self.estimators.scene(image, self.config.physics)
        relighter = self.estimators.relighter
        # The same target draws for every bank.
        relighter.generator.manual_seed(self.offset + first)
        context = relighter.prepare(image, scene)  # draws nothing: the target draws stay
        params, lighting, centre = physics_draw(relighter, scene, context,
                                                self.config.physics.keep_exposure)
        out = {"z": z, "ws": ws, "image": image, "scene": scene, "lighting": lighting,
               "own_lighting": context.base, "centre": centre,
               "target": relighter.transform(image, scene, params, context=context)}
        if self.embedded:
            render = scene_latent.render_latent(z, size=self.G.img_resolution)
            basis = light_basis(render.normals, render.depth, render.K, render.lighting,
                                render.visibility)
            out.update(render=render, basis=basis,
                       base_residual=lighting_residual(srgb_to_linear(image), render.albedo,
                                                       basis),
                       base_sh_residual=sh_residual(image, render.albedo, render.normals))
        return out


def _synth(G: Generator, ws: Tensor) -> Tensor:
    return ((G.synthesis(ws, noise_mode="const") + 1.0) * 0.5).clamp(0.0, 1.0)


def _means(per_image: dict[str, list[Tensor]]) -> dict[str, float]:
    """Means over latents of the per-image metrics, with the standard error of each mean
    (``<name>_se``), and the photometric reduction (a ratio of means)."""
    metrics: dict[str, float] = {}
    for name, parts in per_image.items():
        values = torch.cat(parts).double()
        metrics[name] = float(values.mean())
        if values.numel() > 1:
            metrics[f"{name}_se"] = float(values.std() / values.numel() ** 0.5)
    unedited = metrics.pop("photometric_unedited")
    metrics.pop("photometric_unedited_se", None)
    metrics["photometric_reduction"] = 1.0 - metrics["photometric"] / max(unedited, 1e-12)
    return metrics


def _collect(per_image: dict[str, list[Tensor]], values: dict[str, Tensor]) -> None:
    for name, value in values.items():
        per_image.setdefault(name, []).append(value.detach().flatten().cpu())


def photometric(image: Tensor, target: Tensor, albedo: Tensor) -> Tensor:
    """The trainer's photometric loss of ``image`` against ``target``, per image ``(B,)``."""
    return losses.photometric_loss(td.image_shading(image, albedo),
                                   td.image_shading(target, albedo), per_image=True)


def edit_metrics(edit: Tensor, held_out: dict[str, Any], decomposer: Any,
                 lpips: LPIPS | None = None) -> dict[str, Tensor]:
    """Per-image metrics of edits of the held-out images (the physics residuals when the chunk
    carries its true scenes, :meth:`HeldOutTargets.chunk`; LPIPS against the target when
    ``lpips`` is given)."""
    image, target, scene = held_out["image"], held_out["target"], held_out["scene"]
    albedo = decomposer(image, scene.normals)[0]
    albedo_edit = decomposer(edit, None)[0]
    lum = luminance(srgb_to_linear(image))
    values = {"psnr_db": psnr(edit, target), "ssim": ssim_map(edit, target).flatten(1).mean(1),
              "albedo_mse": (albedo_edit - albedo).square().flatten(1).mean(1),
              "edit_strength": (luminance(srgb_to_linear(edit)) - lum).abs().flatten(1).mean(1),
              "photometric": photometric(edit, target, scene.albedo),
              "photometric_unedited": photometric(image, target, scene.albedo)}
    if lpips is not None:
        values["lpips"] = lpips(edit, target)
    if "render" in held_out:
        render = held_out["render"]
        change = (srgb_to_linear(edit) - srgb_to_linear(image)).abs().flatten(1).mean(1)
        edit_r = lighting_residual(srgb_to_linear(edit), render.albedo, held_out["basis"])
        values["physics_residual"] = ((edit_r - held_out["base_residual"]).clamp_min(0)
                                      / change.clamp_min(EPS))
        sh_r = sh_residual(edit, render.albedo, render.normals)
        values["sh_residual"] = (sh_r - held_out["base_sh_residual"]).clamp_min(0) / (
            change.clamp_min(EPS))
    return values


def true_relighting(G: Generator, z: Tensor, block: Tensor) -> Tensor:
    """``G(z)`` with the lighting block of every latent replaced by ``block``
    ``(LIGHTING_DIMS,)``: the same rooms under another lighting the generator learnt."""
    relit_z = z.clone()
    relit_z[:, scene_latent.LIGHTING_SLICE] = block
    return _synth(G, G.mapping(relit_z))


def oracle_blocks(count: int) -> Tensor:
    """The ``(count, LIGHTING_DIMS)`` lighting blocks of the oracle and true-relighting rows,
    drawn one row at a time, so that the first ``n`` are the same for any ``count >= n``."""
    gen = torch.Generator().manual_seed(ORACLE_SEED)
    return torch.stack([torch.randn(scene_latent.LIGHTING_DIMS, generator=gen)
                        for _ in range(count)])


@torch.no_grad()
def best_relighting(G: Generator, z: Tensor, target: Tensor, albedo: Tensor,
                    blocks: Tensor) -> tuple[Tensor, Tensor]:
    """Per room of ``z``: the image, among ``G(z)`` itself (no edit) and ``G(z)`` with the
    lighting block replaced by each of ``blocks`` ``(M, LIGHTING_DIMS)``, with the lowest
    photometric loss against ``target``; returns the images and their losses ``(B,)``."""
    best = _synth(G, G.mapping(z))
    best_loss = photometric(best, target, albedo)
    for block in blocks:
        candidate = true_relighting(G, z, block)
        loss = photometric(candidate, target, albedo)
        better = loss < best_loss
        best[better], best_loss[better] = candidate[better], loss[better]
    return best, best_loss


@torch.no_grad()
def evaluate_oracle(G: Generator, seeds: int, severity: int, relightings: int,
                    keep_exposure: bool = True, log: Any = print,
                    targets: HeldOutTargets | None = None) -> dict[str, float]:
    """The best any lighting change the embedded generator knows can do: for each held-out room,
    the one of ``relightings`` true relightings (its latent's lighting block replaced by seeded
    draws; :mod:`physlit_aug.latent.scene_latent`: the room stays, only its lighting changes)
    or of no edit with the lowest photometric loss against the target
    (:func:`best_relighting`). What no edit within the generator's
    own lighting reaches bounds the photometric reduction a bank can show."""
    if targets is None:
        targets = HeldOutTargets(G, severity, embedded=True, keep_exposure=keep_exposure)
    blocks = oracle_blocks(relightings)
    per_image: dict[str, list[Tensor]] = {}
    count = 0
    for start in range(0, seeds, CHUNK):
        held_out = targets.chunk(start, min(seeds, start + CHUNK))
        best, _ = best_relighting(G, held_out["z"], held_out["target"],
                                  held_out["scene"].albedo, blocks)
        _collect(per_image, edit_metrics(best, held_out, targets.estimators.decomposer,
                                         targets.lpips))
        count += best.shape[0]
        log(f"oracle: {count}/{seeds} latents")
    metrics = _means(per_image)
    metrics["latents"] = float(count)
    metrics["relightings"] = float(relightings)
    return metrics


@torch.no_grad()
def evaluate_relightings(G: Generator, seeds: int, relightings: int,
                         targets: HeldOutTargets, log: Any = print) -> dict[str, float]:
    """The generator's own relightings, not chosen for any target: each held-out room under the
    first ``relightings`` oracle lighting blocks (:func:`oracle_blocks`), every (room, block)
    pair scored as an edit and averaged per room (so ``±`` stays over latents). On the embedded
    generator its physics residual is what the measure gives edits that are true lighting
    changes of the room, drawn by the generator itself."""
    blocks = oracle_blocks(relightings)
    per_image: dict[str, list[Tensor]] = {}
    count = 0
    for start in range(0, seeds, CHUNK):
        held_out = targets.chunk(start, min(seeds, start + CHUNK))
        per_block = [edit_metrics(true_relighting(G, held_out["z"], block), held_out,
                                  targets.estimators.decomposer, targets.lpips)
                     for block in blocks]
        _collect(per_image, {name: torch.stack([v[name] for v in per_block]).mean(0)
                             for name in per_block[0]})
        count += held_out["z"].shape[0]
        log(f"true relightings: {count}/{seeds} latents")
    metrics = _means(per_image)
    metrics["latents"] = float(count)
    metrics["relightings"] = float(relightings)
    return metrics


def _fit(G: Generator, parameter: Tensor, edited: Callable[[], Tensor], target: Tensor,
         albedo: Tensor, steps: int, lr: float) -> Tensor:
    """Adam on ``parameter`` against the photometric loss of ``G(edited())``; the final images."""
    optimiser = torch.optim.Adam([parameter], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            loss = photometric(_synth(G, edited()), target, albedo).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        return _synth(G, edited())


def fit_offsets(G: Generator, ws: Tensor, target: Tensor, albedo: Tensor,
                layers: tuple[int, int], steps: int = FIT_STEPS, lr: float = FIT_LR) -> Tensor:
    """Images ``G(ws + d)`` with one offset ``d`` per image on W+ layers ``[start, stop)``, fitted
    by Adam (``steps``, ``lr``, from 0) to the photometric loss against ``target``."""
    start, stop = layers
    offset = torch.zeros_like(ws[:, start:stop]).requires_grad_(True)

    def edited() -> Tensor:
        return torch.cat([ws[:, :start], ws[:, start:stop] + offset, ws[:, stop:]], 1)

    return _fit(G, offset, edited, target, albedo, steps, lr)


def fit_weights(bank: DirectionBank, G: Generator, ws: Tensor, condition: Tensor, alpha: float,
                target: Tensor, albedo: Tensor, steps: int = FIT_STEPS,
                lr: float = FIT_WEIGHTS_LR) -> Tensor:
    """Images ``G(ws + alpha sum_k w_k D_k)`` with the bank's directions and weights ``w``
    fitted per image by Adam (from the encoder's weights for ``condition``) to the photometric
    loss against ``target``."""
    with torch.no_grad():
        weights = bank.light_weights(condition).clone()
    weights.requires_grad_(True)

    def edited() -> Tensor:
        return ws + alpha * bank.combine(weights)

    return _fit(G, weights, edited, target, albedo, steps, lr)


def evaluate_fitted_weights(bank: DirectionBank, G: Generator, targets: HeldOutTargets,
                            seeds: int, alpha: float | None = None,
                            log: Any = print) -> dict[str, float]:
    """``bank`` with its weights fitted per image (:func:`fit_weights`) on the first ``seeds``
    held-out latents, scored like its own edits (``G`` and the bank are frozen)."""
    bank = bank.eval().requires_grad_(False)
    alpha = _alpha(bank, alpha)
    G.requires_grad_(False)
    per_image: dict[str, list[Tensor]] = {}
    for start in range(0, seeds, CHUNK):
        held_out = targets.chunk(start, min(seeds, start + CHUNK))
        edit = fit_weights(bank, G, held_out["ws"], _condition(bank, held_out), alpha,
                           held_out["target"], held_out["scene"].albedo)
        _collect(per_image, edit_metrics(edit, held_out, targets.estimators.decomposer,
                                         targets.lpips))
        log(f"fitted weights: {min(seeds, start + CHUNK)}/{seeds} latents")
    metrics = _means(per_image)
    metrics["latents"] = float(seeds)
    return metrics


def evaluate_fitted(G: Generator, targets: HeldOutTargets, seeds: int,
                    log: Any = print) -> dict[str, float]:
    """The fitted-offset row: :func:`fit_offsets` on the default coarse + mid layers for the
    first ``seeds`` held-out latents, scored like a bank's edits (``G`` is frozen: only the
    offsets get gradients)."""
    coarse, mid = default_layer_ranges(G.num_ws)
    G.requires_grad_(False)
    per_image: dict[str, list[Tensor]] = {}
    for start in range(0, seeds, CHUNK):
        held_out = targets.chunk(start, min(seeds, start + CHUNK))
        edit = fit_offsets(G, held_out["ws"], held_out["target"], held_out["scene"].albedo,
                           (coarse[0], mid[1]))
        _collect(per_image, edit_metrics(edit, held_out, targets.estimators.decomposer,
                                         targets.lpips))
        log(f"fitted offsets: {min(seeds, start + CHUNK)}/{seeds} latents")
    metrics = _means(per_image)
    metrics["latents"] = float(seeds)
    return metrics


@torch.no_grad()
def evaluate_targets(targets: HeldOutTargets, seeds: int) -> dict[str, float]:
    """The physics targets themselves scored as edits: how strong and (on the embedded
    generator) how physical the changes are that the banks are asked to make. They come from
    estimated scenes, so their residual against the true scenes measures estimation error."""
    per_image: dict[str, list[Tensor]] = {}
    for start in range(0, seeds, CHUNK):
        held_out = targets.chunk(start, min(seeds, start + CHUNK))
        values = edit_metrics(held_out["target"], held_out, targets.estimators.decomposer)
        _collect(per_image, {k: v for k, v in values.items()
                             if k not in ("psnr_db", "ssim", "lpips")})
    metrics = _means(per_image)
    metrics["latents"] = float(seeds)
    return metrics


@torch.no_grad()
def evaluate_bank(path: Path, G: Generator, seeds: int, severity: int, alpha: float | None,
                  embedded: bool, log: Any = print, keep_exposure: bool = True,
                  targets: HeldOutTargets | None = None) -> dict[str, float]:
    """All metrics of one bank (see the module docstring); ``targets`` (built for the same
    generator, severity and exposure) shares the held-out chunks between banks."""
    bank = DirectionBank.load(path, generator=G).eval()
    reference = _init_reference(bank, seed=1234)
    alpha = _alpha(bank, alpha)
    if targets is None:
        targets = HeldOutTargets(G, severity, embedded, keep_exposure)
    decomposer = targets.estimators.decomposer
    per_image: dict[str, list[Tensor]] = {}
    effects: list[Tensor] = []
    count = 0
    for start in range(0, seeds, CHUNK):
        held_out = targets.chunk(start, min(seeds, start + CHUNK))
        ws, image, target = held_out["ws"], held_out["image"], held_out["target"]
        chunk = image.shape[0]
        light, per_k = _bank_edits(bank, G, ws, alpha, held_out)
        if light is None:  # oracle choice among the K directions
            scores = torch.stack([psnr(e, target) for e in per_k])  # (K,B)
            best = scores.argmax(0)
            edit = per_k[best, torch.arange(chunk)]
        else:
            edit = light
        _, ref_k = _bank_edits(reference, G, ws, alpha, held_out)
        values = edit_metrics(edit, held_out, decomposer, targets.lpips)
        lum = luminance(srgb_to_linear(image))
        ref_strength = (luminance(srgb_to_linear(ref_k)) - lum).abs().flatten(2).mean(
            2).mean(0)
        effect = (per_k - image).flatten(2)  # (K,B,N)
        unit = F.normalize(effect - effect.mean(-1, keepdim=True), dim=-1)
        cos = torch.einsum("kbn,jbn->bkj", unit, unit).abs()
        K = bank.num_directions
        off = ~torch.eye(K, dtype=torch.bool)
        values.update(init_strength=ref_strength, direction_similarity=cos[:, off].mean(1))
        _collect(per_image, values)
        effects.append(F.interpolate(per_k.flatten(0, 1) - image.repeat(K, 1, 1, 1),
                                     size=CENTROID_SIZE, mode="area").view(K, chunk, -1))
        count += chunk
        log(f"{path.name}: {count}/{seeds} latents")
    metrics = _means(per_image)
    metrics.pop("init_strength_se", None)
    metrics["strength_vs_init"] = metrics["edit_strength"] / max(metrics.pop("init_strength"),
                                                                 1e-12)
    metrics["distinction_accuracy"] = centroid_accuracy(torch.cat(effects, dim=1))
    metrics["chance_accuracy"] = 1.0 / bank.num_directions
    metrics["alpha"] = float(alpha)
    if "val_photometric_reduction" in bank.metrics:
        metrics["val_photometric_reduction"] = float(bank.metrics["val_photometric_reduction"])
    metrics["latents"] = float(count)
    return metrics


def centroid_accuracy(effects: Tensor) -> float:
    """Nearest-centroid accuracy over ``(K, N, D)`` effects: centroids from the first half of the
    ``N`` images, tested on the second half (normalised vectors, cosine similarity)."""
    K, N, _ = effects.shape
    unit = F.normalize(effects, dim=-1)
    half = max(1, N // 2)
    centroids = F.normalize(unit[:, :half].mean(1), dim=-1)  # (K,D)
    test = unit[:, half:]
    if test.shape[1] == 0:
        return float("nan")
    predicted = torch.einsum("knd,jd->knj", test, centroids).argmax(-1)
    truth = torch.arange(K)[:, None].expand_as(predicted)
    return float((predicted == truth).float().mean())


def markdown(results: dict[str, dict[str, float]], setup: dict[str, Any]) -> str:
    columns = [("psnr_db", "PSNR vs physics (dB)", ".1f"), ("ssim", "SSIM", ".3f"),
               ("lpips", "LPIPS vs physics", ".3f"),
               ("albedo_mse", "albedo MSE", ".2e"), ("edit_strength", "edit strength", ".4f"),
               ("strength_vs_init", "x init", ".1f"),
               ("direction_similarity", "direction |cos|", ".2f"),
               ("distinction_accuracy", "distinction acc.", ".2f"),
               ("physics_residual", "physics residual", ".3f"),
               ("sh_residual", "SH-only residual", ".3f"),
               ("photometric_reduction", "photometric reduction", ".0%"),
               ("val_photometric_reduction", "in training (val)", ".0%")]
    if not any("lpips" in m for m in results.values()):  # no local VGG weights given
        columns = [c for c in columns if c[0] != "lpips"]
    lines = [f"{setup['latents']} held-out latents (seeds from "
             f"{SEED_START + setup.get('first', 0)}), severity "
             f"{setup['severity']}, exposure {setup.get('exposure', 'varied')}, generator "
             f"{setup['generator']}. Photometric reduction: 1 - (the trainer's photometric loss "
             "of the edit against the target) / (that of the unedited image); in training: the "
             "same on the trainer's fixed validation batches, initial vs final bank. The oracle "
             "row is the best (lowest photometric loss) of "
             f"{setup.get('oracle_relightings', 0)} true relightings of each room by the "
             "generator itself: what an edit within the generator's own lighting can reach; "
             "the true-relightings row scores the generator's own relightings, unchosen (its "
             "physics residual is the measure's value for true lighting changes of the room); "
             "the targets row scores the physics targets as if they were edits; the fitted row "
             "(its first latents only) fits a W+ offset on the banks' layers to each image's "
             "own target: a bound for any bank. "
             "± : standard error of the mean over latents."
             + (f" LPIPS: VGG16 from local weights, {setup['lpips']}." if setup.get("lpips")
                else ""),
             "",
             "| bank | " + " | ".join(c[1] for c in columns) + " |",
             "|---|" + "---|" * len(columns)]
    def cell(m: dict[str, float], key: str, spec: str) -> str:
        if key not in m:
            return "-"
        if key in WITH_ERROR and f"{key}_se" in m:
            return f"{m[key]:{spec}} ± {m[f'{key}_se']:{spec}}"
        return format(m[key], spec)

    for name, m in results.items():
        cells = [cell(m, key, spec) for key, _, spec in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("banks", nargs="+", help="direction bank .safetensors files")
    parser.add_argument("--seeds", type=int, default=200, help="held-out latents")
    parser.add_argument("--first", type=int, default=0,
                        help="first held-out latent (offset from SEED_START): e.g. 1000 scores a "
                             "choice made on the default set on latents it never saw")
    parser.add_argument("--alpha", type=float, default=None,
                        help="edit strength (default: the middle of the bank's training range)")
    parser.add_argument("--severity", type=int, default=4)
    parser.add_argument("--severity-scale", type=int, default=td.PhysicsConfig.severity_scale,
                        help="the severity table's version (1: the banks' training scale)")
    parser.add_argument("--vary-exposure", action="store_true",
                        help="targets change the exposure too (stops drawn at --severity)")
    parser.add_argument("--generator", default=None, help="default: the embedded generator")
    parser.add_argument("--fit-smoothness", type=float, default=td.PhysicsConfig.fit_smoothness,
                        help="smoothness prior of the fit of each image's own lighting in the "
                             "targets (default: the trainer's and the product's physics mode's, "
                             f"{FIT_SMOOTHNESS}, as the bundled bank was trained; 0: the fit "
                             "of the banks before it)")
    parser.add_argument("--oracle-relightings", type=int, default=ORACLE_RELIGHTINGS,
                        help="true relightings per room for the oracle row (embedded generator "
                             "only; 0: no oracle)")
    parser.add_argument("--true-relightings", type=int, default=TRUE_RELIGHTINGS,
                        help="lighting blocks per room for the true-relighting row, the "
                             "generator's own relightings unchosen (embedded generator only; "
                             "0: no such row)")
    parser.add_argument("--fitted-seeds", type=int, default=FITTED_SEEDS,
                        help="latents of the fitted-offset row (0: no such row)")
    parser.add_argument("--vgg-weights", default=None,
                        help="a local torchvision vgg16 state dict: adds LPIPS against the "
                             "physics targets (nothing is downloaded)")
    parser.add_argument("--lpips-weights", default=None,
                        help="LPIPS's calibrated VGG linear layers (its v0.1 vgg.pth), with "
                             "--vgg-weights; without them LPIPS weighs every channel 1")
    parser.add_argument("--out", default="runs/eval_directions")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.seeds < 2:
        parser.error("--seeds must be >= 2")
    if args.first < 0:
        parser.error("--first must be >= 0")
    if args.lpips_weights and not args.vgg_weights:
        parser.error("--lpips-weights needs --vgg-weights (the VGG16 the layers weigh)")
    torch.set_num_threads(args.threads)
    G = load_generator(args.generator).eval()
    embedded = args.generator is None or Path(args.generator).resolve() == (
        DEFAULT_GENERATOR_PATH.resolve())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    results = {}
    lpips = LPIPS(args.vgg_weights, args.lpips_weights) if args.vgg_weights else None
    targets = HeldOutTargets(G, args.severity, embedded, keep_exposure=not args.vary_exposure,
                             offset=args.first, lpips=lpips, fit_smoothness=args.fit_smoothness,
                             severity_scale=args.severity_scale)
    for bank_path in args.banks:
        path = Path(bank_path)
        results[_name(path)] = evaluate_bank(path, G, args.seeds, args.severity, args.alpha,
                                             embedded, keep_exposure=not args.vary_exposure,
                                             targets=targets)
    results["physics targets themselves"] = evaluate_targets(targets, args.seeds)
    if embedded and args.oracle_relightings > 0:
        results[f"oracle: best of {args.oracle_relightings} true relightings"] = evaluate_oracle(
            G, args.seeds, args.severity, args.oracle_relightings,
            keep_exposure=not args.vary_exposure, targets=targets)
    if embedded and args.true_relightings > 0:
        results[f"true relightings: the generator's own, {args.true_relightings} random lighting "
                "blocks per room"] = evaluate_relightings(G, args.seeds, args.true_relightings,
                                                          targets)
    fitted = min(args.fitted_seeds, args.seeds)
    if fitted > 0:
        for bank_path in args.banks:
            bank = DirectionBank.load(bank_path, generator=G)
            if light_conditioned(bank):
                row = f"{_name(Path(bank_path))}: its directions, weights fitted per image"
                results[f"{row} ({fitted} latents)"] = evaluate_fitted_weights(
                    bank, G, targets, fitted, args.alpha)
        results[f"fitted: a W+ offset optimised per image ({fitted} latents)"] = (
            evaluate_fitted(G, targets, fitted))
    command = ["python", "-m", "training.eval_directions",
               *(sys.argv[1:] if argv is None else argv)]
    setup = {"command": shlex.join(command), "latents": args.seeds, "first": args.first,
             "severity": args.severity, "severity_scale": args.severity_scale,
             "fit_smoothness": args.fit_smoothness,
             "exposure": "varied" if args.vary_exposure else "kept",
             "generator": args.generator or "embedded",
             "oracle_relightings": args.oracle_relightings if embedded else 0,
             "lpips": ("calibrated" if args.lpips_weights else "uniform channel weights")
             if args.vgg_weights else None,
             "seconds": round(time.time() - started)}
    report = {"setup": setup, "results": results}
    (out / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "eval.md").write_text(markdown(results, setup))
    print(markdown(results, setup))
    return report


if __name__ == "__main__":
    main()
