"""The Eigen depth protocol over an evaluation split, in a straight line: predict -> scale (gt
median, DGC or the learned metric scale) -> the seven metrics -> result files.

:func:`evaluate_predictions` scores arrays; :func:`evaluate` runs the whole command for an
:class:`~dnet_jax.evaluation.config.EvalConfig`. The protocol: ``docs/evaluation.md``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from dnet_jax import camera
from dnet_jax import metrics as M
from dnet_jax.evaluation.kitti_benchmark import (
    benchmark_scales,
    eigen_to_benchmark,
    write_benchmark_pngs,
)
from dnet_jax.evaluation.config import (
    SCALE_SCOPES,
    STEREO_SCALE_FACTOR,
    EvalConfig,
    SYNTHETIC_SPLITS,
    EvalError,
    check_eval_config,
)
from dnet_jax.evaluation.disparity import check_disparities, load_ext_disps, resize_disp
from dnet_jax.evaluation.network import input_size, load_weights, predict_disparities
from dnet_jax.evaluation.results import print_results, write_results
from dnet_jax.evaluation.scaling import dgc_pass, drive_medians, fill_invalid, ratio_stats
from dnet_jax.evaluation.split import EvalSplit
from dnet_jax.ops.conv import parse_backend
from dnet_jax.camera import KITTI_CAMERA_HEIGHT
from dnet_jax.dgc.validity import DEFAULT_MIN_GROUND_RATIO

CROP_SPLITS = ("eigen", *SYNTHETIC_SPLITS)  # scored with the Eigen protocol (range + Garg crop)


# the flags predict_disparities takes under their own names
NETWORK_FLAGS = ("batch_size", "post_process", "min_depth", "max_depth", "precision")
# the flags evaluate_predictions takes under their own names
SCALING_FLAGS = ("scaling", "pred_depth_scale_factor", "cam_height", "s_max_deg",
                 "dgc_min_ground_ratio", "dgc_method", "batch_size", "scale_scope")  # fmt: skip


def _as_list(x, n: int, what: str) -> list:
    x = list(x)
    if len(x) != n:
        raise EvalError(f"{what}: {len(x)} entries for {n} predicted frames")
    return x


def _intrinsics_per_frame(intrinsics, gt_shapes) -> list[np.ndarray]:
    """N (3, 3) K: the average K at each gt size (None), one K for all, or one per frame."""
    n = len(gt_shapes)
    if intrinsics is None:
        return [camera.intrinsics(*s, dtype=np.float64) for s in gt_shapes]
    intrinsics = np.asarray(intrinsics, np.float64)
    if intrinsics.shape == (3, 3):
        return [intrinsics] * n
    if intrinsics.shape == (n, 3, 3):
        return list(intrinsics)
    raise EvalError(f"intrinsics must be (3, 3) or ({n}, 3, 3), got {intrinsics.shape}")


def _dgc_summary(dgc_scale, dgc_valid, ground_ratio, gt_ratios, fallback) -> dict[str, Any]:
    n = len(dgc_scale)
    rel = np.abs(dgc_scale - np.asarray(gt_ratios)) / np.asarray(gt_ratios)
    return {
        "num_valid": int(dgc_valid.sum()),
        "num_invalid": int(n - dgc_valid.sum()),
        "fallback_scale": fallback,
        "scale_stats": ratio_stats(dgc_scale[dgc_valid]),
        "ground_ratio_median": float(np.nanmedian(ground_ratio)),
        "ground_ratio_min": float(np.nanmin(ground_ratio)),
        "frames_over_1.03pct": int(np.sum(ground_ratio > DEFAULT_MIN_GROUND_RATIO)),
        "median_abs_rel_scale_error_vs_gt": float(np.nanmedian(rel))
        if np.isfinite(rel).any()
        else float("nan"),
    }


def evaluate_predictions(
    pred_disps,
    gt_depths,
    *,
    use_crop: bool = True,
    scaling: str = "gt",
    pred_depth_scale_factor: float = 1.0,
    object_masks=None,
    intrinsics=None,
    cam_height: float = KITTI_CAMERA_HEIGHT,
    report_dgc: bool | None = None,
    s_max_deg: float = 5.0,
    dgc_min_ground_ratio: float = 0.0,
    dgc_method: str = "paper",
    batch_size: int = 16,
    frame_names: Sequence[str] | None = None,
    scale_scope: str = "frame",
    min_depth: float = M.MIN_DEPTH,
    max_depth: float = M.MAX_DEPTH,
) -> dict[str, Any]:
    """The protocol on arrays: N disparities (h_i, w_i) against N ground-truth maps (H_i, W_i).

    ``D = pred_depth_scale_factor / resize(disp)``; ``use_crop`` picks the Eigen mask (else
    ``D* > 0``); ``scaling`` gt / dgc / disable; ``object_masks`` (H_i, W_i) restrict the scored
    pixels; ``intrinsics`` for DGC: None (the average K), (3, 3) or (N, 3, 3) at the gt sizes;
    ``report_dgc`` runs DGC for the CSV under any scaling; ``scale_scope`` "drive" gives a drive's
    frames (by ``frame_names``, the split lines) one median scale. Returns ``metrics`` (mean over
    frames), ``mean_errors`` (7,), ``num_frames``, ``num_evaluated``, ``scale_ratios``,
    ``gt_scale_ratios``, ``dgc`` (summary or None) and ``per_frame`` (records of CSV_FIELDS).
    """
    if scaling not in ("gt", "dgc", "disable"):
        raise EvalError(f"--scaling {scaling!r} is not one of gt, dgc, disable")
    if scale_scope not in SCALE_SCOPES:
        raise EvalError(f"--scale_scope {scale_scope!r} is not one of {', '.join(SCALE_SCOPES)}")
    if scale_scope == "drive" and frame_names is None:
        raise EvalError(
            "--scale_scope drive needs the frames' names (split lines) to group them by drive"
        )
    n = len(pred_disps)
    if n == 0:
        raise EvalError("no predicted frames to evaluate")
    gt_depths = _as_list(gt_depths, n, "gt_depths")
    gt_shapes = []
    for i, g in enumerate(gt_depths):
        if np.ndim(g) != 2:
            raise EvalError(f"gt_depths[{i}] must be (H, W), got shape {np.shape(g)}")
        gt_shapes.append(np.shape(g))
    check_disparities(pred_disps, frame_names)
    if object_masks is not None:
        object_masks = _as_list(object_masks, n, "object_masks")
        for i, m in enumerate(object_masks):
            if np.shape(m) != gt_shapes[i]:
                raise EvalError(
                    f"object mask {i} has shape {np.shape(m)}, its ground truth {gt_shapes[i]}"
                )
    names = list(frame_names) if frame_names is not None else [""] * n

    run_dgc = scaling == "dgc" if report_dgc is None else (report_dgc or scaling == "dgc")
    dgc_scale = np.full(n, np.nan)
    ground_ratio = np.full(n, np.nan)
    dgc_valid = np.zeros(n, bool)
    filled, fallback = dgc_scale, float("nan")  # DGC scales with the invalid frames' fallback
    if run_dgc:
        dgc_scale, ground_ratio, dgc_valid = dgc_pass(
            pred_disps,
            gt_shapes,
            pred_depth_scale_factor,
            _intrinsics_per_frame(intrinsics, gt_shapes),
            cam_height,
            s_max_deg,
            dgc_min_ground_ratio,
            batch_size,
            dgc_method,
        )
        dgc_scale = np.where(dgc_valid, dgc_scale, np.nan)
        filled, fallback = fill_invalid(dgc_scale, dgc_valid)

    def depth_and_mask(i):
        gt = np.asarray(gt_depths[i], np.float64)
        disp = resize_disp(pred_disps[i], *gt.shape)
        with np.errstate(divide="ignore"):
            pred = pred_depth_scale_factor / disp.astype(np.float64)
        return gt, pred, M.valid_mask(gt, use_crop, min_depth, max_depth)

    # Scales known before scoring: DGC's, and with one scale per drive the drives' medians (gt:
    # its own pass over the frames, needed before any frame is scored). Else per frame, below.
    preset, drive_gt = None, scale_scope == "drive" and scaling == "gt"
    if drive_gt:
        preset = [M.median_scale(g[m], p[m]) for g, p, m in map(depth_and_mask, range(n))]
        scales = drive_medians(preset, names, fallback)
    elif scaling == "dgc":
        scales = drive_medians(dgc_scale, names, fallback) if scale_scope == "drive" else filled

    records, errors, applied, gt_ratios = [], [], [], []
    for i in range(n):
        gt, pred, mask = depth_and_mask(i)
        gt_scale = preset[i] if drive_gt else M.median_scale(gt[mask], pred[mask])
        gt_ratios.append(gt_scale)
        if scaling == "dgc" or drive_gt:
            scale = float(scales[i])
        else:
            scale = gt_scale if scaling == "gt" else 1.0
        applied.append(scale)
        if object_masks is not None:
            mask = mask & np.asarray(object_masks[i], bool)
        npix = int(mask.sum())
        if npix > 0 and np.isfinite(scale):
            e = M.compute_errors(gt[mask], M.clip_depth(pred[mask] * scale, min_depth, max_depth))
            errors.append(e)
        else:
            e = np.full(len(M.METRIC_NAMES), np.nan)
        records.append(
            {
                "frame": i,
                "name": names[i],
                "ground_ratio": float(ground_ratio[i]),
                "dgc_scale": float(dgc_scale[i]),
                "gt_scale": float(gt_scale),
                "dgc_valid": bool(dgc_valid[i]),
                "scale": float(scale),
                "num_pixels": npix,
                **M.metrics_dict(e),
            }
        )

    mean = np.mean(errors, axis=0) if errors else np.full(len(M.METRIC_NAMES), np.nan)
    return {
        "metrics": M.metrics_dict(mean),
        "mean_errors": mean,
        "num_frames": n,
        "num_evaluated": len(errors),
        "scaling": scaling,
        "scale_scope": scale_scope,
        "scale_ratios": ratio_stats(applied),
        "gt_scale_ratios": ratio_stats(gt_ratios),
        "dgc": _dgc_summary(dgc_scale, dgc_valid, ground_ratio, gt_ratios, fallback)
        if run_dgc
        else None,
        "per_frame": records,
    }


def _external_disparities(cfg: EvalConfig, split: EvalSplit, log) -> tuple[np.ndarray, Path]:
    """``--ext_disp_to_eval`` (reordered under ``--eval_eigen_to_benchmark``) and its folder."""
    ext = Path(cfg.ext_disp_to_eval).expanduser()
    log(f"-> Loading predictions from {ext}")
    pred_disps = load_ext_disps(ext)
    if cfg.eval_eigen_to_benchmark:
        pred_disps = eigen_to_benchmark(pred_disps, split.splits_dir, ext)
    return pred_disps, ext.parent


def _network_disparities(
    cfg: EvalConfig, split: EvalSplit, log
) -> tuple[np.ndarray, EvalConfig, Path]:
    """The network's disparities on the split; ``cfg`` takes the model's learned metric scale as
    its factor unless one is given or ``--no_metric_scale``."""
    if not cfg.load_weights_folder:
        raise EvalError("give --load_weights_folder (a checkpoint) or --ext_disp_to_eval (a .npy)")
    weights = load_weights(cfg.load_weights_folder, cfg.num_layers, cfg.decoder)
    meta = weights["meta"]
    learned = meta.get("metric_scale")
    if learned and cfg.pred_depth_scale_factor == 1.0 and not cfg.no_metric_scale:
        log(f"   Scaling by the model's learned metric scale {learned:.4g}")
        cfg = cfg.replace(pred_depth_scale_factor=float(learned))
    height, width = input_size(cfg.height, cfg.width, meta)
    log(f"-> Loading weights from {cfg.load_weights_folder}")
    resize_filter = cfg.resize_filter or (
        "area" if cfg.eval_split in SYNTHETIC_SPLITS else "lanczos"
    )
    dataset = split.images(height, width, png=cfg.png, resize_filter=resize_filter)
    log(f"-> Computing predictions with size {width}x{height}")
    pred_disps = predict_disparities(
        weights,
        dataset,
        height=height,
        width=width,
        **{k: getattr(cfg, k) for k in NETWORK_FLAGS},
        conv_backend=parse_backend(cfg.conv_backend, os.environ),  # $DNET_ONEDNN_*: read here
        num_layers=meta["num_layers"],
        dcp=meta["dcp"],
    )
    return pred_disps, cfg, Path(cfg.load_weights_folder).expanduser()


def evaluate(cfg: EvalConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run ``python -m dnet_jax.evaluate`` for ``cfg``: the :func:`evaluate_predictions` dict plus
    ``out_dir``/``json``/``csv`` paths (or ``{"benchmark_dir": …}`` / ``{"pred_disps": …}``)."""
    log = log or ((lambda s: None) if cfg.quiet else print)
    cfg = check_eval_config(cfg)
    if cfg.eval_stereo:
        log(f"   Stereo evaluation - disabling median scaling, scaling by {STEREO_SCALE_FACTOR}")
    name = "eigen_benchmark" if cfg.eval_eigen_to_benchmark else cfg.eval_split
    split = EvalSplit.open(cfg.eval_split, cfg.data_path, cfg.splits_dir, log, name)

    # 1. predict
    if cfg.ext_disp_to_eval:
        pred_disps, default_out = _external_disparities(cfg, split, log)
    else:
        pred_disps, cfg, default_out = _network_disparities(cfg, split, log)
    tag = (
        f"eval_{name}_{cfg.scaling}"
        + ("_drive" if cfg.scale_scope == "drive" else "")
        + ("_object" if cfg.eval_object else "")
    )
    out_dir = Path(cfg.out_dir).expanduser() if cfg.out_dir else default_out / tag
    if len(pred_disps) != len(split.lines) and name != "benchmark":
        raise EvalError(
            f"{len(pred_disps)} predicted frames for {len(split.lines)} lines of the {name} split"
        )
    if cfg.save_pred_disps:
        out_dir.mkdir(parents=True, exist_ok=True)
        p = out_dir / f"disps_{cfg.eval_split}_split.npy"
        log(f"-> Saving predicted disparities to {p}")
        np.save(p, pred_disps)
    if cfg.no_eval:
        log("-> Evaluation disabled. Done.")
        return {"pred_disps": pred_disps, "out_dir": out_dir}
    if name == "benchmark":
        save_dir = write_benchmark_pngs(pred_disps, out_dir, benchmark_scales(pred_disps, cfg))
        log(
            f"-> Saved benchmark predictions to {save_dir}; no ground truth for the benchmark, "
            "not evaluating."
        )
        return {"benchmark_dir": save_dir, "out_dir": out_dir}

    # 2. the split's truth, masks and K
    gt_depths = split.gt_depths(log)
    if len(gt_depths) != len(pred_disps):
        raise EvalError(
            f"{split.gt_path} has {len(gt_depths)} frames, the predictions {len(pred_disps)}"
        )
    object_masks = split.object_masks(cfg.object_mask_dir) if cfg.eval_object else None
    run_dgc = cfg.scaling == "dgc" or not cfg.no_dgc_report
    intrinsics = None
    if run_dgc and cfg.dgc_intrinsics == "calib":
        intrinsics = split.calib_intrinsics([g.shape for g in gt_depths])

    # 3. scale and score
    log("-> Evaluating" + ("" if cfg.eval_stereo else f" (mono, scaling: {cfg.scaling})"))
    result = evaluate_predictions(
        pred_disps,
        gt_depths,
        use_crop=name in CROP_SPLITS,
        object_masks=object_masks,
        intrinsics=intrinsics,
        report_dgc=run_dgc,
        frame_names=split.lines,
        **{k: getattr(cfg, k) for k in SCALING_FLAGS},
    )

    # 4. results
    settings = dict(
        dataclasses.asdict(cfg),
        data_path=str(split.root),
        splits_dir=str(split.splits_dir),
        protocol="eigen (1e-3 < D* < 80, Garg crop)" if name in CROP_SPLITS else "D* > 0",
    )
    json_path, csv_path = write_results(result, out_dir, settings)
    print_results(result, print)
    log(f"-> Wrote {json_path} and {csv_path}")
    return dict(result, out_dir=out_dir, json=json_path, csv=csv_path)
