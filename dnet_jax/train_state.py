"""Training state (one pytree) and the optimiser of a config.

``TrainState`` holds everything a resumed run needs: the step, the parameters and batch
statistics of both networks, Adam's moments, and the base PRNG key. Per-step keys are
``fold_in(key, step)``, so a resumed run draws the same auto-mask noise as an uninterrupted one.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import optax

from .config import Config


@flax.struct.dataclass
class TrainState:
    step: jnp.ndarray          # () int32
    params: dict               # {'depth': ..., 'pose': ...}
    batch_stats: dict          # {'depth': ..., 'pose': ...}
    opt_state: optax.OptState
    key: jnp.ndarray           # (2,) uint32 base key


def learning_rate_schedule(cfg: Config, steps_per_epoch: int) -> optax.Schedule:
    """Monodepth2's StepLR: ``lr = lr₀ · 0.1^⌊epoch / scheduler_step_size⌋``, counted in steps."""
    boundary = max(1, cfg.scheduler_step_size * steps_per_epoch)
    return optax.exponential_decay(cfg.learning_rate, transition_steps=boundary, decay_rate=0.1,
                                   staircase=True)


def make_optimizer(cfg: Config, steps_per_epoch: int) -> optax.GradientTransformation:
    """One Adam over the depth and pose parameters together (β = 0.9, 0.999; ε = 1e-8 as torch)."""
    return optax.adam(learning_rate_schedule(cfg, steps_per_epoch), b1=0.9, b2=0.999, eps=1e-8)


def create_state(variables: dict, tx: optax.GradientTransformation, seed: int) -> TrainState:
    """Fresh state from network variables (see ``Networks.init``)."""
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      batch_stats=variables["batch_stats"], opt_state=tx.init(params),
                      key=jax.random.PRNGKey(seed))
