"""Periodic hooks of the training loop: what runs after a step, every N steps.

    Hook(due, fn, at_start=False):  after each step s with due(s), fn(ctx); with at_start, also
                                     once before the first step (s = the step it starts from)

The loop's own validation and logging (every ``--log_frequency``) and checkpointing (every
``--save_frequency`` epochs, every ``--save_step_frequency`` steps, and at the end) are hooks;
``training.loop.run(cfg, hooks=[...])`` adds more, e.g. the probes of
``experiments/diagnose_mono.py``. A hook reads ``ctx`` and must not change the state: the run
trains the same with or without it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

__all__ = ["Hook", "StepContext", "every"]


@dataclasses.dataclass
class StepContext:
    """What a hook sees: the step just run (``step`` steps done), the state after it, the step's
    outputs (``metrics``: loss, per-scale terms, device arrays; ``{}`` before the first step)
    and its PRNG key, and the run's fixed facts."""

    cfg: Any
    step: int
    state: Any
    metrics: dict
    key: Any
    total_steps: int
    steps_per_epoch: int
    mesh: Any


@dataclasses.dataclass(frozen=True)
class Hook:
    """``fn(ctx)`` after every step s for which ``due(s)``; ``at_start``: once before training."""

    due: Callable[[int], bool]
    fn: Callable[[StepContext], None]
    at_start: bool = False


def every(n: int, total_steps: int) -> Callable[[int], bool]:
    """Due after steps n, 2n, 3n, … (none when n ≤ 0) and after the last step, ``total_steps``."""
    return lambda step: (n > 0 and step % n == 0) or step == total_steps
