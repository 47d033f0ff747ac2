"""The value study: does PhysicsRelight help against lighting it was not built from?

    python -m benchmarks.value_study.render --out runs/value_study   # once (resumable)
    python -m benchmarks.value_study.run --out runs/value_study      # 14 min on 2 shared cores

Images come from Mitsuba 3, an independent path tracer (not the library's renderer, whose image
formation is the transform's own model). The same scenes and labels are rendered under one
training lighting family (warm-white lamps) and four unseen test families (sun and sky,
coloured lamps, a single dim lamp at night, a grazing side lamp). Two tasks on the same images:

* global: the colour class of the central object (4 classes; albedo hue, lightness varies);
* dense: per-pixel shape classes (floor/wall, sphere, cube, cylinder), mean IoU.

Every arm trains the same small CNN (classifier) or tiny U-Net (segmenter) with several seeds;
see :data:`benchmarks.value_study.arms.ARMS`. The models after a short and after the full
training are evaluated on the true shift and on synthetic test-time shifts of the clean test set
(the library's relit benchmark, ImageNet-C brightness, albumentations lighting): over all
models, the Spearman rank correlation between each synthetic set and the true shift says which
benchmark predicts real lighting robustness. Results: ``benchmarks/results/value_study.{md,json}``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from benchmarks.value_study.arms import (
    ARCHITECTURES,
    ARMS,
    TinyUNet,
    make_augment,
    max_pool_classifier,
    small_classifier,
)
from benchmarks.value_study.data import (
    BENCH_SEVERITIES,
    BRIGHTNESS_LEVELS,
    PHYSICS_SEVERITY,
    StudyData,
    load_data,
)
from benchmarks.value_study.scenes import ALBEDO_CLASSES, SHAPES, TEST_FAMILIES, TRAIN_FAMILY
from physlit_aug.bench.agreement import spearman as agreement_spearman
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION
from physlit_aug.transforms import RELIGHT_MODEL_VERSION

ROOT = Path(__file__).resolve().parents[2]
RESULTS_DIR = ROOT / "benchmarks" / "results"
RESULTS_NAME = "value_study"
TASKS = ("colour", "segmentation")
SEG_CLASSES = 1 + len(SHAPES)


@dataclass(frozen=True)
class Config:
    epochs: int = 30
    short_epochs: int = 5
    """The models after this many epochs are the 'short training' models of the correlation."""
    short_seeds: int = 1
    """Runs of the first this many seeds are also evaluated after ``short_epochs`` (every test
    set is a pass over the test scenes: the evaluations cost as much as the training)."""
    physics_severity: int = PHYSICS_SEVERITY
    """Severity of the relit variants the PhysicsRelight arms train on."""
    batch_size: int = 16
    learning_rate: float = 1e-2
    weight_decay: float = 1e-4
    seeds: tuple[int, ...] = (0, 1, 2)
    arms: tuple[str, ...] = ARMS
    tasks: tuple[str, ...] = TASKS
    train_limit: int | None = None
    test_limit: int | None = None
    test_split: str = "test"
    """``"second"``: the confirmation scenes, which no setting was chosen on."""
    architecture: str = "small"
    """The models' family (:data:`~benchmarks.value_study.arms.ARCHITECTURES`)."""

    def __post_init__(self) -> None:
        if not 1 <= self.short_epochs <= self.epochs:
            raise ValueError(f"short_epochs must be in 1..epochs, got {self.short_epochs}")
        bad = [a for a in self.arms if a not in ARMS]
        if bad or not self.arms:
            raise ValueError(f"arms must be a non-empty subset of {ARMS}, got {self.arms}")
        if [t for t in self.tasks if t not in TASKS] or not self.tasks:
            raise ValueError(f"tasks must be a non-empty subset of {TASKS}, got {self.tasks}")
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed")
        if self.physics_severity not in range(1, 6):
            raise ValueError(f"physics_severity must be in 1..5, got {self.physics_severity}")
        if self.short_seeds < 0:
            raise ValueError(f"short_seeds must be >= 0, got {self.short_seeds}")
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {ARCHITECTURES}, got "
                             f"{self.architecture!r}")


def make_model(task: str, architecture: str = "small") -> nn.Module:
    """The task's model in one of :data:`~benchmarks.value_study.arms.ARCHITECTURES`."""
    wide = architecture == "wide"
    if task == "colour":
        return (max_pool_classifier if wide else small_classifier)(len(ALBEDO_CLASSES))
    return TinyUNet(SEG_CLASSES, wide=wide)


def task_labels(task: str, split: Any) -> Tensor:
    return split.albedo_class if task == "colour" else split.segmentation


@torch.no_grad()
def score(model: nn.Module, task: str, images: Tensor, labels: Tensor,
          batch_size: int = 128) -> float:
    """Accuracy (colour) or mean IoU over the classes (segmentation) of a whole set."""
    model.eval()
    if task == "colour":
        correct = 0
        for start in range(0, len(labels), batch_size):
            logits = model(images[start:start + batch_size].float() / 255.0)
            correct += int((logits.argmax(1) == labels[start:start + batch_size]).sum())
        return correct / len(labels)
    confusion = torch.zeros(SEG_CLASSES, SEG_CLASSES, dtype=torch.long)
    for start in range(0, len(labels), batch_size):
        predicted = model(images[start:start + batch_size].float() / 255.0).argmax(1)
        truth = labels[start:start + batch_size]
        confusion += torch.bincount((truth * SEG_CLASSES + predicted).flatten(),
                                    minlength=SEG_CLASSES ** 2).reshape(SEG_CLASSES, SEG_CLASSES)
    intersection = confusion.diag().double()
    union = confusion.sum(0).double() + confusion.sum(1).double() - intersection
    return float((intersection / union.clamp_min(1)).mean())


def evaluate_sets(model: nn.Module, task: str, data: StudyData) -> dict[str, float]:
    """The score on every test set, with the group means."""
    labels = task_labels(task, data.test)
    sets = {"clean": data.test.images[TRAIN_FAMILY],
            **{f: data.test.images[f] for f in TEST_FAMILIES}, **data.test_sets}
    run = {name: score(model, task, images, labels) for name, images in sets.items()}
    run["shift mean"] = float(np.mean([run[f] for f in TEST_FAMILIES]))
    for group in ("relit", "brightness"):
        values = [v for k, v in run.items() if k.startswith(f"{group} s")]
        if values:
            run[f"{group} mean"] = float(np.mean(values))
    return run


def train(task: str, arm: str, data: StudyData, config: Config, seed: int,
          on_epoch: Callable[[int, nn.Module], None]) -> None:
    """Train the task's model in one arm (AdamW, one-cycle, flips); ``on_epoch(epoch, model)``
    after every epoch."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    augment = make_augment(arm, data.train.images, data.variants, seed)
    labels = task_labels(task, data.train)
    model = make_model(task, config.architecture)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    weight = None
    if task == "segmentation":  # the floor and wall cover ~80% of the pixels
        frequency = torch.bincount(labels.flatten(), minlength=SEG_CLASSES).double()
        weight = (frequency.sum() / frequency.clamp_min(1)).sqrt().float()
        weight = weight / weight.mean()
    steps = math.ceil(len(labels) / config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate,
                                                   total_steps=config.epochs * steps)
    for epoch in range(1, config.epochs + 1):
        model.train()
        order = torch.randperm(len(labels), generator=generator)
        for start in range(0, len(labels), config.batch_size):
            indices = order[start:start + config.batch_size]
            batch, target = augment(indices, generator), labels[indices]
            flip = torch.rand(len(indices), generator=generator) < 0.5
            batch = torch.where(flip[:, None, None, None], batch.flip(-1), batch)
            if task == "segmentation":
                target = torch.where(flip[:, None, None], target.flip(-1), target)
            loss = nn.functional.cross_entropy(model(batch), target, weight=weight)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
        on_epoch(epoch, model)


def summarise(runs: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    out = {}
    for name in runs[0]:
        values = np.array([run[name] for run in runs])
        out[name] = {"mean": float(values.mean()),
                     "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0}
    return out


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (:func:`physlit_aug.bench.agreement.spearman`); NaN when
    either side is constant (no ranking to compare), as the results' JSON records it."""
    value = agreement_spearman(x, y)
    return float("nan") if value is None else value


BENCHMARKS = {"relit mean": "physlit-aug bench build copies (severities 1-5, mean)",
              "brightness mean": "ImageNet-C brightness (severities 1-5, mean)",
              "albumentations": "albumentations lighting transforms on the test set",
              "clean": "the clean test set itself (no shift)"}


def correlations(models: list[dict[str, Any]], extra: Sequence[str] = ()
                 ) -> dict[str, dict[str, Any]]:
    """Spearman rank correlation, over models, of each benchmark's score with the true shift's
    (all models, and without the upper bound, which trained on the shift); ``extra``: more
    score names to rank (sets scored by :func:`rescore`).

    ``"<benchmark> drop"`` ranks the drops from the clean score instead (benchmark - clean
    against shift - clean): whether the benchmark sees robustness beyond what clean accuracy
    already tells.
    """
    out: dict[str, dict[str, Any]] = {}
    for subset, keep in (("all models", lambda m: True),
                         ("without upper_bound", lambda m: m["arm"] != "upper_bound")):
        chosen = [m for m in models if keep(m)]
        truth = [m["scores"]["shift mean"] for m in chosen]
        clean = [m["scores"]["clean"] for m in chosen]
        drop = [t - c for t, c in zip(truth, clean, strict=True)]
        names = [n for n in (*BENCHMARKS, *extra) if n in chosen[0]["scores"]]
        out[subset] = {"models": len(chosen), **{
            name: spearman([m["scores"][name] for m in chosen], truth) for name in names}}
        out[subset].update({f"{name} drop": spearman(
            [m["scores"][name] - c for m, c in zip(chosen, clean, strict=True)], drop)
            for name in names if name != "clean"})
    return out


def machine() -> dict[str, Any]:
    """The machine the study ran on (CPU model, cores, threads, versions)."""
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cpu_count": os.cpu_count(), "threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__,
            "platform": platform.platform()}


def provenance(root: Path | None) -> dict[str, Any]:
    """The code's git commit (and whether the library had uncommitted changes) and the render
    settings the images were made with."""
    import subprocess

    out: dict[str, Any] = {}
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, text=True,
                                       capture_output=True, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "physlit_aug", "benchmarks"],
                                cwd=ROOT, text=True, capture_output=True, check=True).stdout
        out["uncommitted"] = sorted(line[3:] for line in status.splitlines())
    except (OSError, subprocess.CalledProcessError):
        out["commit"] = None
    settings = None if root is None else root / "render_settings.json"
    if settings is not None and settings.exists():
        out["render_settings"] = json.loads(settings.read_text())
    return out


def journal_key(config: Config, data: StudyData) -> str:
    """What a finished run depends on: the training and evaluation settings (not the arm, seed
    or task lists, which only pick runs), the data, the relight's image formation and the
    severity scale."""
    settings = {k: v for k, v in asdict(config).items() if k not in ("seeds", "arms", "tasks")}
    if settings["architecture"] == "small":  # journals written before there was a choice
        del settings["architecture"]
    text = json.dumps([settings, data.train.seeds, data.test.seeds, data.info.get("estimator"),
                       sorted(data.test_sets), RELIGHT_MODEL_VERSION,
                       SEVERITY_SCALE_VERSION])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def read_journal(path: Path | None) -> dict[tuple[str, str, int], dict[str, Any]]:
    """Finished runs of an earlier, interrupted call (one JSON line each; a torn last line is
    ignored)."""
    done: dict[tuple[str, str, int], dict[str, Any]] = {}
    if path is None or not path.exists():
        return done
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        done[(record["task"], record["arm"], int(record["seed"]))] = record
    return done


def run_study(config: Config, root: Path | None, log: Callable[[str], None] = print,
              data: StudyData | None = None, command: str = "") -> dict[str, Any]:
    """Train every (seed, task, arm) run, evaluate it after the short and the full training,
    and summarise. With ``root``, finished runs are journalled under ``root/journal-<key>.jsonl``
    and a rerun with the same settings continues after the last finished one."""
    start_all = time.perf_counter()
    if data is None:
        if root is None:
            raise ValueError("run_study needs the render folder (root) or the data")
        data = load_data(root, config.train_limit, config.test_limit, log=log,
                         severity=config.physics_severity, test_split=config.test_split)
    key = journal_key(config, data)
    journal = None if root is None else root / f"journal-{key}.jsonl"
    models_dir = None if root is None else root / f"models-{key}"
    done = read_journal(journal)
    if done:
        log(f"{len(done)} finished runs read from {journal}")
    records: list[dict[str, Any]] = []
    for seed in config.seeds:  # seeds outermost: a cut-short study still has every arm
        for task in config.tasks:
            for arm in config.arms:
                record = done.get((task, arm, seed))
                if record is None:
                    record = train_and_evaluate(task, arm, data, config, seed, models_dir)
                    if journal is not None:
                        journal.parent.mkdir(parents=True, exist_ok=True)
                        with journal.open("a", encoding="utf-8") as handle:
                            handle.write(json.dumps(record) + "\n")
                records.append(record)
                final = record["scores"][str(config.epochs)]
                log(f"{task} seed {seed} {arm:>22s}: clean {final['clean']:.3f} shift "
                    f"{final['shift mean']:.3f} relit {final.get('relit mean', float('nan')):.3f}"
                    f" ({record['train_time_s']:.0f} s)")
    per_seed = {t: {a: [r["scores"][str(config.epochs)] for r in records
                        if r["task"] == t and r["arm"] == a] for a in config.arms}
                for t in config.tasks}
    models = {t: [{"arm": r["arm"], "seed": r["seed"], "epochs": int(e), "scores": scores}
                  for r in records if r["task"] == t for e, scores in r["scores"].items()]
              for t in config.tasks}
    train_time = {t: {a: [r["train_time_s"] for r in records if r["task"] == t and r["arm"] == a]
                      for a in config.arms} for t in config.tasks}
    return {
        "study": "value study: Mitsuba 3 path-traced scenes, one training lighting family, "
                 "four unseen test families",
        "command": command,
        "config": asdict(config),
        "train_family": TRAIN_FAMILY,
        "test_families": list(TEST_FAMILIES),
        "tasks": {"colour": f"colour class of the central object {ALBEDO_CLASSES}, accuracy",
                  "segmentation": f"per-pixel classes (floor/wall, {', '.join(SHAPES)}), mIoU"},
        "physics": {"severity": config.physics_severity, "bench_severities": list(BENCH_SEVERITIES),
                    "brightness_levels": list(BRIGHTNESS_LEVELS)},
        "data": data.info,
        "per_seed": per_seed,
        "summary": {t: {a: summarise(r) for a, r in arms.items() if r}
                    for t, arms in per_seed.items()},
        "models": models,
        "correlation": {t: correlations(m) for t, m in models.items()},
        "train_time_s": {t: {a: float(np.mean(v)) for a, v in arms.items() if v}
                         for t, arms in train_time.items()},
        "total_time_s": time.perf_counter() - start_all,
        "resumed_runs": len(done),
        "machine": machine(),
        "provenance": provenance(root),
    }


def model_path(folder: Path, task: str, arm: str, seed: int, epochs: int) -> Path:
    """Where a run's model after ``epochs`` epochs is kept (:func:`run_study` with a root)."""
    return folder / f"{task}-{arm}-seed{seed}-epochs{epochs}.safetensors"


def save_model(model: nn.Module, path: Path) -> None:
    """``model``'s weights as safetensors, written whole or not at all."""
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()},
              str(temporary))
    os.replace(temporary, path)


def load_model(path: Path, task: str, architecture: str = "small") -> nn.Module:
    """A model kept by :func:`save_model` (a clear error when it is missing)."""
    from safetensors.torch import load_file

    if not path.exists():
        raise FileNotFoundError(f"no kept model at {path} (the study that trained it ran "
                                f"before models were kept, or with other settings)")
    model = make_model(task, architecture)
    model.load_state_dict(load_file(str(path)))
    return model.eval()


def train_and_evaluate(task: str, arm: str, data: StudyData, config: Config,
                       seed: int, models_dir: Path | None = None) -> dict[str, Any]:
    """One run: its scores on every test set after the short and the full training, and its
    training time (evaluation excluded); with ``models_dir`` the evaluated models are kept
    there (:func:`model_path`), so that new test sets can score them later (:func:`rescore`)."""
    start = time.perf_counter()
    evaluated = 0.0
    scores: dict[str, dict[str, float]] = {}

    wanted = {config.epochs}
    if seed in config.seeds[:config.short_seeds]:
        wanted.add(config.short_epochs)

    def on_epoch(epoch: int, model: nn.Module) -> None:
        nonlocal evaluated
        if epoch in wanted:
            begin = time.perf_counter()
            scores[str(epoch)] = evaluate_sets(model, task, data)
            if models_dir is not None:
                save_model(model, model_path(models_dir, task, arm, seed, epoch))
            evaluated += time.perf_counter() - begin

    train(task, arm, data, config, seed, on_epoch)
    return {"task": task, "arm": arm, "seed": seed, "scores": scores,
            "train_time_s": time.perf_counter() - start - evaluated, "eval_time_s": evaluated}


def rescore(results: dict[str, Any], root: Path, sets: dict[str, Tensor],
            data: StudyData) -> dict[str, Any]:
    """``results`` (of :func:`run_study` with ``root``) with every kept model also scored on
    ``sets`` (name -> uint8 images of the test scenes, in the test set's order), and the
    correlations recomputed with them: a new synthetic benchmark is ranked against the true
    shift without training again."""
    config = Config(**{k: tuple(v) if isinstance(v, list) else v
                       for k, v in results["config"].items()})
    folder = root / f"models-{journal_key(config, data)}"
    models = {}
    for task, entries in results["models"].items():
        labels = task_labels(task, data.test)
        updated = []
        for entry in entries:
            model = load_model(model_path(folder, task, entry["arm"], entry["seed"],
                                          entry["epochs"]), task, config.architecture)
            extra = {name: score(model, task, images, labels) for name, images in sets.items()}
            updated.append({**entry, "scores": {**entry["scores"], **extra}})
        models[task] = updated
    correlation = {t: correlations(m, extra=sorted(sets)) for t, m in models.items()}
    return {**results, "models": models, "correlation": correlation,
            "rescored_sets": sorted(sets)}


def markdown(results: dict[str, Any]) -> str:
    """The results as markdown tables (mean ± std over seeds, best per column in bold)."""
    families = ["clean", *results["test_families"], "shift mean"]
    synthetic = ["relit mean", "brightness mean", "albumentations"]
    seeds = len(results["config"]["seeds"])
    lines = ["# Value study: PhysicsRelight against lighting it was not built from", "",
             f"Command: `{results['command']}`", "",
             f"Images: Mitsuba 3 path traces (independent of the library's renderer), "
             f"{results['data'].get('train_scenes')} training scenes under "
             f"`{results['train_family']}` only, {results['data'].get('test_scenes')} held-out "
             f"test scenes (split `{results['data'].get('test_split', 'test')}`) under "
             f"`{results['train_family']}` (clean) and the unseen families "
             f"{', '.join(f'`{f}`' for f in results['test_families'])}. Mean ± std over {seeds} "
             f"seeds, {results['config']['epochs']} epochs.", ""]
    host, origin = results.get("machine", {}), results.get("provenance", {})
    if host:
        render = origin.get("render_settings", {})
        lines += [f"Machine: {host.get('cpu')}, {host.get('cpu_count')} cores shared with other "
                  f"jobs, {host.get('threads')} torch thread, torch {host.get('torch')}; code at "
                  f"commit `{str(origin.get('commit'))[:10]}`. Renders: Mitsuba "
                  f"`{render.get('variant')}`, {render.get('size')} px, {render.get('spp')} spp "
                  f"(night {render.get('night_spp')}). Derived data (relit variants, relit "
                  "benchmark): " + ", ".join(f"{k} {v:.0f} s" for k, v in results["data"].get(
                      "timings_s", {}).items()) + ".", ""]
    for task, summary in results["summary"].items():
        metric = "accuracy" if task == "colour" else "mean IoU"
        lines += [f"## {task} ({results['tasks'][task]})", "",
                  f"True shift ({metric}):", "",
                  "| arm | " + " | ".join(families) + " |", "|---|" + "---|" * len(families)]
        for arm, table in summary.items():
            cells = []
            for name in families:
                best = max(s[name]["mean"] for a, s in summary.items() if a != "upper_bound")
                text = f"{table[name]['mean']:.3f} ± {table[name]['std']:.3f}"
                bold = arm != "upper_bound" and table[name]["mean"] == best
                cells.append(f"**{text}**" if bold else text)
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")
        if "none" in summary:
            lines += ["", "Difference to `none` (points; seed std of `none` on the shift mean: "
                      f"{100 * summary['none']['shift mean']['std']:.1f}):", "",
                      "| arm | clean | " + " | ".join(results["test_families"])
                      + " | shift mean |", "|---|" + "---|" * (len(families))]
            for arm, table in summary.items():
                if arm != "none":
                    deltas = [100 * (table[n]["mean"] - summary["none"][n]["mean"])
                              for n in families]
                    lines.append(f"| {arm} | " + " | ".join(f"{d:+.1f}" for d in deltas) + " |")
        names = [n for n in synthetic if n in next(iter(summary.values()))]
        lines += ["", f"Synthetic shifts of the clean test set ({metric}):", "",
                  "| arm | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        lines += [f"| {arm} | " + " | ".join(f"{t[n]['mean']:.3f} ± {t[n]['std']:.3f}"
                                            for n in names) + " |"
                  for arm, t in summary.items()]
        corr = results["correlation"][task]
        config = results["config"]
        lines += ["", "Does the synthetic set rank models like the true shift does? Spearman "
                  "rank correlation with the true shift mean, over models (every arm and seed "
                  f"after {config['epochs']} epochs, and the first {config['short_seeds']} "
                  f"seed(s) after {config['short_epochs']}):", "",
                  "| benchmark | " + " | ".join(f"{k} ({v['models']})" for k, v in corr.items())
                  + " |", "|---|" + "---|" * len(corr)]
        for name, text in BENCHMARKS.items():
            if name in next(iter(corr.values())):
                lines.append(f"| {text} | " + " | ".join(f"{v[name]:.2f}" for v in corr.values())
                             + " |")
        for name, text in BENCHMARKS.items():
            if f"{name} drop" in next(iter(corr.values())):
                lines.append(f"| {text}, drop from clean vs the shift's drop | " + " | ".join(
                    f"{v[name + ' drop']:.2f}" for v in corr.values()) + " |")
        lines.append("")
    times = results["train_time_s"]
    lines += ["Training time per run (s, under shared load): " + "; ".join(
        f"{task}: " + ", ".join(f"{a} {t:.0f}" for a, t in arms.items())
        for task, arms in times.items()) + f". Total {results['total_time_s']:.0f} s.", ""]
    return "\n".join(lines)


def write_outputs(results: dict[str, Any], out: Path, results_dir: Path | None,
                  name: str = RESULTS_NAME) -> list[Path]:
    written = []
    for folder in [out] + ([results_dir] if results_dir is not None else []):
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{name}.json"
        temporary = path.with_name(path.name + ".tmp")
        temporary.write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
        os.replace(temporary, path)
        (folder / f"{name}.md").write_text(markdown(results), encoding="utf-8")
        written += [path, folder / f"{name}.md"]
    return written


def pooled_correlations(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The Spearman correlations over the models of several studies on the same test scenes
    (for instance two training lengths): more models, of more different robustness."""
    tests = {json.dumps([r["data"].get("test_scenes"), r["data"].get("test_split", "test"),
                         r["test_families"]]) for r in results}
    if len(tests) != 1:
        raise ValueError("pooled studies must share the test scenes and families")
    tasks = sorted(set.intersection(*(set(r["models"]) for r in results)))
    return {"sources": [r["command"] for r in results],
            "correlation": {t: correlations([m for r in results for m in r["models"][t]])
                            for t in tasks}}


def pooled_markdown(pooled: dict[str, Any]) -> str:
    lines = ["Spearman rank correlation with the true shift mean over the models of "
             + " and ".join(f"`{c}`" for c in pooled["sources"]) + ":", ""]
    for task, corr in pooled["correlation"].items():
        lines += [f"{task}:", "", "| benchmark | " + " | ".join(
            f"{k} ({v['models']})" for k, v in corr.items()) + " |",
            "|---|" + "---|" * len(corr)]
        for name, text in BENCHMARKS.items():
            for key, label in ((name, text), (f"{name} drop", f"{text}, drops from clean")):
                if key in next(iter(corr.values())):
                    lines.append(f"| {label} | " + " | ".join(f"{v[key]:.2f}"
                                                             for v in corr.values()) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/value_study"),
                        help="the render command's folder (renders, caches, outputs)")
    parser.add_argument("--epochs", type=int, default=Config.epochs)
    parser.add_argument("--short-epochs", type=int, default=Config.short_epochs)
    parser.add_argument("--short-seeds", type=int, default=Config.short_seeds,
                        help="how many seeds' runs are also evaluated after --short-epochs")
    parser.add_argument("--seeds", type=int, default=len(Config.seeds))
    parser.add_argument("--physics-severity", type=int, default=PHYSICS_SEVERITY,
                        choices=range(1, 6), help="severity of the PhysicsRelight arms' variants")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    parser.add_argument("--pool", type=Path, nargs="+", default=None, metavar="RESULTS_JSON",
                        help="train nothing: the Spearman correlations over the models of "
                             "these results files together (written as NAME_pooled.md/json)")
    parser.add_argument("--test-split", choices=("test", "second"), default="test",
                        help="second: the confirmation scenes (render --second)")
    parser.add_argument("--architecture", choices=ARCHITECTURES, default="small",
                        help="the models' family (wide: GroupNorm, max pooling, wider U-Net)")
    parser.add_argument("--train-limit", type=int, default=None)
    parser.add_argument("--test-limit", type=int, default=None)
    parser.add_argument("--results-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument("--name", default=RESULTS_NAME,
                        help="file name of the outputs (NAME.json, NAME.md)")
    parser.add_argument("--no-results", action="store_true",
                        help="write only under --out, not the committed results")
    args = parser.parse_args(argv)
    if args.pool is not None:
        pooled = pooled_correlations([json.loads(p.read_text()) for p in args.pool])
        folder = args.out if args.no_results else args.results_dir
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{args.name}_pooled.json").write_text(json.dumps(pooled, indent=1) + "\n")
        (folder / f"{args.name}_pooled.md").write_text(pooled_markdown(pooled))
        print(pooled_markdown(pooled))
        return pooled
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    config = Config(epochs=args.epochs, short_epochs=min(args.short_epochs, args.epochs),
                    short_seeds=args.short_seeds, physics_severity=args.physics_severity,
                    seeds=tuple(range(args.seeds)), arms=tuple(args.arms),
                    tasks=tuple(args.tasks), train_limit=args.train_limit,
                    test_limit=args.test_limit, test_split=args.test_split,
                    architecture=args.architecture)
    command = "python -m benchmarks.value_study.run " + " ".join(shlex.quote(a) for a in argv)
    results = run_study(config, args.out, command=command.strip())
    for path in write_outputs(results, args.out, None if args.no_results else args.results_dir,
                              args.name):
        print(f"wrote {path}")
    print(markdown(results))
    return results


if __name__ == "__main__":
    main()

