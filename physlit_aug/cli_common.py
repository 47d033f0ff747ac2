"""What every ``physlit-aug`` sub-command shares: exit codes, the help formatter, argument
types, the scene-estimation and file-job options, and how errors and failed files are reported.
:mod:`physlit_aug.cli` and :mod:`physlit_aug.bench.cli` both build their parsers from these.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

EXIT_FAILED = 1
"""Exit code when some files failed (the others were done)."""

EXIT_USAGE = 2
"""Exit code of a user error (bad path, unknown estimator, bad option), as argparse uses."""

EXIT_INTERRUPTED = 130
"""Exit code after Ctrl-C (128 + SIGINT)."""


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows each option's default (unless it is None/False or already in the text)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        # identity, not ==: a default of 0 is shown (0 == False)
        if ("default" in text or default is None or default is argparse.SUPPRESS
                or action.option_strings == [] or isinstance(default, bool)):
            return text
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else default
        return f"{text} (default: {shown})".replace("%", "%%") if text else f"default: {shown}"


def argument_type(parse: Callable[[str], Any], name: str | None = None) -> Callable[[str], Any]:
    """Turn a parser's ValueError into argparse's usage error."""
    def convert(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    convert.__name__ = name or parse.__name__
    return convert


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def fov_deg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}") from None
    if not 1.0 <= value <= 179.0:
        raise argparse.ArgumentTypeError(f"the field of view must be in [1, 179] degrees, got "
                                         f"{text}")
    return value


def torch_device(text: str) -> str:
    """A ``--device`` that torch knows and this machine has (checked before any file)."""
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError) as error:
        raise argparse.ArgumentTypeError(f"not a torch device: {text!r} ({error})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"{text!r}: CUDA is not available on this machine")
    if device.type == "cuda" and device.index is not None and (
            device.index >= torch.cuda.device_count()):
        raise argparse.ArgumentTypeError(f"{text!r}: this machine has "
                                         f"{torch.cuda.device_count()} CUDA device(s)")
    return text


def user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean a user error (reported as one ``error:`` line, exit 2)."""
    from physlit_aug.estimators.base import EstimatorNotAvailableError

    return (OSError, ValueError, TypeError, ImportError, EstimatorNotAvailableError)


def report_error(command: str, error: BaseException | str) -> None:
    """``physlit-aug <command>: error: <message>`` on stderr (continuation lines kept)."""
    from physlit_aug.files import describe_error

    text = error if isinstance(error, str) else str(error)
    first, _, rest = text.partition("\n")
    first = " ".join(first.split()) or (describe_error(error) if not isinstance(error, str)
                                        else "failed")
    print(f"physlit-aug {command}: error: {first}" + (f"\n{rest}" if rest else ""),
          file=sys.stderr)


def report_failure(command: str, source: Path, reason: str) -> None:
    """One failed file, as it happens (above the progress bar)."""
    from tqdm import tqdm

    tqdm.write(f"physlit-aug {command}: failed: {source}: {reason}", file=sys.stderr)


def add_estimator_arguments(parser: argparse.ArgumentParser, max_side: int = 512) -> None:
    """``--depth``, ``--intrinsics`` (with its choices), ``--fov``, ``--max-side``,
    ``--no-shadows``: the scene-estimation options of every command that relights files."""
    from physlit_aug.estimators.base import available_decomposers, available_depth_estimators

    parser.add_argument("--depth", default=None,
                        help="depth estimator: 'bundled' (default), 'midas:DIR', 'hf:DIR' or a "
                             f"registered name ({', '.join(available_depth_estimators())})")
    parser.add_argument("--intrinsics", default=None, choices=available_decomposers(),
                        help="intrinsic decomposer (default: bundled)")
    parser.add_argument("--fov", type=fov_deg, default=None,
                        help="horizontal field of view in degrees, 1..179 (default: the "
                             "estimator's, 60)")
    parser.add_argument("--max-side", type=positive_int, default=max_side,
                        help="working resolution of the estimators (longest side, pixels)")
    parser.add_argument("--no-shadows", action="store_true", help="no cast shadows")


def add_file_job_arguments(parser: argparse.ArgumentParser) -> None:
    """``--shard``, ``--strict``, ``--quiet``: the options of every command that works through
    files."""
    from physlit_aug.files import parse_shard

    parser.add_argument("--shard", type=argument_type(parse_shard, "shard"), default=None,
                        help="i/n: handle shard i of n (default: torchrun's RANK/WORLD_SIZE, "
                             "else 0/1)")
    parser.add_argument("--strict", action="store_true",
                        help="stop at the first file that fails (default: report it, go on)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
