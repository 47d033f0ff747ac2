"""The ``physlit-aug`` command (also ``python -m physlit_aug``).

Each sub-command parses its arguments and calls one library function; the work lives in the
library so it can be tested and scripted.

Exit codes: 0 when everything was done, :data:`EXIT_FAILED` when some files failed (each named
with its reason on stderr, the others done), :data:`EXIT_USAGE` for a user error (one
``error:`` line on stderr, no traceback), :data:`EXIT_INTERRUPTED` after Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from physlit_aug.cli_common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    HelpFormatter,
    add_estimator_arguments,
    add_file_job_arguments,
    positive_int,
    report_error,
    report_failure,
    torch_device,
    user_errors,
)
from physlit_aug.lighting.severity import SEVERITY_SCALE_VERSION, SEVERITY_SCALES


def _severity(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 5:
        raise argparse.ArgumentTypeError(f"severity must be in 1..5, got {text}")
    return value


def _cmd_demo(args: argparse.Namespace) -> int:
    from physlit_aug.demo import run_demo, run_estimated_demo

    path = run_demo(out=Path(args.out), n_rooms=args.rooms, n_lightings=args.lightings,
                    size=args.size, seed=args.seed)
    print(f"demo grid (ground-truth geometry) written to {path}")
    if not args.no_estimated:
        estimated = run_estimated_demo(out=Path(args.out), images=args.images, seed=args.seed)
        if estimated is not None:
            print(f"demo grid (estimated geometry) written to {estimated}")
    return 0


def _cmd_scenes_export(args: argparse.Namespace) -> int:
    from physlit_aug.scenes.export import export_scenes

    manifest = export_scenes(n=args.n, size=args.size, out=Path(args.out), seed=args.seed,
                             shard_size=args.shard_size, shadows=not args.no_shadows,
                             progress=not args.quiet)
    print(f"scenes exported; manifest at {manifest}")
    return 0


def _cmd_relight(args: argparse.Namespace) -> int:
    from physlit_aug.files import RunSummary, iter_relight, shard_from_env
    from physlit_aug.transforms import PhysicsRelight

    shard = args.shard if args.shard is not None else shard_from_env()
    transform = PhysicsRelight(severity=args.severity, seed=args.seed, depth=args.depth,
                               intrinsics=args.intrinsics, fov_deg=args.fov,
                               shadows=not args.no_shadows, max_side=args.max_side,
                               severity_scale=args.severity_scale)
    summary = RunSummary()
    try:
        for step in iter_relight(args.inputs, args.out, variants=args.variants,
                                 seed=args.seed, transform=transform, shard=shard,
                                 strict=args.strict, progress=not args.quiet,
                                 device=args.device):
            summary.written += len(step.written)
            if step.error is not None:
                summary.failed.append((step.source, step.error))
                report_failure("relight", step.source, step.error)
            elif step.skipped:
                summary.skipped += 1
            else:
                summary.done += 1
    except KeyboardInterrupt:
        print(f"interrupted after {summary.written} new images; finished files are complete, "
              "rerun the same command to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    where = f" in {args.out}" + (f", shard {shard[0]}/{shard[1]}" if shard[1] > 1 else "")
    print(summary.line("relight") + where)
    if summary.failed:
        print(summary.failures("physlit-aug relight"), file=sys.stderr)
    return EXIT_FAILED if summary.failed else 0


def build_parser() -> argparse.ArgumentParser:
    from physlit_aug import __version__

    parser = argparse.ArgumentParser(
        prog="physlit-aug", formatter_class=HelpFormatter,
        description="Physically based relighting augmentation: same scene, new light.",
    )
    parser.add_argument("--version", action="version", version=f"physlit-aug {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", formatter_class=HelpFormatter,
                               help="render procedural rooms and relight them (PNG grid)")
    demo.add_argument("--out", default="demo_out", help="output folder")
    demo.add_argument("--rooms", type=positive_int, default=4, help="rows of the grid")
    demo.add_argument("--lightings", type=positive_int, default=4, help="relit columns")
    demo.add_argument("--size", type=positive_int, default=192, help="image side in pixels")
    demo.add_argument("--seed", type=int, default=0, help="seed of the rooms and draws")
    demo.add_argument("--images", nargs="*", type=Path, default=None,
                      help="your own images for the estimated-geometry grid")
    demo.add_argument("--no-estimated", action="store_true",
                      help="only the ground-truth grid (no scene estimation)")
    demo.set_defaults(run=_cmd_demo)

    relight = commands.add_parser(
        "relight", formatter_class=HelpFormatter,
        help="relight image files (PNG out, resumable; bad files reported, the rest done)",
        description="Relight image files and folders: <out>/<relative path>_v<k>.png (a non-PNG "
                    "source keeps its suffix: img.jpg -> img.jpg_v0.png). Files that cannot be "
                    "read or relit are reported and skipped; the exit code is 1 when any "
                    "failed.")
    relight.add_argument("inputs", nargs="+", help="image files and/or folders")
    relight.add_argument("--out", required=True, help="output folder (not inside an input)")
    relight.add_argument("--variants", type=positive_int, default=4, help="copies per image")
    relight.add_argument("--severity", type=_severity, default=3, help="1..5")
    relight.add_argument("--severity-scale", type=int, default=SEVERITY_SCALE_VERSION,
                         choices=sorted(SEVERITY_SCALES),
                         help="version of the severity table (the current one unless reproducing)")
    relight.add_argument("--seed", type=int, default=0, help="base seed of the draws")
    relight.add_argument("--device", type=torch_device, default="cpu",
                         help="torch device to estimate and relight on (cpu, cuda, cuda:1, ...)")
    add_estimator_arguments(relight)
    add_file_job_arguments(relight)
    relight.set_defaults(run=_cmd_relight)

    scenes = commands.add_parser("scenes", formatter_class=HelpFormatter,
                                 help="procedural scenes with exact ground truth")
    scene_commands = scenes.add_subparsers(dest="scenes_command", required=True)
    export = scene_commands.add_parser("export", formatter_class=HelpFormatter,
                                       help="write PNG previews + npz shards")
    export.add_argument("--n", type=positive_int, required=True, help="number of scenes")
    export.add_argument("--size", type=positive_int, default=128, help="image side in pixels")
    export.add_argument("--out", required=True, help="output folder")
    export.add_argument("--seed", type=int, default=0, help="seed of scene 0")
    export.add_argument("--shard-size", type=positive_int, default=64, help="scenes per shard")
    export.add_argument("--no-shadows", action="store_true", help="skip shadow rays")
    export.add_argument("--quiet", action="store_true", help="no progress bar")
    export.set_defaults(run=_cmd_scenes_export)

    from physlit_aug.bench.cli import add_bench_parser

    add_bench_parser(commands)
    return parser


def _command_name(args: argparse.Namespace) -> str:
    parts = [args.command] + [getattr(args, name) for name in ("scenes_command",
                                                              "bench_command")
                              if getattr(args, name, None)]
    return " ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    from physlit_aug.files import FileFailedError

    args = build_parser().parse_args(argv)
    command = _command_name(args)
    try:
        return int(args.run(args))
    except FileFailedError as error:  # --strict
        report_error(command, error)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except user_errors() as error:
        report_error(command, error)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
