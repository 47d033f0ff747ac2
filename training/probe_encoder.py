"""What a light encoder can learn over a bank's frozen directions, by what it reads.

    python -m training.probe_encoder [BANK] [--conditions change shading] [--train 200]
                                     [--test 60] [--passes 15]

For each condition a fresh encoder (the bank's width and ``weights_per``, linear weights) is trained
over BANK's directions, which stay frozen, on the held-out targets of ``eval_directions`` for
latents ``[TRAIN_START, TRAIN_START + train)`` (``--passes`` passes of Adam, chunks of 20), and
scored by the photometric reduction on latents ``[0, test)`` (the start of the evaluation's held-out
set, which the probe never trains on). The two conditions see the same targets, directions and
optimiser: the difference is what the encoder reads (``DirectionBank.condition_of``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

import torch

from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.loaders import DEFAULT_GENERATOR_PATH, load_generator
from physlit_aug.latent.relight import DEFAULT_DIRECTIONS_PATH
from physlit_aug.latent.stylegan2 import Generator
from training import eval_directions as ed

TRAIN_START = 2000
"""First training latent (offset from ``eval_directions.SEED_START``), past the evaluation's."""
LR = 3e-3


def probe(G: Generator, bank: DirectionBank, condition: str, train: list[dict[str, Any]],
          test: list[dict[str, Any]], passes: int, alpha: float) -> dict[str, float]:
    """Train a fresh ``condition`` encoder over ``bank``'s frozen directions; reductions."""
    torch.manual_seed(0)
    fresh = DirectionBank(bank.num_directions, bank.num_ws, bank.w_dim, bank.coarse_layers,
                          bank.mid_layers, bank.hidden_features, weighting="linear",
                          condition=condition, weights_per=bank.weights_per)
    with torch.no_grad():
        fresh.coarse.copy_(bank.coarse)
        fresh.mid.copy_(bank.mid)
    fresh.coarse.requires_grad_(False)
    fresh.mid.requires_grad_(False)
    optimiser = torch.optim.Adam(fresh.encoder.parameters(), lr=LR)

    def reduction(chunks: list[dict[str, Any]], learn: bool) -> float:
        edited, unedited = 0.0, 0.0
        for chunk in chunks:
            condition_value = ed._condition(fresh, chunk)
            with torch.set_grad_enabled(learn):
                image = ed._synth(G, chunk["ws"] + alpha * fresh.delta(condition_value))
                loss = ed.photometric(image, chunk["target"], chunk["scene"].albedo).mean()
            if learn:
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
            edited += float(loss.detach())
            unedited += float(ed.photometric(chunk["image"], chunk["target"],
                                             chunk["scene"].albedo).mean())
        return 1.0 - edited / unedited

    for _ in range(passes):
        reduction(train, learn=True)
    return {"train": reduction(train, learn=False), "test": reduction(test, learn=False)}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bank", nargs="?", default=str(DEFAULT_DIRECTIONS_PATH))
    parser.add_argument("--conditions", nargs="+", default=["change", "shading"])
    parser.add_argument("--train", type=int, default=200, help="training latents")
    parser.add_argument("--test", type=int, default=60, help="test latents (from 0)")
    parser.add_argument("--passes", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    G = load_generator(DEFAULT_GENERATOR_PATH).eval().requires_grad_(False)
    bank = DirectionBank.load(args.bank, generator=G).eval().requires_grad_(False)
    targets = ed.HeldOutTargets(G, severity=4, embedded=True, keep_exposure=True)

    def chunks(first: int, count: int) -> list[dict[str, Any]]:
        return [targets.chunk(s, min(first + count, s + ed.CHUNK))
                for s in range(first, first + count, ed.CHUNK)]

    train, test = chunks(TRAIN_START, args.train), chunks(0, args.test)
    alpha = ed._alpha(bank, None)
    results = {c: probe(G, bank, c, train, test, args.passes, alpha) for c in args.conditions}
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
