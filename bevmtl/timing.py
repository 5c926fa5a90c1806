"""Wall-time measurement shared by the benchmark commands (no torch import: ``bevmtl-bench
data`` stays light)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

__all__ = ["time_call"]


def time_call(fn: Callable[[], object], repeat: int, warmup: int = 2) -> tuple[float, float]:
    """Median and 90th-percentile wall time of ``fn()`` in milliseconds, after ``warmup``
    untimed calls (at least one timed call)."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(max(repeat, 1)):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(0.9 * len(samples)))]
