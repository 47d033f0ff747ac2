"""Does a relit benchmark predict the real lighting shift? Rank agreement over several models.

A relit test set is useful when the models that do well on it are the ones that do well under a
real lighting change. Given the reports of several models (``physlit-aug bench eval ...
--true-shift DIR``, one per model), :func:`rank_agreement` gives Spearman's rank correlation
between the models' mean accuracy over the relit severities and their accuracy on the true-shift
set, and, where every report has a clean set, between the accuracy drops from clean (so that a
benchmark is not credited for merely tracking clean accuracy).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from physlit_aug.bench.evaluate import BenchReport

MIN_MODELS = 3
"""Fewest models a rank correlation is computed over."""


def spearman(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Spearman's rank correlation (ties get average ranks); None when a side is constant."""
    from scipy.stats import spearmanr

    if len(set(x)) < 2 or len(set(y)) < 2:
        return None
    return float(spearmanr(x, y)[0])


def _as_dict(report: BenchReport | Mapping[str, Any]) -> Mapping[str, Any]:
    return report.as_dict() if isinstance(report, BenchReport) else report


def read_report(path: str | Path) -> dict[str, Any]:
    """A ``bench eval`` JSON report; errors name the file."""
    try:
        loaded = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a readable bench eval report ({error})") from error
    if not isinstance(loaded, dict) or "mean_accuracy" not in loaded:
        raise ValueError(f"{path}: not a bench eval report (no mean_accuracy)")
    loaded.setdefault("source", str(path))
    return loaded


def rank_agreement(reports: Sequence[BenchReport | Mapping[str, Any]]) -> dict[str, Any]:
    """Spearman over models between the relit benchmark and the true shift.

    Args:
        reports: one report per model (:class:`BenchReport` or its JSON dict), each evaluated
            with a true-shift set.

    Returns:
        ``models`` (count), ``spearman_accuracy`` (mean relit accuracy vs true-shift accuracy),
        ``spearman_drop`` (drops from clean; None unless every report has a clean set) and the
        per-model ``rows``.

    Raises:
        ValueError: fewer than :data:`MIN_MODELS` reports, or one without a true-shift set
            (named by its index and source).
    """
    dicts = [_as_dict(r) for r in reports]
    if len(dicts) < MIN_MODELS:
        raise ValueError(f"a rank correlation needs at least {MIN_MODELS} models' reports, got "
                         f"{len(dicts)}")
    rows = []
    for i, report in enumerate(dicts):
        shift = report.get("true_shift")
        if not shift:
            name = report.get("source", report.get("model", ""))
            raise ValueError(f"report {i} ({name}) has no true-shift result; evaluate it with "
                             "--true-shift DIR")
        clean = report.get("clean")
        rows.append({"model": report.get("model", report.get("source", str(i))),
                     "relit": float(report["mean_accuracy"]),
                     "true_shift": float(shift["accuracy"]),
                     "clean": None if not clean else float(clean["accuracy"])})
    has_clean = all(row["clean"] is not None for row in rows)
    drop = None
    if has_clean:
        drop = spearman([row["clean"] - row["relit"] for row in rows],
                        [row["clean"] - row["true_shift"] for row in rows])
    return {"models": len(rows),
            "spearman_accuracy": spearman([row["relit"] for row in rows],
                                          [row["true_shift"] for row in rows]),
            "spearman_drop": drop, "rows": rows}
