"""Would harsher relit test sets rank models as the true lighting shift does? (issue 25, item 3)

The experiment that calibrated the severity scale's version 2 (``physlit_aug.lighting.severity``),
kept to reproduce it: it draws from version 1's table (:data:`VERSION_1_LEVELS`) and levels 6-8
continuing it, whatever the product's table is now.

    python -m benchmarks.value_study.harsher --results runs/value_study/value_study_kept.json \
        --out runs/value_study [--test-split test|second] [--test-limit 120]

The study's relit benchmark shifts the test set far less than the path-traced lightings do
(``docs/value_study.md``), and its rank correlation with the true shift rises with severity.
This scores the models a study kept (:func:`benchmarks.value_study.run.rescore`; no training)
on relit copies of the clean test set at version 1's severities and beyond its 5, continuing
its table (:data:`EXTRAPOLATED`), every image relit, and reports the Spearman correlations of
the candidate benchmarks fixed here in advance (:data:`CANDIDATES`). The levels exist only in
this experiment. Results: ``OUT/NAME.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from benchmarks.value_study.data import load_data, to_uint8
from benchmarks.value_study.run import correlations, rescore
from benchmarks.value_study.scenes import TRAIN_FAMILY
from physlit_aug.lighting import sampling
from physlit_aug.lighting.severity import SEVERITY_SCALES, SeverityLevel

VERSION_1_LEVELS = SEVERITY_SCALES[1]
"""The severity table's version 1 (version 2 keeps its 5 as 3 and its 2 as 1)."""

EXTRAPOLATED = {
    6: SeverityLevel(180.0, 50.0, 2.50, 200.0, 2.00, 0.90, 0.60, 1.00, 2.2, 2.2),
    7: SeverityLevel(180.0, 60.0, 3.00, 275.0, 2.50, 1.00, 0.70, 1.00, 3.0, 3.0),
    8: SeverityLevel(180.0, 70.0, 3.50, 350.0, 3.00, 1.00, 0.80, 1.00, 4.0, 4.0),
}
"""Levels past version 1's 5, continuing each of its columns."""

CANDIDATES = {
    "relit mean": "the study's relit benchmark (bench build, severities 1-5, mean)",
    "harsh mean": "severities 1-5 drawn here, mean",
    "harsh s5": "severity 5 alone",
    "harsh s6": "severity 6 alone",
    "harsh s7": "severity 7 alone",
    "harsh s8": "severity 8 alone",
    "extended mean": "severities 1-8, mean",
    "upper mean": "severities 4-8, mean",
}
"""The benchmarks compared, fixed before any was scored."""


def extended_level(severity: int, scale: int = 1) -> SeverityLevel:
    """:data:`VERSION_1_LEVELS` and :data:`EXTRAPOLATED` (whatever table ``scale`` names: this
    experiment is version 1's)."""
    return {**VERSION_1_LEVELS, **EXTRAPOLATED}[severity]


@torch.no_grad()
def relit_copies(images: Tensor, severities: tuple[int, ...], seed: int = 0,
                 chunk: int = 32) -> dict[str, Tensor]:
    """Relit copies ``"harsh sN"`` (uint8) of ``images`` at each severity (of version 1 and
    :data:`EXTRAPOLATED`), every image relit, each chunk's draw from a generator seeded by
    ``(seed, chunk, severity)``."""
    import physlit_aug as pa

    transform = pa.PhysicsRelight(severity=5, p=1.0, seed=0)
    original = sampling.severity_level
    sampling.severity_level = extended_level
    try:
        out: dict[str, list[Tensor]] = {f"harsh s{s}": [] for s in severities}
        for start in range(0, images.shape[0], chunk):
            batch = images[start:start + chunk].float() / 255.0
            scene = transform.estimate_scene(batch)
            context = transform.prepare(batch, scene)
            for severity in severities:
                generator = torch.Generator().manual_seed(
                    (seed * 1_000_003 + start) * 16 + severity)
                params = sampling.sample_relight_params(
                    scene, severity, generator, p=1.0, points=context.points,
                    reference=context.reference)
                relit = transform.transform(batch, scene, params, context=context)
                out[f"harsh s{severity}"].append(to_uint8(relit))
    finally:
        sampling.severity_level = original
    return {name: torch.cat(parts) for name, parts in out.items()}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--results", type=Path, required=True,
                        help="a study's JSON, run with --out (its models kept)")
    parser.add_argument("--out", type=Path, default=Path("runs/value_study"))
    parser.add_argument("--name", default=None)
    args = parser.parse_args(argv)
    results = json.loads(args.results.read_text())
    config = results["config"]
    data = load_data(args.out, config["train_limit"], config["test_limit"],
                     severity=config["physics_severity"], test_split=config["test_split"])
    clean = data.test.images[TRAIN_FAMILY]
    sets = relit_copies(clean, (*sorted(VERSION_1_LEVELS), *sorted(EXTRAPOLATED)))
    scored = rescore(results, args.out, sets, data)
    for entries in scored["models"].values():
        for model in entries:
            s = model["scores"]
            s["harsh mean"] = sum(s[f"harsh s{k}"] for k in range(1, 6)) / 5
            s["extended mean"] = sum(s[f"harsh s{k}"] for k in range(1, 9)) / 8
            s["upper mean"] = sum(s[f"harsh s{k}"] for k in range(4, 9)) / 5
    lines = [f"Harsher relit test sets against the true shift, models of `{results['command']}`"
             " (Spearman, all models / without the upper bound; drops from clean in brackets):",
             "", "| benchmark | " + " | ".join(scored["models"]) + " |",
             "|---|" + "---|" * len(scored["models"])]
    table: dict[str, Any] = {}
    for task, entries in scored["models"].items():
        table[task] = correlations(entries, extra=list(CANDIDATES))
    for name, label in CANDIDATES.items():
        cells = []
        for task in scored["models"]:
            a, b = table[task]["all models"], table[task]["without upper_bound"]
            cells.append(f"{a[name]:.2f} / {b[name]:.2f} ({a[name + ' drop']:.2f} / "
                         f"{b[name + ' drop']:.2f})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    mean_scores = {task: {name: sum(m["scores"][name] for m in entries) / len(entries)
                          for name in ("clean", "shift mean", *CANDIDATES)}
                   for task, entries in scored["models"].items()}
    lines += ["", "Mean score over the models: " + "; ".join(
        f"{task}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items())
        for task, scores in mean_scores.items()), ""]
    text = "\n".join(lines)
    name = args.name or args.results.stem + "_harsher"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{name}.json").write_text(json.dumps(
        {"source": str(args.results), "levels": {k: vars(v) for k, v in EXTRAPOLATED.items()},
         "correlation": table, "mean_scores": mean_scores}, indent=1) + "\n")
    (args.out / f"{name}.md").write_text(text)
    print(text)
    return table


if __name__ == "__main__":
    main()
