"""Pose evaluation over a split: the pose network's local poses against the ground truth, as
Monodepth2's aligned snippet ATE and, with DGC, the metric ATE (``docs/evaluation.md``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dnet_jax.data import kitti, synthetic_kitti
from dnet_jax.evaluation.config import EvalError, PoseEvalConfig, check_pose_config
from dnet_jax.evaluation.network import input_size, load_weights, predict_local_poses
from dnet_jax.evaluation.results import print_pose_results, write_pose_results
from dnet_jax.evaluation.scaling import fill_invalid
from dnet_jax.evaluation.split import EvalSplit
from dnet_jax.evaluation.trajectory import (
    consecutive_runs,
    evaluate_trajectory,
    load_kitti_poses,
    local_poses,
)


def ground_truth_local_poses(split: EvalSplit, pairs: list[tuple[str, int]]) -> np.ndarray:
    """``L`` (N, 4, 4) for each (folder, frame) pair: from ``poses/XX.txt`` (KITTI odometry) or
    the synthetic truth's camera-to-world ``pose``."""
    out = []
    if split.synthetic:
        cache: dict = {}

        def G(folder, frame):
            if (folder, frame) not in cache:
                try:
                    truth = synthetic_kitti.load_truth(split.root, folder, frame)
                except FileNotFoundError as exc:
                    raise EvalError(str(exc)) from None
                cache[(folder, frame)] = truth["pose"].astype(np.float64)
            return cache[(folder, frame)]

        for folder, frame in pairs:
            out.append(local_poses(np.stack([G(folder, frame), G(folder, frame + 1)]))[0])
        return np.stack(out)
    seqs: dict = {}
    for folder, frame in pairs:
        path = split.root / "poses" / f"{int(folder):02d}.txt"
        if folder not in seqs:
            seqs[folder] = load_kitti_poses(path)
        G = seqs[folder]
        if frame + 1 >= len(G):
            raise EvalError(f"{path} has {len(G)} poses; the split needs frame {frame + 1}")
        out.append(local_poses(G[frame : frame + 2])[0])
    return np.stack(out)


def _dgc_summary(dgc_out: dict) -> tuple[np.ndarray, dict]:
    ok = dgc_out["valid"]
    scales, fallback = fill_invalid(dgc_out["scale"], ok)
    return scales, {
        "num_valid": int(ok.sum()),
        "num_invalid": int((~ok).sum()),
        "fallback_scale": fallback,
        "scale_median": float(np.median(scales)),
        "ground_ratio_median": float(np.median(dgc_out["ground_ratio"])),
    }


def evaluate_pose(cfg: PoseEvalConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run ``python -m dnet_jax.evaluate_pose`` for ``cfg``; the result dict, also written to
    ``<out_dir>/pose_metrics.json`` (with ``poses.npy``)."""
    log = log or ((lambda s: None) if cfg.quiet else print)
    check_pose_config(cfg)
    split = EvalSplit.open(cfg.eval_split, cfg.data_path, cfg.splits_dir, log)
    weights = load_weights(cfg.load_weights_folder)
    height, width = input_size(cfg.height, cfg.width, weights["meta"])
    dataset = split.images(
        height,
        width,
        frame_ids=(0, 1),
        png=cfg.png,
        use_calib_intrinsics=cfg.dgc_intrinsics == "calib",
    )
    if len(dataset) == 0:
        raise EvalError(f"no split line of {cfg.eval_split} has its frame and the next one on disk")
    pairs = [kitti.parse_split_line(ln)[:2] for ln in dataset.filenames]
    gt_local = ground_truth_local_poses(split, pairs)

    log(
        f"-> Predicting {len(dataset)} frame pairs at {width}x{height}"
        + (" with DGC" if cfg.dgc else "")
    )
    dgc_cfg = None
    if cfg.dgc:
        dgc_cfg = {
            "cam_height": cfg.cam_height,
            "s_max_deg": cfg.s_max_deg,
            "min_ground_ratio": cfg.dgc_min_ground_ratio,
        }
    pred_local, dgc_out = predict_local_poses(
        weights,
        dataset,
        batch_size=cfg.batch_size,
        dgc_cfg=dgc_cfg,
        min_depth=cfg.min_depth,
        max_depth=cfg.max_depth,
    )
    runs = consecutive_runs(pairs)
    scales, dgc_summary = _dgc_summary(dgc_out) if dgc_out is not None else (None, None)
    source = "dgc" if scales is not None else None
    learned = weights["meta"].get("metric_scale")
    if scales is None and learned and not cfg.no_metric_scale:
        log(f"   Metric ATE with the model's learned metric scale {learned:.4g}")
        scales, source = np.full(len(pairs), float(learned)), "learned"
    result = evaluate_trajectory(pred_local, gt_local, runs, scales, cfg.track_length)
    result.update(
        num_pairs=len(pairs),
        num_runs=len(runs),
        metric_scale_source=source,
        learned_metric_scale=learned,
        dgc=dgc_summary,
        eval_split=cfg.eval_split,
        settings=dict(
            dataclasses.asdict(cfg), data_path=str(split.root), height=height, width=width
        ),
    )
    out_dir = (
        Path(cfg.out_dir).expanduser()
        if cfg.out_dir
        else Path(cfg.load_weights_folder).expanduser() / f"pose_{cfg.eval_split}"
    )
    json_path, poses_path = write_pose_results(result, pred_local, out_dir)
    print_pose_results(result, print)
    log(f"-> Wrote {json_path} and {poses_path}")
    return dict(result, out_dir=str(out_dir))
