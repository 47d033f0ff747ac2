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
    from physlit_aug.demo import run_demo

    path = run_demo(out=Path(args.out), n_rooms=args.rooms, n_lightings=args.lightings,
                    size=args.size, seed=args.seed)
    print(f"demo grid written to {path}")
    return 0


def _cmd_scenes_export(args: argparse.Namespace) -> int:
    from physlit_aug.scenes.export import export_scenes

    manifest = export_scenes(n=args.n, size=args.size, out=Path(args.out), seed=args.seed,
                             shard_size=args.shard_size, shadows=not args.no_shadows,
                             progress=not args.quiet)
    print(f"scenes exported; manifest at {manifest}")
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
    demo.set_defaults(run=_cmd_demo)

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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
