"""Timing of a warm call, shared by the benchmark scripts."""

from __future__ import annotations

import time
from collections.abc import Callable


def first_and_best(call: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Seconds of the first ``call()`` (kernel builds, first touch) and the best of ``repeats``
    more (the warm figure)."""
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return first, min(times)
