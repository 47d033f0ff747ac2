"""What the trainers share: the device a config names, a validated config from YAML, the run's
log, and a checkpoint written atomically (a run killed while saving keeps its last complete
checkpoint).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO, Any, TypeVar

import torch

from physlit_aug.io import atomic_write
from training.config import parse_section, read_yaml

ConfigT = TypeVar("ConfigT")


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    """``name`` as a device; ``"auto"`` is CUDA device ``local_rank`` where CUDA is available
    (one per process under ``torchrun``), else the CPU."""
    if name == "auto":
        name = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def load_validated(cls: type[ConfigT], path: str | Path,
                   validate: Callable[[ConfigT], None]) -> ConfigT:
    """Read a YAML config into dataclass ``cls`` and check it with ``validate``: unknown keys,
    wrong types and bad values are :class:`~training.config.ConfigError` naming the key."""
    config = parse_section(cls, read_yaml(path))
    validate(config)
    return config


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """``torch.save`` of ``state`` to ``path``, atomically (:func:`physlit_aug.io.atomic_write`)."""
    atomic_write(path, lambda stream: torch.save(state, stream))


class RunLog:
    """Timestamped lines to stdout and ``<folder>/log.txt`` (appended, so a resumed run keeps its
    history); with ``folder=None`` (the other processes of a distributed run) it says nothing.

    Example:
        >>> log = RunLog(None)
        >>> log("nothing is written"); log.close()
    """

    def __init__(self, folder: Path | None) -> None:
        self._file: IO[str] | None = open(folder / "log.txt", "a") if folder is not None else None

    def __call__(self, message: str) -> None:
        if self._file is None:
            return
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        self._file.write(line + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()
