"""Relit robustness benchmarks: build a relit copy of a test set, measure a model on it.

* :func:`build_relit_set`: relit copies of an image folder at severities 1..5 with a manifest
  (``physlit-aug bench build``); :func:`relight_corrupt` relights one image, in the spirit of
  ``imagecorruptions.corrupt``.
* :func:`evaluate`: accuracy per severity and the relative error increase against the clean set
  (``physlit-aug bench eval``), and on a true-shift set when given one;
* :func:`rank_agreement`: Spearman over models between the relit benchmark and the true shift
  (``physlit-aug bench agree``).

Importing this package does not import matplotlib (only :func:`plot_report` does).
"""

from physlit_aug.bench.agreement import rank_agreement
from physlit_aug.bench.build import (
    SEVERITIES,
    BuildStep,
    BuildSummary,
    build_relit_set,
    iter_relit_set,
    read_manifests,
    relight_corrupt,
    replay_record,
)
from physlit_aug.bench.evaluate import (
    BenchReport,
    Preprocess,
    SetResult,
    evaluate,
    load_model,
    plot_report,
    save_report_json,
)

__all__ = [
    "SEVERITIES",
    "BenchReport",
    "BuildStep",
    "BuildSummary",
    "Preprocess",
    "SetResult",
    "build_relit_set",
    "evaluate",
    "iter_relit_set",
    "load_model",
    "plot_report",
    "rank_agreement",
    "read_manifests",
    "relight_corrupt",
    "replay_record",
    "save_report_json",
]
