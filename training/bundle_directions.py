"""Bundle a trained impl2 bank as the product's default, with its held-out evaluation.

    python -m training.bundle_directions [--runs runs/directions] [--eval runs/eval_directions]

Copies ``<runs>/impl2/directions.safetensors`` (+ ``.json``) into ``physlit_aug/assets/``, adding
the held-out results of ``training/eval_directions.py`` (``<eval>/eval.json``: the impl2 row, the
oracle, true-relighting and fitted rows, the setup) to the bank's metrics, and copies the
evaluation report and each run's curves, alpha grid and scalars into
``benchmarks/results/directions/``. Every file is written atomically; nothing is written when an
input is missing.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from physlit_aug.latent.loaders import write_bytes_atomic, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
RUNS = ("impl2", "impl1", "stylitgan_baseline")
RUN_FILES = ("curves.png", "samples_alpha.png", "train.csv", "validation.csv")


def _copy(source: Path, destination: Path) -> None:
    write_bytes_atomic(destination, source.read_bytes())


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="runs/directions", help="folder of the three runs")
    parser.add_argument("--eval", default="runs/eval_directions", help="eval_directions --out")
    parser.add_argument("--assets", default=str(ROOT / "physlit_aug" / "assets"))
    parser.add_argument("--results", default=str(ROOT / "benchmarks" / "results" / "directions"))
    args = parser.parse_args(argv)
    runs, evaluation = Path(args.runs), Path(args.eval)
    assets, results = Path(args.assets), Path(args.results)
    needed = [evaluation / "eval.json", evaluation / "eval.md",
              runs / "impl2" / "directions.safetensors", runs / "impl2" / "directions.json"]
    needed += [runs / name / file for name in RUNS for file in RUN_FILES]
    missing = [str(path) for path in needed if not path.is_file()]
    if missing:
        raise SystemExit(f"missing inputs, nothing written: {', '.join(missing)}")
    report = json.loads((evaluation / "eval.json").read_text())
    if "impl2" not in report["results"]:
        raise SystemExit(f"{evaluation / 'eval.json'} has no impl2 row")
    meta = json.loads((runs / "impl2" / "directions.json").read_text())
    meta["metrics"]["eval"] = {
        # eval_directions records its command line; reports written before it did get the
        # README's command.
        "command": report["setup"].get("command", "python -m training.eval_directions "
                                       "runs/directions/*/directions.safetensors"),
        "setup": report["setup"],
        **{name: row for name, row in report["results"].items()
           if name == "impl2" or name.startswith(("oracle", "true relightings", "fitted"))}}
    results.mkdir(parents=True, exist_ok=True)
    for name in ("eval.json", "eval.md"):
        _copy(evaluation / name, results / name)
    for name in RUNS:
        for file in RUN_FILES:
            _copy(runs / name / file, results / f"{name}_{file}")
    _copy(runs / "impl2" / "directions.safetensors", assets / "directions.safetensors")
    write_json_atomic(assets / "directions.json", meta)
    print(f"bundled {runs / 'impl2'} into {assets}; results in {results}")
    return meta


if __name__ == "__main__":
    main()
