"""The ``physlit-aug`` command (also ``python -m physlit_aug``).

Each sub-command parses its arguments and calls one library function; the work lives in the
library so it can be tested and scripted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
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


def _severity(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 5:
        raise argparse.ArgumentTypeError(f"severity must be in 1..5, got {text}")
    return value


def _cmd_relight(args: argparse.Namespace) -> int:
    from physlit_aug.files import relight_files
    from physlit_aug.transforms import PhysicsRelight

    transform = PhysicsRelight(severity=args.severity, seed=args.seed, depth=args.depth,
                               intrinsics=args.intrinsics, fov_deg=args.fov,
                               shadows=not args.no_shadows)
    written = 0
    try:
        for _ in relight_files(args.inputs, args.out, variants=args.variants,
                               severity=args.severity, seed=args.seed, transform=transform,
                               progress=not args.quiet):
            written += 1
    except KeyboardInterrupt:
        print(f"interrupted after {written} new images; finished files are complete, rerun the "
              "same command to continue", file=sys.stderr)
        return 130
    print(f"{written} relit images written to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from physlit_aug import __version__

    parser = argparse.ArgumentParser(
        prog="physlit-aug",
        description="Physically based relighting augmentation: same scene, new light.",
    )
    parser.add_argument("--version", action="version", version=f"physlit-aug {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="render procedural rooms and relight them (PNG grid)")
    demo.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    demo.add_argument("--rooms", type=_positive_int, default=4, help="rows of the grid")
    demo.add_argument("--lightings", type=_positive_int, default=4, help="relit columns")
    demo.add_argument("--size", type=_positive_int, default=192, help="image side in pixels")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--images", nargs="*", type=Path, default=None,
                      help="your own images for the estimated-geometry grid")
    demo.add_argument("--no-estimated", action="store_true",
                      help="only the ground-truth grid (no scene estimation)")
    demo.set_defaults(run=_cmd_demo)

    relight = commands.add_parser("relight", help="relight image files (PNG out, resumable)")
    relight.add_argument("inputs", nargs="+", help="image files and/or folders")
    relight.add_argument("--out", required=True, help="output folder")
    relight.add_argument("--variants", type=_positive_int, default=4, help="copies per image")
    relight.add_argument("--severity", type=_severity, default=3, help="1..5")
    relight.add_argument("--seed", type=int, default=0)
    relight.add_argument("--depth", default=None,
                         help="depth estimator: 'bundled' (default), 'midas:DIR', 'hf:DIR'")
    relight.add_argument("--intrinsics", default=None, help="decomposer name (default: bundled)")
    relight.add_argument("--fov", type=float, default=None, help="horizontal field of view, deg")
    relight.add_argument("--no-shadows", action="store_true")
    relight.add_argument("--quiet", action="store_true", help="no progress bar")
    relight.set_defaults(run=_cmd_relight)

    scenes = commands.add_parser("scenes", help="procedural scenes with exact ground truth")
    scene_commands = scenes.add_subparsers(dest="scenes_command", required=True)
    export = scene_commands.add_parser("export", help="write PNG previews + npz shards")
    export.add_argument("--n", type=_positive_int, required=True, help="number of scenes")
    export.add_argument("--size", type=_positive_int, default=128, help="image side in pixels")
    export.add_argument("--out", required=True, help="output folder")
    export.add_argument("--seed", type=int, default=0, help="seed of scene 0")
    export.add_argument("--shard-size", type=_positive_int, default=64)
    export.add_argument("--no-shadows", action="store_true", help="skip shadow rays")
    export.add_argument("--quiet", action="store_true", help="no progress bar")
    export.set_defaults(run=_cmd_scenes_export)

    from physlit_aug.bench.cli import add_bench_parser

    add_bench_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
