"""``python -m dnet_jax.train``: train DNet (depth + pose) self-supervised, data-parallel.

With no arguments it trains on the embedded synthetic KITTI-format dataset (generated on first
use). ``--dataset kitti --data_path <KITTI raw> --split eigen_zhou`` trains the real thing with
Monodepth2's flags. Rerunning the same command resumes from ``<log_dir>/<model_name>/models``:
step, optimiser state, RNG and data order are restored.

Multi-host: start one process per host with ``--num_processes N --process_id i
--coordinator_address host:port`` (or under SLURM with ``--num_processes N`` alone); every
process loads its own slice of each global batch, only process 0 writes checkpoints and logs.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from dnet_jax.config import Config, ConfigError


class TrainError(RuntimeError):
    """A fatal training condition with a one-line explanation (no traceback at the CLI)."""


# ----------------------------------------------------------------------------------------------
def init_distributed(cfg: Config) -> None:
    """``jax.distributed`` for ``--num_processes > 1`` (gloo collectives on CPU): see
    :func:`dnet_jax.training.distributed.initialize`."""
    from dnet_jax.training.distributed import initialize

    initialize(cfg.coordinator_address, cfg.num_processes, cfg.process_id)


def check_log_dir(path: Path) -> None:
    """Fail at start-up, naming the folder, when the log dir cannot be written."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write_probe_{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise TrainError(f"--log_dir: cannot write to {path} ({e.strerror or e})") from e


def build_datasets(cfg: Config):
    """Train and val datasets of ``cfg`` (the synthetic set is generated when absent)."""
    from dnet_jax.data import kitti, splits

    root = cfg.resolved_data_path
    if cfg.dataset == "synthetic":
        from dnet_jax.data import synthetic

        synthetic.prepare(root, default=not cfg.data_path)
    if not root.exists():
        raise TrainError(f"--data_path {root} does not exist")
    train_files = splits.read_split(cfg.resolved_splits_dir, cfg.resolved_split, "train")
    val_files = splits.read_split(cfg.resolved_splits_dir, cfg.resolved_split, "val")
    if cfg.use_stereo:
        folder = train_files[0].split()[0]
        if cfg.dataset != "kitti_odom" and not (root / folder / "image_03").exists():
            raise TrainError(f"--use_stereo: {root / folder} has no right camera (image_03)")
    ext = ".png" if cfg.png else ".jpg"
    cls = kitti.KITTIOdomDataset if cfg.dataset == "kitti_odom" else kitti.KITTIRAWDataset
    common = dict(
        height=cfg.height,
        width=cfg.width,
        frame_ids=cfg.loader_frame_ids,
        num_scales=4,
        img_ext=ext,
        use_calib_intrinsics=cfg.use_calib_intrinsics,
        resize_filter=cfg.resolved_resize_filter,
    )
    made = []
    for name, files, kw in (
        ("train", train_files, dict(is_train=True, load_depth=False)),
        ("val", val_files, dict(is_train=False, load_depth=True)),
    ):
        try:
            made.append(cls(str(root), files, **kw, **common))
        except ValueError as e:  # a malformed split line: say which split file it came from
            path = splits.split_file(cfg.resolved_splits_dir, cfg.resolved_split, name)
            raise TrainError(f"{path}: {e}") from None
    train, val = made
    return train, val


def check_first_samples(*datasets) -> None:
    """Load sample 0 of each dataset now, so that an unreadable image, calibration or depth file
    fails at start-up with one line naming it, not after the networks are built and compiled."""
    for ds in datasets:
        if len(ds):
            ds.get(0)


def imagenet_weights_path(cfg: Config) -> Path | None:
    """The torchvision ImageNet file for ``--weights_init pretrained`` (the default for KITTI),
    None for scratch: ``--imagenet_weights`` / ``$DNET_JAX_IMAGENET_WEIGHTS``, else the cached
    or newly downloaded file (:func:`dnet_jax.weights.from_torch.resolve_imagenet_weights`). Called before
    the networks are built, so that an offline machine fails at start-up with one line."""
    if cfg.resolved_weights_init != "pretrained":
        return None
    # jax and the models: imported after jax.distributed is initialised
    from dnet_jax.weights import from_torch

    return from_torch.resolve_imagenet_weights(
        cfg.imagenet_weights or None, cfg.num_layers, progress=not cfg.no_progress
    )


def initial_variables(cfg: Config, nets, key, imagenet_path: Path | None = None):
    """Network variables: random, with ImageNet encoders (``--weights_init pretrained``) and
    ``--load_weights_folder`` parts laid over them.

    ``imagenet_path``: the file :func:`imagenet_weights_path` gave; None resolves it here. Under
    pretrained there is no silent fallback: a missing or undownloadable file raises
    FileNotFoundError (one line naming ``--imagenet_weights``)."""
    import jax

    if imagenet_path is None:
        imagenet_path = imagenet_weights_path(cfg)
    loaded = ref = None
    if cfg.load_weights_folder:  # read and check it first: a wrong file fails before the slow init
        from dnet_jax.training.checkpoint import load_weights_checked

        loaded = load_weights_checked(cfg.load_weights_folder)
        ref = jax.eval_shape(lambda: nets.init(key))
        load_parts(cfg, jax.tree_util.tree_map(lambda a: a, ref), loaded, ref=ref, quiet=True)
    variables = nets.init(key)
    if cfg.resolved_weights_init == "pretrained":
        from dnet_jax.weights import torch_pickle  # as above: after jax.distributed
        from dnet_jax.weights import from_torch

        path = str(imagenet_path)
        state = torch_pickle.load_state_dict(path)
        enc = from_torch.imagenet_encoder_variables(state, cfg.num_layers, 1, source=path)
        variables["params"]["depth"]["encoder"] = enc["params"]
        variables["batch_stats"]["depth"]["encoder"] = enc["batch_stats"]
        if nets.pose is not None and cfg.pose_model_type == "separate_resnet":
            penc = from_torch.imagenet_encoder_variables(
                state, cfg.num_layers, cfg.num_pose_frames, source=path
            )
            variables["params"]["pose"]["encoder"] = penc["params"]
            variables["batch_stats"]["pose"]["encoder"] = penc["batch_stats"]
        print(f"ImageNet weights loaded from {path}")
    if loaded is not None:
        variables = load_parts(cfg, variables, loaded, ref=ref)
    return jax.tree_util.tree_map(np.asarray, variables)


def load_parts(
    cfg: Config, variables: dict, loaded: dict | None = None, ref=None, quiet: bool = False
) -> dict:
    """Lay the ``--models_to_load`` parts of ``--load_weights_folder`` (``loaded``: its
    ``weights.load_weights`` dict, read when None) over ``variables``; ``ref``: the model's
    abstract variables, for the shape check."""
    if loaded is None:
        from dnet_jax.training.checkpoint import load_weights_checked

        loaded = load_weights_checked(cfg.load_weights_folder)
    depth = loaded.get("depth")
    pose = loaded.get("pose")
    p, s = variables["params"], variables["batch_stats"]
    got = []
    for part in cfg.models_to_load:
        if part == "encoder" and depth is not None:
            p["depth"]["encoder"] = depth["params"]["encoder"]
            s["depth"]["encoder"] = depth["batch_stats"]["encoder"]
        elif part == "depth" and depth is not None:
            p["depth"]["decoder"] = depth["params"]["decoder"]
        elif part == "pose_encoder" and pose is not None and "encoder" in pose["params"]:
            p["pose"]["encoder"] = pose["params"]["encoder"]
            s["pose"]["encoder"] = pose.get("batch_stats", {}).get(
                "encoder", s["pose"].get("encoder")
            )
        elif part == "pose" and pose is not None:
            for k, v in pose["params"].items():
                if k != "encoder":
                    p["pose"][k] = v
        else:
            continue
        got.append(part)
    if "metric" in p and "metric_scale" in loaded.get("meta", {}):  # continue from its scale
        p["metric"]["log_s"] = np.float32(np.log(loaded["meta"]["metric_scale"]))
        got.append("metric_scale")
    _check_same_shapes(variables, cfg, ref)
    if not quiet:
        print(f"loaded {', '.join(got) or 'nothing'} from {cfg.load_weights_folder}")
    return variables


def _check_same_shapes(variables, cfg, ref=None):
    import jax
    from dnet_jax.models.networks import Networks

    if ref is None:
        ref = jax.eval_shape(lambda: Networks(cfg).init(jax.random.PRNGKey(0)))
    flat_ref = dict(jax.tree_util.tree_flatten_with_path(ref)[0])
    for path, a in jax.tree_util.tree_flatten_with_path(variables)[0]:
        r = flat_ref.get(path)
        if r is None or tuple(r.shape) != tuple(np.shape(a)):
            name = "/".join(str(getattr(k, "key", k)) for k in path)
            raise TrainError(
                f"--load_weights_folder {cfg.load_weights_folder}: {name} has shape "
                f"{np.shape(a)}, the --num_layers {cfg.num_layers} model needs "
                f"{None if r is None else tuple(r.shape)}"
            )


# ----------------------------------------------------------------------------------------------
def validation_metrics(disp0: np.ndarray, depth_gt: np.ndarray, cfg: Config) -> dict:
    """Monodepth2's training-time depth metrics: median-scaled, cropped, clamped to [1e-3, 80]."""
    import cv2
    from dnet_jax import metrics
    from dnet_jax.geometry import disp_to_depth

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


def run(cfg: Config) -> dict:
    """Train according to ``cfg``; returns a summary dict (final step, last loss, paths)."""
    import jax
    from tqdm import tqdm

    from dnet_jax.training.checkpoint import Checkpointer, CheckpointError, abstract_like
    from dnet_jax.data.pipeline import Loader
    from dnet_jax.models.networks import Networks
    from dnet_jax.training.run_log import RunLog
    from dnet_jax.training.state import create_state, make_optimizer
    from dnet_jax.training.step import (
        compile_eval_step,
        compile_train_step,
        make_mesh,
        replicate,
        shard_batch,
    )
    from dnet_jax.training.distributed import process_local

    init_distributed(cfg)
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

    nets = Networks(cfg)
    tx = make_optimizer(cfg, steps_per_epoch)
    mesh = make_mesh()
    variables = initial_variables(cfg, nets, jax.random.PRNGKey(cfg.seed), imagenet)
    state = replicate(create_state(variables, tx, cfg.seed), mesh)
    ckpt = Checkpointer(log_path / "models", keep=cfg.keep_checkpoints)
    restored = ckpt.restore_latest(abstract_like(state))
    start = 0
    if restored is not None:
        state, meta, start = restored
        state = replicate(state, mesh)  # restored as host numpy on every process
        print(f"resuming from step {start} ({ckpt.directory})")
    elif primary:
        (log_path / "opt.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=str))
    step_fn = compile_train_step(nets, tx, mesh)
    eval_fn = compile_eval_step(nets, mesh)
    log = RunLog(log_path, enabled=primary)

    def save(step, epoch):
        try:
            ckpt.save(
                step,
                state,
                {
                    "step": step,
                    "epoch": epoch,
                    "steps_per_epoch": steps_per_epoch,
                    "config": cfg.to_dict(),
                },
            )
            if primary:
                export_weights(cfg, state, log_path / "weights")
        except (CheckpointError, OSError) as e:
            raise TrainError(str(e) + " (the previous checkpoint is kept)") from e

    val_iter = None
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
    try:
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
                key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), step)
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
                if step % cfg.log_frequency == 0 or step == total_steps:
                    sps = n_last / max(time.time() - t_last, 1e-9)
                    t_last, n_last = time.time(), 0
                    vals = {
                        "loss": loss,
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
                    out = eval_fn(state, shard_batch(vb, mesh), key)
                    disp0 = process_local(out["disp_0"])
                    vvals = {"loss": float(out["loss"])}
                    if "depth_gt" in vb and primary:
                        vvals.update(
                            validation_metrics(disp0[: len(vb["depth_gt"])], vb["depth_gt"], cfg)
                        )
                    log.scalars("val", step, vvals)
                    automask = out.get("automask")
                    log.images(
                        "val",
                        step,
                        vb,
                        disp0,
                        None if automask is None else process_local(automask),
                    )
                    log.flush()
                end_of_epoch = step % steps_per_epoch == 0
                if (
                    (end_of_epoch and (step // steps_per_epoch) % cfg.save_frequency == 0)
                    or (cfg.save_step_frequency and step % cfg.save_step_frequency == 0)
                    or step == total_steps
                ):
                    save(step, step // steps_per_epoch)
        if primary and _exported_step(log_path / "weights") != step:
            # e.g. killed between the checkpoint and the weights export: export what was restored
            export_weights(cfg, state, log_path / "weights")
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


def export_weights(cfg: Config, state, dest: Path) -> None:
    """Write the current networks as a ``weights.save_weights`` checkpoint at ``dest`` (what
    predict / evaluate / convert users load), replacing the previous export atomically."""
    import shutil

    import jax
    from dnet_jax.weights.store import save_weights

    params = jax.device_get(state.params)
    stats = jax.device_get(state.batch_stats)
    depth = {"params": params["depth"], "batch_stats": stats["depth"]}
    pose = None
    if params["pose"]:
        pose = {"params": params["pose"]}
        if stats["pose"]:
            pose["batch_stats"] = stats["pose"]
    n = cfg.num_pose_frames
    meta = {
        "num_layers": cfg.num_layers,
        "dcp": cfg.dcp,
        "height": cfg.height,
        "width": cfg.width,
        "use_stereo": cfg.use_stereo,
        "step": int(jax.device_get(state.step)),
        "pose": None
        if pose is None
        else {
            "pose_model_type": cfg.pose_model_type,
            "num_layers": cfg.num_layers,
            "num_input_frames": n,
            "num_frames_to_predict_for": 2
            if cfg.pose_model_type == "separate_resnet" and n == 2
            else n - 1,
        },
        "source": str(cfg.log_path),
    }
    if "metric" in params:  # the learned metric scale s: metric depth = s · D
        meta["metric_scale"] = float(np.exp(params["metric"]["log_s"]))
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    save_weights(tmp, {"depth": depth, "pose": pose, "meta": meta})
    old = dest.with_name(dest.name + ".old")
    if dest.exists():
        if old.exists():
            shutil.rmtree(old)
        dest.rename(old)
    tmp.rename(dest)
    if old.exists():
        shutil.rmtree(old)


def _exported_step(dest: Path):
    try:
        return json.loads((dest / "dnet_weights.json").read_text()).get("step")
    except (OSError, ValueError):
        return None


def tx_lr(cfg: Config, steps_per_epoch: int, step: int) -> float:
    from dnet_jax.training.state import learning_rate_schedule

    return learning_rate_schedule(cfg, steps_per_epoch)(step)


def _cycle(dataset, bs, cfg, pid, nproc):
    from dnet_jax.data.pipeline import Loader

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


def main(argv=None) -> int:
    try:
        cfg = Config.from_args(argv)
        summary = run(cfg)
        if cfg.preset == "quickstart":
            from dnet_jax.training import (
                quickstart,
            )  # evaluation and matplotlib: only for this preset

            summary["quickstart"] = quickstart.report(cfg)
    except (ConfigError, TrainError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (
        OSError,
        ValueError,
    ) as e:  # FileNotFoundError, disk full, bad data: one line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
