"""The training loop: sharded steps over the input pipeline, validation, logs, checkpoints.

``run(cfg)`` trains according to ``cfg`` and resumes from ``<log_dir>/<model_name>/models``
(step, optimiser state, RNG and data order restored). Multi-host: every process loads its own
slice of each global batch; only process 0 writes checkpoints, logs and the weights export.
Validation and logging, checkpointing and any caller's probes are periodic hooks
(:mod:`dnet_jax.training.hooks`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Sequence

import cv2
import jax
import numpy as np
from tqdm import tqdm

from dnet_jax import metrics
from dnet_jax.config import Config
from dnet_jax.data.pipeline import Loader
from dnet_jax.geometry import disp_to_depth
from dnet_jax.models.networks import Networks
from dnet_jax.ops.conv import ConvBackend, parse_backend
from dnet_jax.training.checkpoint import Checkpointer, CheckpointError, abstract_like
from dnet_jax.training.distributed import initialize, process_local
from dnet_jax.training.hooks import Hook, StepContext, every
from dnet_jax.training.weights_folder import weights_folder_step, write_weights_folder
from dnet_jax.training.run_log import RunLog
from dnet_jax.training.start import (
    TrainError,
    build_datasets,
    check_first_samples,
    imagenet_weights_path,
    initial_variables,
)
from dnet_jax.training.state import create_state, learning_rate_schedule, make_optimizer
from dnet_jax.training.step import (
    compile_eval_step,
    compile_train_step,
    make_mesh,
    replicate,
    shard_batch,
)


def check_log_dir(path: Path) -> None:
    """Fail at start-up, naming the folder, when the log dir cannot be written."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write_probe_{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise TrainError(f"--log_dir: cannot write to {path} ({e.strerror or e})") from e


def validation_metrics(disp0: np.ndarray, depth_gt: np.ndarray, cfg: Config) -> dict:
    """Monodepth2's training-time depth metrics: median-scaled, cropped, clamped to [1e-3, 80]."""
    out = []
    for j in range(depth_gt.shape[0]):
        gt = np.asarray(depth_gt[j])
        h, w = gt.shape
        pred = cv2.resize(
            np.asarray(disp0[j, ..., 0], np.float32), (w, h), interpolation=cv2.INTER_LINEAR
        )
        pred = np.asarray(disp_to_depth(pred, cfg.min_depth, cfg.max_depth)[1])
        mask = metrics.valid_mask(gt, use_crop=True)
        if mask.sum() < 10:
            continue
        g, p = gt[mask], pred[mask]
        p = metrics.clip_depth(p * metrics.median_scale(g, p))
        out.append(metrics.compute_errors(g, p))
    if not out:
        return {}
    return {f"de/{k}": v for k, v in metrics.metrics_dict(np.mean(out, axis=0)).items()}


def conv_backend(name: str) -> ConvBackend:
    """``--conv_backend`` as the backend the networks are built with; oneDNN needs one CPU device."""
    if name == "onednn" and jax.device_count() > 1:
        raise TrainError(
            f"--conv_backend onednn runs on one CPU device, not on {jax.device_count()} devices"
        )
    try:
        return parse_backend(name, os.environ)
    except ValueError as e:
        raise TrainError(f"--conv_backend {name}: {e}") from None


def run(cfg: Config, hooks: Sequence[Hook] = ()) -> dict:
    """Train according to ``cfg``; returns a summary dict (final step, last loss, paths).

    ``hooks`` run after the loop's own (validation and logs, then checkpoints), in order.
    """
    initialize(cfg.coordinator_address, cfg.num_processes, cfg.process_id)
    return _run(cfg, tuple(hooks), conv_backend(cfg.conv_backend))


def _run(cfg: Config, hooks: tuple[Hook, ...], conv: ConvBackend) -> dict:
    pid, nproc = jax.process_index(), jax.process_count()
    primary = pid == 0
    log_path = cfg.log_path
    if primary:
        check_log_dir(log_path)
    if cfg.batch_size % jax.device_count() or cfg.batch_size % nproc:
        raise TrainError(
            f"--batch_size {cfg.batch_size} must be divisible by the number of devices "
            f"({jax.device_count()}) and of processes ({nproc})"
        )
    train_set, val_set = build_datasets(cfg)
    check_first_samples(train_set, val_set)
    local_bs = cfg.batch_size // nproc
    steps_per_epoch = len(train_set) // cfg.batch_size
    if steps_per_epoch == 0:
        raise TrainError(
            f"--batch_size {cfg.batch_size} is larger than the {len(train_set)} "
            f"training samples of split {cfg.resolved_split}"
        )
    total_steps = cfg.steps or cfg.num_epochs * steps_per_epoch
    imagenet = imagenet_weights_path(cfg)  # cached or downloaded now; offline: one line, no init

    nets = Networks(cfg.model, conv)
    tx = make_optimizer(cfg, steps_per_epoch)
    mesh = make_mesh()
    variables = initial_variables(cfg, nets, jax.random.PRNGKey(cfg.seed), imagenet)
    state = create_state(variables, tx, cfg.seed)
    base_key = np.asarray(state.key)  # per-step keys: fold_in(base_key, step)
    state = replicate(state, mesh)
    ckpt = Checkpointer(log_path / "models", keep=cfg.keep_checkpoints)
    restored = ckpt.restore_latest(abstract_like(state))
    start = 0
    if restored is not None:
        state, meta, start = restored
        base_key = np.asarray(state.key)  # the key the run started with
        state = replicate(state, mesh)  # restored as host numpy on every process
        print(f"resuming from step {start} ({ckpt.directory})")
    elif primary:
        (log_path / "opt.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=str))
    step_fn = compile_train_step(cfg, nets, tx, mesh)
    eval_fn = compile_eval_step(cfg, nets, mesh)
    log = RunLog(log_path, enabled=primary)

    def save(ctx: StepContext) -> None:
        step, epoch = ctx.step, ctx.step // steps_per_epoch
        try:
            ckpt.save(
                step,
                ctx.state,
                {
                    "step": step,
                    "epoch": epoch,
                    "steps_per_epoch": steps_per_epoch,
                    "config": cfg.to_dict(),
                },
            )
            if primary:
                write_weights_folder(cfg, ctx.state, log_path / "weights")
        except (CheckpointError, OSError) as e:
            raise TrainError(str(e) + " (the previous checkpoint is kept)") from e

    val_iter = None

    def log_and_validate(ctx: StepContext) -> None:
        """Train scalars of the step, then one validation batch: loss, metrics, images."""
        nonlocal val_iter, t_last, n_last
        m, step = ctx.metrics, ctx.step
        sps = n_last / max(time.time() - t_last, 1e-9)
        t_last, n_last = time.time(), 0
        vals = {
            "loss": float(m["loss"]),
            "samples_per_sec": sps,
            "learning_rate": float(tx_lr(cfg, steps_per_epoch, step)),
        }
        for i, s in enumerate(cfg.scales):
            vals[f"loss/scale_{s}"] = float(m["per_scale"][i])
        for k in ("dgc_loss", "metric_scale"):
            if k in m:
                vals[k] = float(m[k])
        log.scalars("train", step, vals)
        if val_iter is None:
            val_iter = iter(_cycle(val_set, local_bs, cfg, pid, nproc))
        vb = next(val_iter)
        out = eval_fn(ctx.state, shard_batch(vb, mesh), ctx.key)
        disp0 = process_local(out["disp_0"])
        vvals = {"loss": float(out["loss"])}
        if "depth_gt" in vb and primary:
            vvals.update(validation_metrics(disp0[: len(vb["depth_gt"])], vb["depth_gt"], cfg))
        log.scalars("val", step, vvals)
        automask = out.get("automask")
        log.images("val", step, vb, disp0, None if automask is None else process_local(automask))
        log.flush()

    def save_due(step: int) -> bool:
        end_of_epoch = step % steps_per_epoch == 0
        return (
            (end_of_epoch and (step // steps_per_epoch) % cfg.save_frequency == 0)
            or bool(cfg.save_step_frequency and step % cfg.save_step_frequency == 0)
            or step == total_steps
        )

    hooks = (
        Hook(every(cfg.log_frequency, total_steps), log_and_validate),
        *hooks,
        Hook(save_due, save),
    )
    last_loss = float("nan")
    bar = tqdm(
        total=total_steps,
        initial=start,
        disable=(not primary) or cfg.no_progress,
        dynamic_ncols=True,
        desc="train",
    )
    step = start
    t_last, n_last = time.time(), 0
    ctx = StepContext(cfg, step, state, {}, None, total_steps, steps_per_epoch, mesh)
    try:
        for h in hooks:
            if h.at_start:
                h.fn(ctx)
        while step < total_steps:
            epoch = step // steps_per_epoch
            loader = Loader(
                train_set,
                batch_size=local_bs,
                shuffle=True,
                seed=cfg.seed,
                epoch=epoch,
                num_workers=cfg.num_workers,
                drop_last=True,
                process_index=pid,
                process_count=nproc,
                start_step=step % steps_per_epoch,
            )
            for batch in loader:
                if step >= total_steps:
                    break
                key = jax.random.fold_in(base_key, step)
                gb = shard_batch(batch, mesh)
                state, m = step_fn(state, gb, key)
                step += 1
                loss = float(m["loss"])
                if not bool(m["finite"]):
                    raise TrainError(
                        f"non-finite loss ({loss}) at step {step}: the update was not "
                        f"applied; the last good checkpoint under {ckpt.directory} is intact"
                    )
                last_loss = loss
                n_last += cfg.batch_size
                bar.update(1)
                if step % 10 == 0 or step == total_steps:
                    bar.set_postfix(
                        loss=f"{loss:.4f}", sps=f"{n_last / max(time.time() - t_last, 1e-9):.1f}"
                    )
                ctx.step, ctx.state, ctx.metrics, ctx.key = step, state, m, key
                for h in hooks:
                    if h.due(step):
                        h.fn(ctx)
        if primary and weights_folder_step(log_path / "weights") != step:
            # e.g. killed between the checkpoint and the weights export: export what was restored
            write_weights_folder(cfg, state, log_path / "weights")
    finally:
        bar.close()
        log.close()
        ckpt.close()
    return {
        "step": step,
        "loss": last_loss,
        "log_path": str(log_path),
        "checkpoints": str(log_path / "models"),
    }


def tx_lr(cfg: Config, steps_per_epoch: int, step: int) -> float:
    return learning_rate_schedule(cfg, steps_per_epoch)(step)


def _cycle(dataset, bs, cfg, pid, nproc):
    epoch = 0
    while True:
        yield from Loader(
            dataset,
            batch_size=bs,
            shuffle=True,
            seed=cfg.seed + 1,
            epoch=epoch,
            num_workers=min(cfg.num_workers, 2),
            drop_last=True,
            process_index=pid,
            process_count=nproc,
        )
        epoch += 1
