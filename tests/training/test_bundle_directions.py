"""training/bundle_directions.py: the bundled bank carries its held-out evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from physlit_aug.latent.directions import DirectionBank
from training import bundle_directions as bd


def _runs(tmp_path: Path) -> tuple[Path, Path]:
    runs, evaluation = tmp_path / "runs", tmp_path / "eval"
    for name in bd.RUNS:
        (runs / name).mkdir(parents=True)
        for file in bd.RUN_FILES:
            (runs / name / file).write_text(f"{name} {file}")
    DirectionBank(3, 6, 16).save(runs / "impl2" / "directions.safetensors")
    evaluation.mkdir()
    rows = {"impl2": {"photometric_reduction": 0.4}, "impl1": {"photometric_reduction": 0.1},
            "oracle: best of 64 true relightings": {"photometric_reduction": 0.16},
            "true relightings: the generator's own, 4 random lighting blocks per room": {
                "physics_residual": 0.03},
            "fitted: a W+ offset optimised per image (32 latents)": {"photometric_reduction": 0.9}}
    setup = {"latents": 200, "command": "python -m training.eval_directions a b"}
    (evaluation / "eval.json").write_text(json.dumps({"setup": setup,
                                                      "results": rows}))
    (evaluation / "eval.md").write_text("| bank |")
    return runs, evaluation


def test_bundle_copies_the_bank_with_its_evaluation(tmp_path: Path) -> None:
    runs, evaluation = _runs(tmp_path)
    assets, results = tmp_path / "assets", tmp_path / "results"
    bd.main(["--runs", str(runs), "--eval", str(evaluation), "--assets", str(assets),
             "--results", str(results)])
    bank = DirectionBank.load(assets / "directions.safetensors")
    report = bank.metrics["eval"]
    assert report["impl2"]["photometric_reduction"] == 0.4 and "impl1" not in report
    assert report["command"] == "python -m training.eval_directions a b"
    assert {key for key in report if key.startswith(("oracle", "true", "fitted"))} == {
        "oracle: best of 64 true relightings",
        "true relightings: the generator's own, 4 random lighting blocks per room",
        "fitted: a W+ offset optimised per image (32 latents)"}
    assert (results / "impl1_curves.png").read_text() == "impl1 curves.png"
    assert (results / "eval.md").read_text() == "| bank |"


def test_a_missing_input_writes_nothing(tmp_path: Path) -> None:
    runs, evaluation = _runs(tmp_path)
    (runs / "impl1" / "train.csv").unlink()
    assets = tmp_path / "assets"
    with pytest.raises(SystemExit, match=r"missing inputs, nothing written: .*impl1.train\.csv"):
        bd.main(["--runs", str(runs), "--eval", str(evaluation), "--assets", str(assets),
                 "--results", str(tmp_path / "results")])
    assert not assets.exists() and not (tmp_path / "results").exists()
