"""Wall-clock timing of compiled calls: the one timing protocol of every benchmark section."""

from __future__ import annotations

import time

import jax
import numpy as np


def timed(fn, repeats: int, warmup: int = 2) -> dict:
    """Wall time (ms) of ``fn()`` (blocked on) over ``repeats`` calls after ``warmup``: median, min,
    90th percentile, and the median process CPU time (all threads; on a shared machine
    ``cpu_ms / cores`` estimates the unloaded latency better than wall time)."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts, cs = [], []
    for _ in range(max(1, repeats)):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    ms = np.asarray(ts) * 1e3
    return {
        "median_ms": round(float(np.median(ms)), 3),
        "min_ms": round(float(ms.min()), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "cpu_ms": round(float(np.median(cs)) * 1e3, 3),
        "runs": len(ts),
    }


def compile_timed(jitted, *args):
    """``(executable, seconds)``: ``jitted`` lowered and compiled for ``args``, and how long it took."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0
