"""What a direction-training run writes besides its checkpoint: the lighting priors saved with
the bank, the sample grids, the training curves and the summary metrics.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from physlit_aug.latent.relight import physics_draw
from training.directions_config import Config
from training.directions_model import DIFFERENCE_GAIN, DirectionModel
from training.directions_targets import Estimators

PRIOR_SAMPLES = 1024
"""Latents whose light-encoder outputs define the saved lighting prior."""
CONDITION_PRIOR_DRAWS = 256
"""Target draws (on generated images) whose conditions define a ``change`` bank's prior."""
CURVE_TERMS = ("total", "photometric", "distinction", "albedo", "perceptual")


@torch.no_grad()
def lighting_prior(model: DirectionModel, seed: int, device: torch.device) -> dict[str, Any]:
    """Mean and Cholesky factor of the light encoder's SH over :data:`PRIOR_SAMPLES` latents."""
    if model.light_encoder is None:
        return {}
    z = torch.randn(PRIOR_SAMPLES, model.G.z_dim,
                    generator=torch.Generator().manual_seed(seed)).to(device)
    return gaussian_sh(model.light_encoder(z))


def gaussian_sh(sh: Tensor) -> dict[str, Any]:
    """The ``gaussian_sh`` prior (mean and Cholesky factor of the covariance) of SH samples
    ``(N,9,3)``, as :func:`physlit_aug.latent.relight.sample_prior_sh` reads it."""
    flat = sh.flatten(1).double().cpu()
    cov = torch.cov(flat.T) + 1e-8 * torch.eye(flat.shape[1], dtype=flat.dtype)
    return {"kind": "gaussian_sh", "samples": int(flat.shape[0]), "shape": [9, 3],
            "mean": flat.mean(0).tolist(), "cholesky": torch.linalg.cholesky(cov).tolist()}


@torch.no_grad()
def condition_prior(model: DirectionModel, estimators: Estimators, config: Config,
                    device: torch.device) -> dict[str, Any]:
    """A ``change`` bank's prior: the conditions of :data:`CONDITION_PRIOR_DRAWS` target draws
    on generated images (fixed seeds; the relighter's random stream is left as it was)."""
    if model.bank.condition != "change":
        return {}
    gen = torch.Generator().manual_seed(config.seed + 98)
    stream = estimators.relighter.generator
    state = stream.get_state()
    stream.manual_seed(config.seed + 97)
    conditions = []
    for _ in range(CONDITION_PRIOR_DRAWS // 32):
        z = torch.randn(32, model.G.z_dim, generator=gen).to(device)
        image = model.synthesize(model.G.mapping(z, truncation_psi=config.train.truncation_psi))
        image = image.clamp(0.0, 1.0)
        scene = estimators.scene(image, config.physics)
        context = estimators.relighter.prepare(image, scene)
        _, lighting, centre = physics_draw(estimators.relighter, scene, context,
                                           config.physics.keep_exposure)
        conditions.append(model.bank.condition_of(lighting, context.base, centre))
    stream.set_state(state)
    return gaussian_sh(torch.cat(conditions))


@torch.no_grad()
def sample_grids(model: DirectionModel, config: Config, out: Path, device: torch.device) -> None:
    """``samples_alpha.png``: rows of (original, edits at increasing alpha) over their amplified
    difference maps for 4 held-out latents; ``samples_grid.png``: direction x alpha on one."""
    from torchvision.utils import save_image

    gen = torch.Generator().manual_seed(config.seed + 4242)
    z = torch.randn(4, model.G.z_dim, generator=gen).to(device)
    ws = model.G.mapping(z, truncation_psi=config.train.truncation_psi)
    base = model.synthesize(ws).clamp(0, 1)
    alphas = torch.linspace(0.0, 2.0 * config.train.alpha[1], 5).tolist()[1:]
    rows = []
    for i in range(4):
        k = torch.tensor([i % model.bank.num_directions], device=device)
        edits = [model.synthesize(ws[i:i + 1] + a * model.bank.delta(k)).clamp(0, 1)
                 for a in alphas]
        rows.append(torch.cat([base[i:i + 1], *edits]))
        rows.append(torch.cat([torch.zeros_like(base[i:i + 1]),
                               *[((e - base[i:i + 1]).abs() * DIFFERENCE_GAIN).clamp(0, 1)
                                 for e in edits]]))
    save_image(torch.cat(rows), out / "samples_alpha.png", nrow=len(alphas) + 1, padding=1)
    cells = []
    for a in alphas:
        for k_index in range(model.bank.num_directions):
            k = torch.tensor([k_index], device=device)
            cells.append(model.synthesize(ws[:1] + a * model.bank.delta(k)).clamp(0, 1))
    save_image(torch.cat(cells), out / "samples_grid.png", nrow=model.bank.num_directions,
               padding=1)


def plot_curves(csv_path: Path, png_path: Path) -> None:
    """Training curves of the main terms (matplotlib, headless)."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    for name in CURVE_TERMS:
        if name in rows[0] and rows[0][name] != "":
            ax.plot(steps, [float(r[name]) for r in rows], label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(png_path.parent.name)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def summarize(history: list[dict[str, float]], num_directions: int) -> dict[str, float]:
    """Convergence metrics from the logged rows: first/last means of the main terms."""
    if not history:
        return {}
    n = max(1, len(history) // 10)
    out: dict[str, float] = {"logged_rows": float(len(history))}
    for name in ("total", "photometric", "distinction", "albedo", "perceptual", "diversity"):
        values = [row[name] for row in history if name in row]
        if values:
            out[f"{name}_first"] = sum(values[:n]) / len(values[:n])
            out[f"{name}_last"] = sum(values[-n:]) / len(values[-n:])
    if "photometric_first" in out and out["photometric_first"] > 0:
        out["photometric_reduction"] = 1.0 - out["photometric_last"] / out["photometric_first"]
    out["ln_K"] = math.log(num_directions)
    return out
