"""Rank agreement between a relit benchmark and a true lighting shift, over models."""

import json
from pathlib import Path

import pytest
from scipy.stats import kendalltau

from physlit_aug.bench import Preprocess, SetResult, evaluate, rank_agreement
from physlit_aug.bench.agreement import read_report, spearman
from tests.bench.test_evaluate import IDENTITY, BrightnessModel, _run_cli, bench  # noqa: F401


def _report(relit: float, shift: float, clean: float | None = None) -> dict:
    return {"mean_accuracy": relit, "true_shift": {"accuracy": shift},
            "clean": None if clean is None else {"accuracy": clean}}


def test_spearman_known_values() -> None:
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # one swap among four: 1 - 6 * (1 + 1) / (4 * 15) = 0.8
    assert spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert spearman([1, 1, 1], [1, 2, 3]) is None  # nothing to rank
    # agrees in sign with another rank statistic on a mixed case
    x, y = [0.1, 0.5, 0.3, 0.9, 0.7], [0.2, 0.4, 0.6, 0.8, 0.1]
    assert (spearman(x, y) or 0.0) * kendalltau(x, y)[0] > 0


def test_rank_agreement_on_accuracies_and_on_drops() -> None:
    # The relit accuracies order the models as the true shift does; the drops from clean do not
    # (model 2 is simply better everywhere), which the second number must show.
    reports = [_report(0.5, 0.4, 0.9), _report(0.6, 0.5, 0.7), _report(0.8, 0.7, 0.95)]
    result = rank_agreement(reports)
    assert result["models"] == 3
    assert result["spearman_accuracy"] == pytest.approx(1.0)
    drops_relit = [0.4, 0.1, 0.15]
    drops_shift = [0.5, 0.2, 0.25]
    assert result["spearman_drop"] == pytest.approx(spearman(drops_relit, drops_shift))
    no_clean = rank_agreement([_report(0.5, 0.7), _report(0.6, 0.6), _report(0.7, 0.5)])
    assert no_clean["spearman_accuracy"] == pytest.approx(-1.0)
    assert no_clean["spearman_drop"] is None


def test_rank_agreement_names_what_is_missing() -> None:
    with pytest.raises(ValueError, match="at least 3 models"):
        rank_agreement([_report(0.5, 0.4), _report(0.6, 0.5)])
    bad = [_report(0.5, 0.4), {"mean_accuracy": 0.6, "source": "b.json"}, _report(0.7, 0.6)]
    with pytest.raises(ValueError, match=r"report 1 \(b.json\) has no true-shift"):
        rank_agreement(bad)


def test_evaluate_reports_the_true_shift_and_the_cli_agrees(bench: Path,  # noqa: F811
                                                            tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    report = evaluate(BrightnessModel(), bench, clean=bench / "clean", progress=False,
                      preprocess=Preprocess(size=8, **IDENTITY), true_shift=bench / "severity_2")
    assert report.true_shift == SetResult(1, 4)
    data = report.as_dict()
    assert data["true_shift"]["accuracy_drop"] == pytest.approx(0.5)
    assert json.loads(json.dumps(data)) == data
    paths = []
    for i, (relit, shift) in enumerate([(0.3, 0.2), (0.5, 0.6), (0.9, 0.7)]):
        path = tmp_path / f"m{i}.json"
        path.write_text(json.dumps({**data, "mean_accuracy": relit,
                                    "true_shift": {"accuracy": shift}}))
        paths.append(str(path))
    out = tmp_path / "agree.json"
    assert _run_cli(["bench", "agree", *paths, "--out", str(out)]) == 0
    assert "3 models: Spearman of mean relit accuracy with the true shift +1.000" in (
        capsys.readouterr().out)
    assert json.loads(out.read_text())["spearman_accuracy"] == pytest.approx(1.0)
    (tmp_path / "broken.json").write_text("{")
    assert _run_cli(["bench", "agree", *paths[:2], str(tmp_path / "broken.json")]) == 2
    assert "broken.json: not a readable bench eval report" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no mean_accuracy"):
        (tmp_path / "other.json").write_text("{}")
        read_report(tmp_path / "other.json")
