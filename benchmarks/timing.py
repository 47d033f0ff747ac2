"""Timing helpers shared by the benchmark scripts (run them from the repository root)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def per_image_ms(fn: Callable[[], object], images: int, min_seconds: float = 0.3) -> float:
    """Milliseconds per image of ``fn`` (which handles ``images`` images), over >= min_seconds."""
    fn()
    runs, start = 0, time.perf_counter()
    while True:
        fn()
        runs += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds and runs >= 3:
            return elapsed / runs / images * 1e3


def interleaved_ms(contenders: dict[str, tuple[Callable[[], object], int]],
                   rounds: int, resets: dict[str, Callable[[], object]] | None = None
                   ) -> dict[str, float]:
    """Median over ``rounds`` of each contender's per-image time, the contenders taking turns.

    Taking turns spreads a shared machine's slow spells over everyone instead of landing them
    on whoever happens to run then. ``resets[name]``, where given, runs before each of that
    contender's turns (e.g. re-seeding its random draws, so every turn, and every release timed
    with the same script, meets the same sequence of draws).
    """
    times: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(rounds):
        for name, (fn, images) in contenders.items():
            if resets is not None and name in resets:
                resets[name]()
            times[name].append(per_image_ms(fn, images))
    return {name: statistics.median(values) for name, values in times.items()}
