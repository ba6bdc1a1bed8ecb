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

from dnet_jax.config import Config


@flax.struct.dataclass
class TrainState:
    step: jnp.ndarray  # () int32
    params: dict  # {'depth': ..., 'pose': ...}
    batch_stats: dict  # {'depth': ..., 'pose': ...}
    opt_state: optax.OptState
    key: jnp.ndarray  # (2,) uint32 base key


def learning_rate_schedule(cfg: Config, steps_per_epoch: int) -> optax.Schedule:
    """Monodepth2's StepLR: ``lr = lr₀ · 0.1^⌊epoch / scheduler_step_size⌋``, counted in steps."""
    boundary = max(1, cfg.scheduler_step_size * steps_per_epoch)
    return optax.exponential_decay(
        cfg.learning_rate, transition_steps=boundary, decay_rate=0.1, staircase=True
    )


def make_optimizer(cfg: Config, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam over the depth and pose parameters (β = 0.9, 0.999; ε = 1e-8 as torch): one state for
    both networks, or one per network with ``--pose_warmup_steps``.

    Per leaf, u = −lr(t) · m̂ / (√v̂ + ε) with m̂ = m / (1 − β₁ᵏ), v̂ = v / (1 − β₂ᵏ) after k updates.
    With ``--pose_warmup_steps`` the depth and pose networks keep separate Adam states, each with its
    own k (:func:`hold_depth_optimizer`), so the depth's first update after the warm-up is a fresh
    Adam's (k = 1); with one shared k its bias correction would be off and its first hundreds of steps
    2–3× too large. The learning rate lr(t) follows the global step either way. A learned metric
    scale (``params['metric']``) takes Adam's step times ``--metric_scale_lr / --learning_rate``.
    """
    lr = learning_rate_schedule(cfg, steps_per_epoch)
    metric = (scale_subtree("metric", cfg.metric_scale_lr / cfg.learning_rate),)
    metric = metric if cfg.learns_metric_scale else ()
    if cfg.pose_warmup_steps <= 0:
        adam = optax.adam(lr, b1=0.9, b2=0.999, eps=1e-8)
        return optax.chain(adam, *metric) if metric else adam

    def labels(params):
        return {net: jax.tree_util.tree_map(lambda _: net, sub) for net, sub in params.items()}

    nets = ("depth", "pose", "metric") if cfg.learns_metric_scale else ("depth", "pose")
    per_net = {net: optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8) for net in nets}
    return optax.chain(optax.partition(per_net, labels), optax.scale_by_learning_rate(lr), *metric)


def scale_subtree(key: str, factor: float) -> optax.GradientTransformation:
    """Multiply the updates of ``params[key]`` by ``factor`` (the others pass unchanged): the learned
    metric scale's log takes steps of ``--metric_scale_lr`` · lr(t) / lr₀ under the shared Adam."""

    def update(updates, state, params=None):
        if key in updates:
            updates = {**updates, key: jax.tree_util.tree_map(lambda u: u * factor, updates[key])}
        return updates, state

    return optax.GradientTransformation(lambda _: optax.EmptyState(), update)


def hold_depth_optimizer(new: optax.OptState, old: optax.OptState, frozen) -> optax.OptState:
    """The state of a warm-up optimiser (see :func:`make_optimizer`) with the depth's Adam state —
    moments and update count — taken from ``old`` where ``frozen`` (a traced bool) holds."""
    part, rest = new[0], new[1:]
    inner = dict(part.inner_states)
    inner["depth"] = jax.tree_util.tree_map(
        lambda n, o: jnp.where(frozen, o, n), inner["depth"], old[0].inner_states["depth"]
    )
    return (part._replace(inner_states=inner), *rest)


def create_state(variables: dict, tx: optax.GradientTransformation, seed: int) -> TrainState:
    """Fresh state from network variables (see ``Networks.init``)."""
    params = variables["params"]
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=variables["batch_stats"],
        opt_state=tx.init(params),
        key=jax.random.PRNGKey(seed),
    )
