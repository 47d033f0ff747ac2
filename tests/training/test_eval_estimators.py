"""training.eval_estimators: the held-out rooms' second lighting and the report."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from training import eval_estimators as ee


def test_held_out_rooms_come_under_two_lightings() -> None:
    data = ee.render_eval_rooms(2, (32, 48), None, log=lambda _: None)
    assert data["image_other"].shape == data["image"].shape == (2, 3, 32, 48)
    # The same rooms (one ground truth) under other light.
    assert not torch.allclose(data["image_other"], data["image"], atol=0.02)
    again = ee.render_eval_rooms(2, (32, 48), None, log=lambda _: None)
    assert torch.equal(again["image_other"], data["image_other"])


def test_evaluation_reports_the_albedo_across_lightings(tmp_path: Path) -> None:
    results = ee.evaluate(rooms=2, size=(64, 80), out=tmp_path, photos=("astronaut",),
                          with_retinex=False, cache_dir=None, log=lambda _: None)
    ours = results["rooms"]["bundled depth + bundled intrinsics"]["albedo_pair_si_mse"]
    image = results["rooms"]["albedo = image, shading = 1"]["albedo_pair_si_mse"]
    assert ours > 0.0 and image > 0.0  # the two lightings differ, and so does what is seen
    report = (tmp_path / "estimators_eval.md").read_text()
    assert "albedo across lightings" in report and f"{ours:.4f}" in report
    assert json.loads((tmp_path / "estimators_eval.json").read_text())["rooms"]
