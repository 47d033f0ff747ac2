"""The encoder probe trains only a fresh encoder over a bank's frozen directions."""

from __future__ import annotations

import math

import pytest
import torch

from physlit_aug.latent.directions import DirectionBank
from physlit_aug.latent.loaders import DEFAULT_GENERATOR_PATH, load_generator
from physlit_aug.latent.relight import DEFAULT_DIRECTIONS_PATH
from training import eval_directions as ed
from training import probe_encoder as pe


def test_the_probe_learns_over_frozen_directions(monkeypatch: pytest.MonkeyPatch) -> None:
    G = load_generator(DEFAULT_GENERATOR_PATH).eval().requires_grad_(False)
    bank = DirectionBank.load(DEFAULT_DIRECTIONS_PATH, generator=G)
    before = (bank.coarse.clone(), bank.mid.clone())
    targets = ed.HeldOutTargets(G, severity=4, embedded=True, keep_exposure=True)
    train = [targets.chunk(pe.TRAIN_START, pe.TRAIN_START + 10)]
    test = [targets.chunk(0, 10)]
    alpha = ed._alpha(bank, None)
    untrained = pe.probe(G, bank, "shading", train, test, passes=0, alpha=alpha)
    trained = pe.probe(G, bank, "shading", train, test, passes=4, alpha=alpha)
    assert all(math.isfinite(v) and v < 1.0 for v in (*untrained.values(), *trained.values()))
    assert trained["train"] > untrained["train"] + 0.01, (untrained, trained)
    assert torch.equal(bank.coarse, before[0]) and torch.equal(bank.mid, before[1])
    # The fresh encoder is of the bank's kind (here: one weight per direction and layer).
    assert bank.weights_per == "layer"
    seen = []
    original = pe.DirectionBank

    def recording(*args: object, **kwargs: object) -> DirectionBank:
        fresh = original(*args, **kwargs)
        seen.append(fresh.weights_per)
        return fresh

    monkeypatch.setattr(pe, "DirectionBank", recording)
    pe.probe(G, bank, "shading", train, test, passes=0, alpha=alpha)
    assert seen == ["layer"]
