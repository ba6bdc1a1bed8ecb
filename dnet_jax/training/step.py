"""The pure training step and its data-parallel compilation.

``train_step(state, batch, key) -> (state, metrics)`` computes DNet's objective

    L = (1/N) Σ_s (v_s · L_p,s + λ · w_s · L_s,s)  [+ β · L_DGC(D_0)]

(``losses.total_loss``; v_s = w_s = 1/2^s; L_DGC = ``dgc.dgc_scale_loss``, β =
``--dgc_loss_weight``) and applies one Adam update, with the auto-mask and pose warm-ups, a NaN
guard that skips the update, and ``compile_train_step`` jitting it over a 1-D ('data') mesh
(batch sharded, state replicated: the loss is over the global batch). See docs/training.md.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from dnet_jax import losses
from dnet_jax.config import Config
from dnet_jax.dgc import dgc_scale_loss
from dnet_jax.geometry import disp_to_depth
from dnet_jax.models.networks import Networks
from dnet_jax.training.state import TrainState, hold_depth_optimizer

DEVICE_KEYS_PREFIX = ("color", "K_", "stereo_T", "static_")


def loss_config(cfg: Config) -> "losses.LossConfig":
    """The loss configuration of ``cfg``.

    With ``--pose_model_type posecnn`` each scale s warps the temporal sources with the translation
    times that scale's per-sample mean inverse depth, T_s = T(axisangle, t · mean_{H,W}(1/D_s),
    invert) (``losses.scale_pose_translations``), as Monodepth2 does; the other pose networks'
    poses and the stereo pose are used as predicted / given.
    """
    same_name = ("min_depth", "max_depth", "disparity_smoothness", "no_ssim", "avg_reprojection",
                 "disable_automasking", "full_res_multiscale")  # fmt: skip
    return losses.LossConfig(
        frame_ids=cfg.loader_frame_ids,
        scales=tuple(cfg.scales),
        scale_translation_by_inv_depth=cfg.pose_model_type == "posecnn",
        **{k: getattr(cfg, k) for k in same_name},
    )


def dgc_loss_term(cfg: Config, disp0, K0, log_s=None):
    """The DGC scale-consistency loss L_DGC of the scale-0 disparities (``--dgc_loss_*`` flags).

    With a learned metric scale (``log_s``, ``--dgc_loss_target scale``) the loss is taken on
    s · sg(D) and trains s = exp(log_s) alone, driving log s to the median of log(h_R / h_est)
    over the training frames (derivation: docs/training.md).

    Args:
      cfg: the run's Config (min/max depth, cam_height h_R, S_max, ground-ratio gate, scale_only,
        the estimator ``--dgc_loss_method``).
      disp0: (B, H, W, 1) sigmoid disparities; depth from ``disp_to_depth``.
      K0: (B, 4, 4) or (B, 3, 3) intrinsics in pixels of scale 0.
      log_s: () learned log metric scale, or None (the loss then trains the depth network).
    Returns:
      scalar ``mean over frames with soft ground ratio >= --dgc_loss_min_ground_ratio of
      |log(h_est / h_R)|`` (0 when no frame passes).
    """
    _, depth0 = disp_to_depth(disp0, cfg.min_depth, cfg.max_depth)
    if log_s is not None:
        depth0 = jnp.exp(log_s) * jax.lax.stop_gradient(depth0)
    l_dgc, _ = dgc_scale_loss(
        depth0,
        K0,
        cfg.cam_height,
        s_max_deg=cfg.dgc_loss_s_max_deg,
        min_ground_ratio=cfg.dgc_loss_min_ground_ratio,
        scale_only=cfg.dgc_loss_scale_only and log_s is None,
        method=cfg.dgc_loss_method,
    )
    return l_dgc


def objective(
    cfg: Config, nets: Networks, params, stats, batch, key, train: bool = True, automask_on=None
):
    """Total loss of one batch under the run's ``cfg``; returns ``(loss, (aux, new_stats))``.
    ``automask_on``: a traced bool that switches auto-masking's identity candidates off when
    False (the warm-up)."""
    disps, poses, new_stats = nets.forward(params, stats, batch, train)
    scales = tuple(cfg.scales)
    colors = {s: batch[f"color_{s}"] for s in scales}
    Ks = {s: batch[f"K_{s}"] for s in scales}
    static = {s: batch[f"static_{s}"] for s in scales} if "static_0" in batch else None
    loss, aux = losses.total_loss(
        {s: disps[s] for s in scales},
        colors,
        poses,
        Ks,
        key,
        loss_config(cfg),
        automask_on=automask_on,
        static=static,
    )
    aux = dict(aux)
    if cfg.dgc_loss_weight > 0:
        log_s = params["metric"]["log_s"] if cfg.learns_metric_scale else None
        l_dgc = dgc_loss_term(cfg, disps[0], batch["K_0"], log_s)
        aux["dgc_loss"] = l_dgc
        loss = loss + cfg.dgc_loss_weight * l_dgc
    aux["disp_0"] = disps[0]
    return loss, (aux, new_stats)


def train_step(state: TrainState, batch: dict, key, *, cfg: Config, nets: Networks, tx):
    """One optimisation step of the run ``cfg``. Pure; ``key`` seeds the auto-mask noise."""
    grad_fn = jax.value_and_grad(functools.partial(objective, cfg, nets), has_aux=True)
    automask_on = None
    warmup = cfg.resolved_automask_warmup_steps
    if warmup > 0 and not cfg.disable_automasking:
        automask_on = state.step >= warmup
    (loss, (aux, new_stats)), grads = grad_fn(
        state.params, state.batch_stats, batch, key, True, automask_on
    )
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
    )
    if (
        cfg.pose_warmup_steps > 0
    ):  # depth frozen: zero gradients (Adam's moments stay 0), stats kept
        frozen = state.step < cfg.pose_warmup_steps
        grads = {
            **grads,
            "depth": jax.tree_util.tree_map(lambda g: jnp.where(frozen, 0.0, g), grads["depth"]),
        }
        new_stats = {
            **new_stats,
            "depth": jax.tree_util.tree_map(
                lambda new, old: jnp.where(frozen, old, new),
                new_stats["depth"],
                state.batch_stats["depth"],
            ),
        }

    def apply(_):
        updates, new_opt = tx.update(grads, state.opt_state, state.params)
        if cfg.pose_warmup_steps > 0:  # the depth's Adam count starts after the warm-up
            new_opt = hold_depth_optimizer(new_opt, state.opt_state, frozen)
        return jax.tree_util.tree_map(lambda p, u: p + u, state.params, updates), new_stats, new_opt

    def skip(_):
        return state.params, state.batch_stats, state.opt_state

    # A branch rather than a select over the whole state: the Adam update only runs when finite.
    params, stats, opt_state = jax.lax.cond(finite, apply, skip, None)
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=stats, opt_state=opt_state
    )
    metrics = {
        "loss": loss,
        "finite": finite,
        "per_scale": aux["per_scale"],
        "photometric": aux["photometric"],
        "smoothness": aux["smoothness"],
    }
    if "dgc_loss" in aux:
        metrics["dgc_loss"] = aux["dgc_loss"]
    if "metric" in state.params:
        metrics["metric_scale"] = jnp.exp(state.params["metric"]["log_s"])
    return new_state, metrics


def eval_step(state: TrainState, batch: dict, key, *, cfg: Config, nets: Networks):
    """Validation loss and scale-0 disparity with BatchNorm in inference mode."""
    loss, (aux, _) = objective(cfg, nets, state.params, state.batch_stats, batch, key, train=False)
    out = {"loss": loss, "disp_0": aux["disp_0"]}
    if "automask" in aux:
        out["automask"] = aux["automask"]
    return out


# ----------------------------------------------------------------------------------------------
def make_mesh(devices=None) -> Mesh:
    """1-D data-parallel mesh over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def device_batch(batch: dict) -> dict:
    """The arrays the step consumes (images, intrinsics, stereo pose), as float32."""
    return {
        k: np.asarray(v, np.float32) for k, v in batch.items() if k.startswith(DEVICE_KEYS_PREFIX)
    }


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Per-process numpy batch -> global arrays sharded over the mesh's 'data' axis."""
    sharding = NamedSharding(mesh, P("data"))
    return {
        k: jax.make_array_from_process_local_data(sharding, v)
        for k, v in device_batch(batch).items()
    }


def compile_train_step(cfg: Config, nets: Networks, tx, mesh: Mesh):
    """jit of ``train_step`` with the state donated, state replicated and batch sharded."""
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    fn = functools.partial(train_step, cfg=cfg, nets=nets, tx=tx)
    return jax.jit(
        fn, in_shardings=(repl, data, repl), out_shardings=(repl, repl), donate_argnums=0
    )


def compile_eval_step(cfg: Config, nets: Networks, mesh: Mesh):
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    fn = functools.partial(eval_step, cfg=cfg, nets=nets)
    return jax.jit(fn, in_shardings=(repl, data, repl))


def replicate(tree, mesh: Mesh):
    """Place a host pytree on every device of the mesh (fully replicated)."""
    repl = NamedSharding(mesh, P())
    return jax.tree_util.tree_map(
        lambda a: jax.make_array_from_callback(np.shape(a), repl, lambda idx: np.asarray(a)[idx]),
        tree,
    )
