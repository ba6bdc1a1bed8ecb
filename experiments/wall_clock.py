"""Wall-clock timing for the experiments that run outside the jax venv (the torch peer, IREE)."""

from __future__ import annotations

import statistics
import time


def timed(fn, repeats: int, warmup: int = 2) -> dict:
    """``fn()`` run ``warmup`` times, then timed ``repeats`` times: median and min in ms."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return {
        "median_ms": round(statistics.median(ts), 3),
        "min_ms": round(min(ts), 3),
        "runs": repeats,
    }
