"""Why does monocular training from scratch collapse? Train and measure the pose, mask and depth.

    python -m experiments.diagnose_mono --steps 456 --every 38 --seed 0 [--drives_exclude_jam]
        [--test_split synthetic|synthetic_jam] [--out experiments/results/diagnose/seed0.jsonl]
        [--weights_out DIR] [--no_grad_share]
        [any train flag: --automask_warmup_steps 0 --disable_automasking --batch_size 12 ...]

Runs the production training loop (``training.loop.run``) on the synthetic set with one more
periodic hook (``training.hooks``): before the first step and every ``--every`` steps it records,
on a fixed probe of 32 unaugmented training samples:

* the predicted target->source translation for frame +1 against the truth (from the rendered
  camera poses): direction cosine, |t_pred| / |t_true|, the lateral share |t_x| / |t|, and how
  input-dependent the prediction is (std over the probe / mean norm);
* the share of pixels the auto-mask keeps (a reprojection beats the identity), per drive;
* the disparity: mean sigmoid output, and the share above 0.99 / below 0.01 (saturation);
* each scale's share of the gradient norm of the total loss (depth decoder and pose net);
* abs_rel on the test split's frames (``--test_split``: the 8 test drives, or the jam drive
  that was the test drive of the earlier 16-drive set), median scaled (the training-time
  validation metric).

One JSON line per probe goes to ``--out`` and one line is printed. With ``--weights_out`` the
final weights are exported there and scored by ``dnet_jax.evaluate`` (median and DGC scaling).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax import losses
from dnet_jax.training import loop, start
from dnet_jax.training.hooks import Hook, every
from dnet_jax.config import Config
from dnet_jax.data import split_files, synthetic_kitti
from dnet_jax.models.networks import Networks
from dnet_jax.training.step import (
    device_batch,
    loss_config,
)
from experiments.datasets import depth_frames

PROBE = 32


def _truth_translation(root: Path, line: str) -> np.ndarray:
    """t of T_{0→+1} (target camera coordinates -> source camera coordinates), metres."""
    folder, frame, side = line.split()
    p0 = synthetic_kitti.load_truth(root, folder, int(frame), side)["pose"]
    p1 = synthetic_kitti.load_truth(root, folder, int(frame) + 1, side)["pose"]
    return (np.linalg.inv(p1) @ p0)[:3, 3]


def _filtered_splits(root: Path, exclude_jam: bool, tmp: Path) -> Path:
    src = root / "splits"
    if not exclude_jam:
        return src
    info = json.loads((root / synthetic_kitti.MARKER).read_text())["drives_info"]
    jam = {d["folder"] for d in info if d["jam"]}
    out = tmp / "splits"
    (out / "synthetic").mkdir(parents=True)
    for name in ("train", "val", "test"):
        lines = (src / "synthetic" / f"{name}_files.txt").read_text().split("\n")
        keep = [ln for ln in lines if ln.strip() and (name == "test" or ln.split()[0] not in jam)]
        (out / "synthetic" / f"{name}_files.txt").write_text("\n".join(keep) + "\n")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--every", type=int, default=38)
    ap.add_argument("--out", type=Path, default=Path("experiments/results/diagnose/run.jsonl"))
    ap.add_argument(
        "--drives_exclude_jam",
        action="store_true",
        help="train only on the drives without a traffic jam",
    )
    ap.add_argument(
        "--test_split",
        default="synthetic",
        choices=["synthetic", "synthetic_jam"],
        help="frames the probe scores: the test split, or the jam drive (the earlier test drive)",
    )
    ap.add_argument(
        "--no_grad_share",
        action="store_true",
        help="skip the per-scale gradient shares (four more compilations)",
    )
    ap.add_argument(
        "--weights_out",
        type=Path,
        default=None,
        help="export the final weights here and score them with dnet_jax.evaluate",
    )
    args, rest = ap.parse_known_args(argv)
    base = dict(
        height=64,
        width=192,
        batch_size=4,
        steps=456,
        weights_init="scratch",
        num_workers=2,
        no_progress=True,
        log_frequency=10**9,
        save_frequency=10**6,
    )
    cfg = Config.from_args(rest)
    cfg = cfg.replace(
        **{k: v for k, v in base.items() if getattr(cfg, k) == getattr(Config(), k)}
    ).validate()
    root = cfg.resolved_data_path
    synthetic_kitti.ensure_dataset(root)
    tmp = Path(tempfile.mkdtemp())
    cfg = cfg.replace(
        splits_dir=str(_filtered_splits(root, args.drives_exclude_jam, tmp)), log_dir=str(tmp)
    ).validate()
    train_set, _ = start.build_datasets(cfg)
    test_lines = split_files.read_split(root / "splits", args.test_split, "test")
    test_set = depth_frames(root, test_lines, cfg.height, cfg.width, num_scales=4)
    rng = np.random.default_rng(123)
    probe_idx = rng.choice(len(train_set), PROBE, replace=False)
    probe = [train_set.get(int(i)) for i in probe_idx]
    probe_lines = [train_set.filenames[int(i)] for i in probe_idx]
    probe_drive = [ln.split()[0].split("/")[1] for ln in probe_lines]
    t_true = np.stack([_truth_translation(root, ln) for ln in probe_lines])
    pb = {
        k: np.stack([p[k] for p in probe])
        for k in probe[0]
        if k.startswith(("color", "K_", "stereo"))
    }
    tb = [test_set.get(i) for i in range(len(test_set))]
    test_imgs = np.stack([t["color_0"][0] for t in tb])
    test_gt = np.stack([t["depth_gt"] for t in tb])

    nets = Networks(cfg.model)
    lcfg = loss_config(cfg)

    @jax.jit
    def probe_fn(params, stats, batch, key):
        disps, poses, _ = nets.forward(params, stats, batch, False)
        colors = {s: batch[f"color_{s}"] for s in cfg.scales}
        Ks = {s: batch[f"K_{s}"] for s in cfg.scales}
        _, aux = losses.total_loss(disps, colors, poses, Ks, key, lcfg)
        return poses, disps[0], aux["automask"]

    def scale_loss(params, stats, batch, key, i):
        disps, poses, _ = nets.forward(params, stats, batch, True)
        colors = {s: batch[f"color_{s}"] for s in cfg.scales}
        Ks = {s: batch[f"K_{s}"] for s in cfg.scales}
        _, aux = losses.total_loss(disps, colors, poses, Ks, key, lcfg)
        return aux["per_scale"][i]

    grad_scale = jax.jit(jax.grad(scale_loss), static_argnums=4)

    @jax.jit
    def depth_fn(params, stats, img):
        return nets.depth({"params": params, "batch_stats": stats}, img)[0]

    def measure(step, state):
        params, stats = jax.device_get(state.params), jax.device_get(state.batch_stats)
        key = jax.random.PRNGKey(999)
        poses, disp0, automask = jax.device_get(probe_fn(params, stats, device_batch(pb), key))
        t_pred = poses[:, cfg.frame_ids[1:].index(1), :3, 3]
        cos = np.sum(t_pred * t_true, 1) / (
            np.linalg.norm(t_pred, axis=1) * np.linalg.norm(t_true, axis=1) + 1e-12
        )
        ratio = np.linalg.norm(t_pred, axis=1) / np.linalg.norm(t_true, axis=1)
        keep = automask.reshape(PROBE, -1).mean(1)
        drives = sorted(set(probe_drive))
        d = np.concatenate(
            [
                np.asarray(depth_fn(params, stats, test_imgs[i : i + 8]))
                for i in range(0, len(test_imgs), 8)
            ]
        )
        val = loop.validation_metrics(d, test_gt, cfg)
        gb = device_batch({k: v[: cfg.batch_size] for k, v in pb.items()})
        gnorm = {s: (0.0, 0.0) for s in cfg.scales}
        for i, s in enumerate(() if args.no_grad_share else cfg.scales):
            g = grad_scale(params, stats, gb, key, i)
            gnorm[s] = (float(optax_norm(g["depth"]["decoder"])), float(optax_norm(g["pose"])))
        tot_d = sum(v[0] for v in gnorm.values()) + 1e-20
        tot_p = sum(v[1] for v in gnorm.values()) + 1e-20
        rec = dict(
            step=step,
            abs_rel=val.get("de/abs_rel"),
            t_cos=float(np.median(cos)),
            t_ratio=float(np.median(ratio)),
            t_lateral=float(
                np.median(np.abs(t_pred[:, 0]) / (np.linalg.norm(t_pred, axis=1) + 1e-12))
            ),
            t_spread=float(
                np.linalg.norm(t_pred.std(0)) / (np.linalg.norm(t_pred, axis=1).mean() + 1e-12)
            ),
            t_mean=[float(x) for x in t_pred.mean(0)],
            automask_keep=float(keep.mean()),
            automask_keep_per_drive={
                dr: float(np.mean([k for k, pd in zip(keep, probe_drive) if pd == dr]))
                for dr in drives
            },
            disp_mean=float(disp0.mean()),
            disp_hi=float((disp0 > 0.99).mean()),
            disp_lo=float((disp0 < 0.01).mean()),
            grad_share_depth={s: v[0] / tot_d for s, v in gnorm.items()},
            grad_share_pose={s: v[1] / tot_p for s, v in gnorm.items()},
        )
        return rec

    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with open(args.out, "w") as f:

        def log(ctx):
            rec = measure(ctx.step, ctx.state)
            f.write(json.dumps(rec) + "\n")
            f.flush()
            print(
                f"step {rec['step']:5d} abs_rel {rec['abs_rel']:.3f} cos {rec['t_cos']:+.2f} "
                f"|t|/|t*| {rec['t_ratio']:.3f} lat {rec['t_lateral']:.2f} spread {rec['t_spread']:.2f} "
                f"keep {rec['automask_keep']:.2f} disp {rec['disp_mean']:.3f} hi {rec['disp_hi']:.2f} "
                f"lo {rec['disp_lo']:.2f} gd {[round(v, 2) for v in rec['grad_share_depth'].values()]} "
                f"gp {[round(v, 2) for v in rec['grad_share_pose'].values()]} "
                f"[{time.time() - t0:.0f}s]",
                flush=True,
            )

        loop.run(cfg, hooks=[Hook(every(args.every, cfg.steps), log, at_start=True)])
    if args.weights_out is not None:
        from dnet_jax.evaluation import depth as ev

        shutil.copytree(cfg.log_path / "weights", args.weights_out, dirs_exist_ok=True)
        final = {}
        for scaling in ("gt", "dgc"):
            res = ev.evaluate(
                ev.EvalConfig(
                    load_weights_folder=str(args.weights_out),
                    data_path=str(root),
                    eval_split="synthetic",
                    scaling=scaling,
                    quiet=True,
                    batch_size=8,
                    out_dir=str(args.weights_out.parent / f"eval_{scaling}"),
                ),
                log=lambda _: None,
            )
            final[scaling] = {k: res["metrics"][k] for k in ("abs_rel", "sq_rel", "rmse", "a1")}
            final[scaling]["gt_scale_median"] = res.get("gt_scale_ratios", {}).get("median")
        print("evaluate:", json.dumps(final), flush=True)
        (args.weights_out.parent / "final_eval.json").write_text(json.dumps(final, indent=1))
    return 0


def optax_norm(tree) -> jnp.ndarray:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


if __name__ == "__main__":
    sys.exit(main())
