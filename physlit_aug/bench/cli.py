"""The ``physlit-aug bench`` sub-commands (``build``, ``eval`` and ``agree``), added to the main
parser by :func:`add_bench_parser`. Each parses its arguments and calls one library function."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from physlit_aug.bench.build import SEVERITIES, parse_severities
from physlit_aug.bench.evaluate import IMAGENET_MEAN, IMAGENET_STD
from physlit_aug.cli_common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    HelpFormatter,
    add_estimator_arguments,
    add_file_job_arguments,
    argument_type,
    positive_int,
    report_error,
    report_failure,
    torch_device,
    user_errors,
)
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION, SEVERITY_SCALES

__all__ = ["EXIT_INTERRUPTED", "EXIT_USAGE", "add_bench_parser"]

_argument_type = argument_type


def _user_errors() -> tuple[type[BaseException], ...]:
    return user_errors()


def _cmd_bench_build(args: argparse.Namespace) -> int:
    from physlit_aug.bench.build import iter_relit_set
    from physlit_aug.files import RunSummary, shard_from_env
    from physlit_aug.transforms import PhysicsRelight

    summary = RunSummary()
    sources: dict[Path, bool] = {}  # source -> fully skipped so far
    try:
        shard = args.shard if args.shard is not None else shard_from_env()
        transform = PhysicsRelight(seed=args.seed, depth=args.depth, intrinsics=args.intrinsics,
                                   fov_deg=args.fov, shadows=not args.no_shadows,
                                   max_side=args.max_side, severity_scale=args.severity_scale)
        for step in iter_relit_set(args.src, args.out, severities=args.severities,
                                   seed=args.seed, transform=transform, shard=shard,
                                   progress=not args.quiet, strict=args.strict):
            summary.written += step.written
            source = step.source if step.source is not None else step.output
            if step.error is not None:
                summary.failed.append((source, step.error))
                report_failure("bench build", source, step.error)
                sources.pop(source, None)
                continue
            sources[source] = sources.get(source, True) and step.skipped
    except KeyboardInterrupt:
        print(f"interrupted after {summary.written} new images; finished files and manifest "
              "lines are complete, rerun the same command to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    except user_errors() as error:
        report_error("bench build", error)
        return EXIT_USAGE
    summary.skipped = sum(sources.values())
    summary.done = len(sources) - summary.skipped
    print(summary.line("bench build") + f" in {args.out}, shard {shard[0]}/{shard[1]}")
    if summary.failed:
        print(summary.failures("physlit-aug bench build"), file=sys.stderr)
    return EXIT_FAILED if summary.failed else 0


def _cmd_bench_eval(args: argparse.Namespace) -> int:
    from physlit_aug.bench.evaluate import (
        Preprocess,
        benchmark_classes,
        evaluate,
        load_model,
        model_info,
        plot_report,
        save_report_json,
    )

    try:
        classes = benchmark_classes(args.data, args.clean, args.severities)
        model = load_model(args.model, args.weights, num_classes=len(classes))
        preprocess = Preprocess(size=args.size, resize=args.resize, mean=tuple(args.mean),
                                std=tuple(args.std))
        report = evaluate(model, args.data, clean=args.clean, severities=args.severities,
                          classes=classes, batch_size=args.batch_size, device=args.device,
                          preprocess=preprocess, num_workers=args.workers,
                          progress=not args.quiet, info=model_info(args.model, args.weights),
                          true_shift=args.true_shift)
        json_path = save_report_json(report, args.out)
        print(f"report written to {json_path}")
        if not args.no_plot:
            plot_path = args.plot if args.plot is not None else Path(args.out).with_suffix(".png")
            plot_report(report, plot_path)
            print(f"plot written to {plot_path}")
    except _user_errors() as error:
        report_error("bench eval", error)
        return EXIT_USAGE
    if report.clean is not None:
        print(f"clean: accuracy {report.clean.accuracy:.4f} ({report.clean.total} images)")
    for severity, result in report.severities.items():
        increase = report.relative_error_increase(severity)
        extra = "" if increase is None else f", relative error increase {increase:+.3f}"
        print(f"severity {severity}: accuracy {result.accuracy:.4f} ({result.total} images)"
              f"{extra}")
    mean = report.mean_relative_error_increase
    if mean is not None:
        print(f"mean relative error increase (relative mCE style): {mean:+.4f}")
    if report.true_shift is not None:
        print(f"true shift: accuracy {report.true_shift.accuracy:.4f} "
              f"({report.true_shift.total} images)")
    return 0


def _cmd_bench_agree(args: argparse.Namespace) -> int:
    from physlit_aug.bench.agreement import rank_agreement, read_report
    from physlit_aug.io import atomic_write_bytes

    try:
        result = rank_agreement([read_report(path) for path in args.reports])
        if args.out is not None:
            atomic_write_bytes(args.out, (json.dumps(result, indent=1) + "\n").encode())
    except _user_errors() as error:
        report_error("bench agree", error)
        return EXIT_USAGE

    def show(value: float | None) -> str:
        return "undefined (a side is constant)" if value is None else f"{value:+.3f}"

    print(f"{result['models']} models: Spearman of mean relit accuracy with the true shift "
          f"{show(result['spearman_accuracy'])}")
    if all(row["clean"] is not None for row in result["rows"]):
        print(f"Spearman of the drops from clean {show(result['spearman_drop'])}")
    return 0


def add_bench_parser(commands: Any) -> argparse.ArgumentParser:
    """Add ``bench`` with its ``build`` and ``eval`` sub-commands to a sub-parsers object
    (``parser.add_subparsers(...)``); each sets ``run`` to its handler. Returns the ``bench``
    parser."""
    severities = _argument_type(parse_severities)
    bench = commands.add_parser("bench", formatter_class=HelpFormatter,
                                help="relit robustness benchmarks (build, eval, agree)")
    bench_commands = bench.add_subparsers(dest="bench_command", required=True)

    build = bench_commands.add_parser(
        "build", formatter_class=HelpFormatter,
        help="relit copies of an image folder at severities 1..5, with a manifest",
        description="Relit copies of an image folder at each severity: OUT/severity_<s>/<relative "
                    "path>.png and manifest*.jsonl. Files that cannot be read or relit are "
                    "reported and skipped; the exit code is 1 when any failed.")
    build.add_argument("src", help="source image folder (ImageFolder tree)")
    build.add_argument("out", help="output folder (severity_<s>/... and manifest*.jsonl; not "
                                   "inside src)")
    build.add_argument("--severities", type=severities, default=SEVERITIES,
                       help="e.g. 1-5 or 1,3,5")
    build.add_argument("--seed", type=int, default=0, help="base seed of the draws")
    build.add_argument("--severity-scale", type=int, default=SEVERITY_SCALE_VERSION,
                       choices=sorted(SEVERITY_SCALES),
                       help="version of the severity table (a build is extended only at its own)")
    add_estimator_arguments(build)
    add_file_job_arguments(build)
    build.set_defaults(run=_cmd_bench_build)

    evaluate = bench_commands.add_parser(
        "eval", formatter_class=HelpFormatter,
        help="accuracy of a classifier per severity of a built benchmark")
    evaluate.add_argument("--model", required=True,
                          help="torchvision:NAME or python:module:function (a model factory)")
    evaluate.add_argument("--weights", default=None,
                          help="local state dict (torch.load weights_only=True; never downloads)")
    evaluate.add_argument("--data", required=True, help="the benchmark folder (bench build OUT)")
    evaluate.add_argument("--clean", default=None, help="the clean source folder")
    evaluate.add_argument("--true-shift", default=None,
                          help="the same classes under a real lighting change (for bench agree)")
    evaluate.add_argument("--out", default="report.json", help="JSON report (default report.json)")
    evaluate.add_argument("--plot", default=None, help="plot file (default: --out with .png)")
    evaluate.add_argument("--no-plot", action="store_true", help="JSON only (no matplotlib)")
    evaluate.add_argument("--severities", type=severities, default=None,
                          help="subset to evaluate (default: every severity_<s> folder)")
    evaluate.add_argument("--batch-size", type=positive_int, default=32,
                          help="images per batch")
    evaluate.add_argument("--device", type=torch_device, default="cpu", help="torch device")
    evaluate.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    evaluate.add_argument("--size", type=positive_int, default=224,
                          help="center-crop side (default 224)")
    evaluate.add_argument("--resize", type=positive_int, default=None,
                          help="shorter side before the crop (default size / 0.875)")
    evaluate.add_argument("--mean", type=float, nargs=3, default=list(IMAGENET_MEAN),
                          metavar=("R", "G", "B"), help="normalisation mean (ImageNet)")
    evaluate.add_argument("--std", type=float, nargs=3, default=list(IMAGENET_STD),
                          metavar=("R", "G", "B"), help="normalisation std (ImageNet)")
    evaluate.add_argument("--quiet", action="store_true", help="no progress bars")
    evaluate.set_defaults(run=_cmd_bench_eval)

    agree = bench_commands.add_parser(
        "agree", formatter_class=HelpFormatter,
        help="does the relit benchmark rank models as the true shift does (Spearman)",
        description="Spearman's rank correlation, over the models of the given bench eval "
                    "reports (each made with --true-shift), between the mean relit accuracy and "
                    "the accuracy under the true lighting shift, and between the drops from "
                    "clean when every report has a clean set.")
    agree.add_argument("reports", nargs="+", help="bench eval JSON reports, one per model")
    agree.add_argument("--out", default=None, help="also write the result as JSON")
    agree.set_defaults(run=_cmd_bench_agree)
    return bench
