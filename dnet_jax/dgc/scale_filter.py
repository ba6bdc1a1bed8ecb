"""DGC's per-frame scale f_t over a video: causal, robust to outliers, carried over gaps.

    f̂_t = exp(median{log f_k : k ∈ W_t})

W_t holds the log-scales of the last ``window`` accepted frames. A frame is not accepted when
``valid=False``, or as an outlier when |log f_t − log f̂_{t−1}| > log(1 + ``max_jump``) once W
holds ``min_history`` frames; it then takes f̂_{t−1} and is marked *carried* (f̂ is NaN before
the first accepted frame). ``min_history`` outliers in a row replace W. Delays: docs/dgc.md.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class ScaleState:
    """The filter's memory: accepted log-scales (oldest first) and consecutive outliers."""

    history: tuple[float, ...] = ()
    outliers: tuple[float, ...] = ()

    @property
    def scale(self) -> float:
        """f̂, NaN before the first accepted frame."""
        return math.exp(float(np.median(self.history))) if self.history else math.nan


def step(
    state: ScaleState,
    scale: float,
    valid: bool,
    window: int = 9,
    max_jump: float = 0.25,
    min_history: int = 3,
) -> tuple[ScaleState, float, bool]:
    """One frame: ``(state, f_t, valid_t)`` → ``(state', f̂_t, carried_t)``."""
    if window < 1 or min_history < 1 or max_jump <= 0:
        raise ValueError(
            f"window {window} and min_history {min_history} must be >= 1, max_jump {max_jump} > 0"
        )
    ok = bool(valid) and math.isfinite(scale) and scale > 0
    if not ok:
        return state, state.scale, True
    x = math.log(scale)
    if len(state.history) >= min_history and abs(x - math.log(state.scale)) > math.log1p(max_jump):
        outliers = state.outliers + (x,)
        if len(outliers) < min_history:
            new = dataclasses.replace(state, outliers=outliers)
            return new, new.scale, True
        new = ScaleState(history=outliers[-window:])  # a lasting change: start again from it
        return new, new.scale, False
    new = ScaleState(history=(state.history + (x,))[-window:])
    return new, new.scale, False


def smooth_scales(
    scales, valid, window: int = 9, max_jump: float = 0.25, min_history: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`step` over a sequence: scales (T,), valid (T,) → smoothed f̂ (T,), carried (T,)."""
    scales = np.asarray(scales, np.float64).reshape(-1)
    valid = np.asarray(valid, bool).reshape(-1)
    if scales.shape != valid.shape:
        raise ValueError(f"scales {scales.shape} and valid {valid.shape} differ in length")
    state, out, carried = ScaleState(), np.empty_like(scales), np.empty(scales.shape, bool)
    for t, (f, v) in enumerate(zip(scales, valid)):
        state, out[t], carried[t] = step(state, float(f), bool(v), window, max_jump, min_history)
    return out, carried
