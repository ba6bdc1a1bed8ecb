"""``python -m dnet_jax.evaluate``: depth evaluation with GT median scaling or DGC metric scaling.

Flags keep the names of Monodepth2/DNet ``evaluate_depth.py`` (new ones say "new" in their help).

Protocol, per frame i (Monodepth2 / DNet):

1. the predicted disparity (network output ``1/D_rel`` or ``--ext_disp_to_eval``) is resized to the
   ground-truth size with ``cv2.resize`` (bilinear) and ``D = pred_depth_scale_factor / disp``;
2. valid pixels: ``1e-3 < D* < 80`` inside the Garg crop for ``eigen`` and ``synthetic`` (the
   synthetic set is KITTI-shaped, so it is scored under the Eigen protocol), ``D* > 0`` for the
   other KITTI splits; with ``--eval_object`` only pixels inside the frame's object mask;
3. the scale ``r``: ``gt``: ``median(D*)/median(D)`` over the valid pixels (before the object mask,
   as the reference); ``dgc``: ``f_t = h_R/h_M`` from DGC run on ``D`` at ground-truth resolution
   with ``K`` at that resolution (``--dgc_intrinsics average``: Monodepth2's normalised average K,
   as DNet; ``calib``: the drive's ``P_rect``); ``disable``: 1;
4. ``clip(r·D, 1e-3, 80)`` and the seven metrics; the table is their mean over frames.

``--scale_scope drive`` (new; default ``frame``, the protocol above) gives every frame of a drive one
scale, ``r_d = median_{i in d} r_i`` over the drive's frames (the split line's folder): for ``gt``
the per-frame median ratios, for ``dgc`` the valid per-frame DGC scales (a drive with none takes
the fallback below). With ground truth it measures how scale-consistent the depth is across a
drive; with DGC it is metric scale without ground truth that one bad frame (no visible ground, a
vehicle filling the view) cannot spoil. ``scale`` in the CSV is the applied one.

The scale is a property of the frame: with ``--eval_object`` it is still computed on the whole
frame (gt: all valid pixels, as the reference; dgc: the ground), and only the metrics are restricted
to object pixels (DNet applies the mask in gt mode only; here it applies in every mode).

DGC's input depth is clipped to [1e-6, 1e4] (zero or infinite disparities, e.g. sky in ``1/gt``,
must not invalidate a frame). A frame with no ground point (``valid`` false) falls back to the
median DGC scale of the valid frames (1.0 if none); the CSV flags it. ``--dgc_min_ground_ratio``
(default 0: any ground point gives a scale, as the reference) marks sparser frames invalid too; the
paper finds DGC reliable above a 1.03 % ground-point ratio, reported per frame in the CSV.

Ground truth: ``<splits_dir>/<split>/gt_depths.npz`` (key ``data``, as Monodepth2's
``export_gt_depth``). For ``synthetic`` it is exported from the exact truth when absent.

Outputs in ``--out_dir`` (default ``<weights folder or ext-disp folder>/eval_<split>_<scaling>``):
``metrics.json`` (the seven metrics, scale-ratio statistics, the DGC summary, the settings) and
``per_frame.csv`` (frame, ground_ratio, dgc_scale, gt_scale, dgc_valid, scale, num_pixels and the
seven metrics per frame). The ``benchmark`` split has no ground truth: it writes the uint16 PNGs
(``depth·256``) the KITTI server takes to ``<out_dir>/benchmark_predictions``.

Importable: :func:`evaluate_predictions` (arrays in, results out) and :func:`evaluate` (a config).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np

from dnet_jax.config import resolve_data_path
from dnet_jax.data.pipeline import pad_batch
from dnet_jax.data.splits import eval_split_file, resolve_splits_dir
from dnet_jax.evaluation.results import json_safe
from dnet_jax.camera import intrinsics
from dnet_jax.cli import parser_from_dataclass

from dnet_jax import metrics as M

STEREO_SCALE_FACTOR = 5.4  # KITTI baseline 0.54 m over the nominal 0.1 of stereo training
# Monodepth2's normalised average KITTI intrinsics: rows 0/1 are multiplied by W/H.
BENCHMARK_SIZE = (352, 1216)
SCALE_SCOPES = ("frame", "drive")
DGC_MIN_DEPTH, DGC_MAX_DEPTH = (
    1e-6,
    1e4,
)  # DGC's input depth is clipped to this range  # (H, W) of the KITTI depth-prediction benchmark images
SPLITS = ("synthetic", "eigen", "eigen_benchmark", "benchmark", "odom_9", "odom_10")
CROP_SPLITS = ("eigen", "synthetic")  # splits scored with the Eigen protocol (range + Garg crop)
CSV_FIELDS = (
    "frame",
    "name",
    "ground_ratio",
    "dgc_scale",
    "gt_scale",
    "dgc_valid",
    "scale",
    "num_pixels",
) + M.METRIC_NAMES


class EvalError(ValueError):
    """Bad input to the evaluation; the message is one line naming the file, flag or value."""


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    load_weights_folder: str = ""
    eval_mono: bool = False
    eval_stereo: bool = False
    eval_split: str = "synthetic"
    data_path: str = ""
    splits_dir: str = ""
    png: bool = False
    resize_filter: str = ""
    height: int = 0
    width: int = 0
    batch_size: int = 16
    num_layers: int = 0
    decoder: str = ""
    min_depth: float = 0.1
    max_depth: float = 100.0
    scaling: str = "gt"
    cam_height: float = 1.65
    dgc_intrinsics: str = "average"
    s_max_deg: float = 5.0
    dgc_min_ground_ratio: float = 0.0
    dgc_method: str = "paper"
    scale_scope: str = "frame"
    no_dgc_report: bool = False
    post_process: bool = False
    ext_disp_to_eval: str = ""
    save_pred_disps: bool = False
    no_eval: bool = False
    eval_eigen_to_benchmark: bool = False
    eval_object: bool = False
    object_mask_dir: str = ""
    pred_depth_scale_factor: float = 1.0
    no_metric_scale: bool = False
    out_dir: str = ""
    quiet: bool = False

    def replace(self, **kw) -> "EvalConfig":
        return dataclasses.replace(self, **kw)


HELP = {
    "load_weights_folder": "DNet/orbax checkpoint, training checkpoint or folder of reference .pth files",
    "eval_mono": "mono evaluation (scaling by --scaling); the default when neither is given",
    "eval_stereo": "stereo evaluation: no median scaling, depths x5.4",
    "eval_split": "which split to run eval on",
    "data_path": "dataset root (default: the synthetic set, generated when absent)",
    "splits_dir": "new: folder of split files (default: <data_path>/splits for synthetic, else ./splits "
    "as fetched by `python -m dnet_jax.data.splits`)",
    "png": "if set, reads raw KITTI png files (instead of jpgs)",
    "resize_filter": "new: area (cv2 INTER_AREA) or lanczos (PIL's Lanczos chained, as the "
    "reference) (default: area for --eval_split synthetic, else lanczos)",
    "height": "network input height (default: the weights', else 192)",
    "width": "network input width (default: the weights', else 640)",
    "batch_size": "new: evaluation batch size (network and DGC)",
    "num_layers": "number of resnet layers (default: the weights')",
    "decoder": "new: dcp or baseline (default: the weights')",
    "min_depth": "minimum depth of the network's disparity range",
    "max_depth": "maximum depth of the network's disparity range",
    "scaling": "which scaling method to run eval on",
    "cam_height": "camera height h_R through calibration (metres)",
    "dgc_intrinsics": "new: K given to DGC: 'average' (Monodepth2's normalised K, as DNet) or 'calib' "
    "(the drive's P_rect), both at ground-truth resolution",
    "s_max_deg": "new: DGC ground-normal tolerance S_max (degrees)",
    "dgc_min_ground_ratio": "new: DGC frames under this ground-point ratio count as invalid (default 0)",
    "dgc_method": "new: DGC's ground: 'paper' (normals within S_max, as DNet) or 'robust' (a fitted "
    "ground plane, robust to camera pitch and roll, noise and walls)",
    "scale_scope": "new: 'frame' (one scale per frame, the protocol) or 'drive' (each frame takes the "
    "median of its drive's per-frame scales)",
    "no_dgc_report": "new: skip DGC when --scaling is not dgc (CSV dgc columns empty)",
    "post_process": "flip post-processing from the original monodepth paper",
    "ext_disp_to_eval": "optional path to a .npy disparities file (N, h, w) to evaluate",
    "save_pred_disps": "if set saves predicted disparities",
    "no_eval": "if set disables evaluation",
    "eval_eigen_to_benchmark": "evaluate eigen-split predictions from --ext_disp_to_eval on eigen_benchmark",
    "eval_object": "evaluate on object pixels only (--object_mask_dir)",
    "object_mask_dir": "masks <dir>/<folder>/<frame:010d>.npy (default for synthetic: the dataset's)",
    "pred_depth_scale_factor": "multiply predictions by this (stereo: 5.4; default: the "
    "model's learned metric scale, 1 for a model without one)",
    "no_metric_scale": "new: ignore the model's learned metric scale (relative depth)",
    "out_dir": "new: folder for metrics.json, per_frame.csv and benchmark PNGs",
    "quiet": "new: print only the table",
}


def build_parser() -> argparse.ArgumentParser:
    choices = {
        "eval_split": SPLITS,
        "resize_filter": ("", "area", "lanczos"),
        "scaling": ("gt", "dgc", "disable"),
        "scale_scope": SCALE_SCOPES,
        "dgc_intrinsics": ("average", "calib"),
        "dgc_method": ("paper", "robust"),
        "decoder": ("", "dcp", "baseline"),
        "num_layers": (0, 18, 34, 50, 101, 152),
    }
    return parser_from_dataclass(
        EvalConfig, "python -m dnet_jax.evaluate", __doc__.splitlines()[0], HELP, choices
    )


def parse_args(argv=None) -> EvalConfig:
    return EvalConfig(**vars(build_parser().parse_args(argv)))


# ----------------------------------------------------------------------------------------------
# Pieces of the protocol


def average_intrinsics(height: int, width: int) -> np.ndarray:
    """Monodepth2's average K in pixels of (height, width): row 0 × W, row 1 × H. (3, 3)."""
    return intrinsics(height, width, dtype=np.float64)


def batch_post_process_disparity(l_disp: np.ndarray, r_disp: np.ndarray) -> np.ndarray:
    """Monodepth's flip post-processing of (N, H, W) disparities.

    ``r_disp`` is the prediction on the flipped image, flipped back. With ``x`` in [0, 1] across the
    width, ``m_l(x) = 1 − clip(20 (x − 0.05), 0, 1)`` and ``m_r(x) = m_l(1 − x)``:
    ``d = m_r·d_l + m_l·d_r + (1 − m_l − m_r)·(d_l + d_r)/2`` — the 5 % border columns take the
    view that sees them, the rest the mean.
    """
    l_disp = np.asarray(l_disp)
    r_disp = np.asarray(r_disp)
    if l_disp.shape != r_disp.shape or l_disp.ndim != 3:
        raise ValueError(
            f"post-processing needs two (N, H, W) disparities, got {l_disp.shape} and {r_disp.shape}"
        )
    w = l_disp.shape[2]
    x = np.linspace(0.0, 1.0, w)
    m_l = 1.0 - np.clip(20.0 * (x - 0.05), 0.0, 1.0)
    m_r = m_l[::-1]
    mean = 0.5 * (l_disp + r_disp)
    return (m_r * l_disp + m_l * r_disp + (1.0 - m_l - m_r) * mean).astype(l_disp.dtype)


def resize_disp(disp: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) disparity -> (height, width) by ``cv2.resize`` (bilinear), as the reference."""
    disp = np.asarray(disp, np.float32)
    if disp.shape == (height, width):
        return disp
    return cv2.resize(disp, (width, height))


def ratio_stats(ratios) -> dict[str, float]:
    """Monodepth2's ``Scaling ratios | med | std`` (std of ratios / med) plus mean, min, max, n."""
    r = np.asarray([x for x in ratios if np.isfinite(x)], np.float64)
    if r.size == 0:
        return {
            "median": float("nan"),
            "std": float("nan"),
            "mean": float("nan"),
            "min": float("nan"),
            "max": float("nan"),
            "n": 0,
        }
    med = float(np.median(r))
    return {
        "median": med,
        "std": float(np.std(r / med)),
        "mean": float(r.mean()),
        "min": float(r.min()),
        "max": float(r.max()),
        "n": int(r.size),
    }


def drive_medians(scales, names: Sequence[str], fallback: float) -> np.ndarray:
    """``r_d = median_{i in d} r_i`` for every frame i of drive d (the first word of its split line),
    over the finite r_i; a drive with none takes ``fallback``. (N,) -> (N,)."""
    scales = np.asarray(scales, np.float64)
    drive = np.array([(str(nm).split() or [""])[0] for nm in names])
    out = np.empty_like(scales)
    for d in set(drive):
        sel = drive == d
        vals = scales[sel][np.isfinite(scales[sel])]
        out[sel] = float(np.median(vals)) if vals.size else fallback
    return out


def _as_list(x, n: int, what: str) -> list:
    x = list(x)
    if len(x) != n:
        raise EvalError(f"{what}: {len(x)} entries for {n} predicted frames")
    return x


def _dgc_pass(
    pred_disps,
    gt_shapes,
    scale_factor,
    intrinsics,
    cam_height,
    s_max_deg,
    min_ground_ratio,
    batch_size,
    method="paper",
):
    """DGC on ``D = scale_factor / resize(disp)`` at each ground-truth size, frames batched by shape.

    Returns (scale, ground_ratio, valid) arrays (N,).
    """
    from dnet_jax import dgc

    n = len(pred_disps)
    scale = np.ones(n)
    ratio = np.zeros(n)
    valid = np.zeros(n, bool)
    i = 0
    while i < n:
        shape = gt_shapes[i]
        j = i
        while j < n and j - i < batch_size and gt_shapes[j] == shape:
            j += 1
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.stack(
                [scale_factor / resize_disp(pred_disps[k], *shape) for k in range(i, j)]
            )
        # zero / infinite disparities (e.g. sky in 1/gt) must not invalidate the whole frame
        depth = np.clip(
            np.nan_to_num(depth, nan=DGC_MAX_DEPTH, posinf=DGC_MAX_DEPTH),
            DGC_MIN_DEPTH,
            DGC_MAX_DEPTH,
        )
        K = np.stack([intrinsics[k] for k in range(i, j)]).astype(np.float32)
        if n > batch_size:  # one compiled batch size per shape
            depth, K = pad_batch(batch_size, depth, K)
        res = dgc.dgc_scale(
            depth,
            K,
            cam_height,
            s_max_deg=s_max_deg,
            min_ground_ratio=min_ground_ratio,
            method=method,
        )
        m = j - i
        scale[i:j] = np.asarray(res.scale)[:m]
        ratio[i:j] = np.asarray(res.ground_ratio)[:m]
        valid[i:j] = np.asarray(res.valid)[:m]
        i = j
    return scale, ratio, valid


def evaluate_predictions(
    pred_disps,
    gt_depths,
    *,
    use_crop: bool = True,
    scaling: str = "gt",
    pred_depth_scale_factor: float = 1.0,
    object_masks=None,
    intrinsics=None,
    cam_height: float = 1.65,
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
    """Score predicted disparities against ground-truth depth (the protocol of the module docstring).

    Args:
      pred_disps: (N, h, w) disparities (any positive scale), or a list of (h_i, w_i).
      gt_depths: N ground-truth maps (H_i, W_i), 0 where there is no measurement.
      use_crop: Eigen protocol (depth range + Garg crop) if True, else ``D* > 0``.
      scaling: "gt", "dgc" or "disable".
      pred_depth_scale_factor: multiplies every predicted depth first (stereo: 5.4).
      object_masks: optional N boolean (H_i, W_i) masks: only their pixels are scored.
      intrinsics: for DGC, None (average K at each gt size), one (3, 3) or N (3, 3) in pixels of the gt.
      report_dgc: run DGC even when ``scaling != "dgc"`` (default: only for dgc), for the CSV.
      frame_names: optional N names for the per-frame records (split lines "folder frame side").
      scale_scope: "frame", or "drive": each frame takes the median of the per-frame scales of the
        frames with the same folder (needs ``frame_names``).
    Returns:
      dict with ``metrics`` (name -> mean over scored frames), ``mean_errors`` (7,),
      ``num_frames``, ``num_evaluated``, ``scale_ratios`` (statistics of the applied scales),
      ``gt_scale_ratios``, ``dgc`` (summary or None) and ``per_frame`` (list of dicts, CSV_FIELDS).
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
        g = np.asarray(g)
        if g.ndim != 2:
            raise EvalError(f"gt_depths[{i}] must be (H, W), got shape {g.shape}")
        gt_shapes.append(g.shape)
    for i, d in enumerate(pred_disps[:1]):
        if np.asarray(d).ndim != 2:
            raise EvalError(
                f"predicted disparities must be (N, h, w), got frames of shape {np.shape(d)}"
            )
    for i, d in enumerate(
        pred_disps
    ):  # a NaN / negative prediction must not turn into a silent NaN table
        d = np.asarray(d)
        bad = int(np.sum(~np.isfinite(d) | (d < 0)))
        if bad or not np.any(d > 0):
            what = f"{bad} NaN, inf or negative values" if bad else "no positive value"
            name = f" ({frame_names[i]})" if frame_names is not None else ""
            raise EvalError(
                f"predicted disparity of frame {i}{name} has {what}: disparities must be "
                f"finite and >= 0"
            )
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
    fallback = float("nan")
    if run_dgc:
        if intrinsics is None:
            Ks = [average_intrinsics(*s) for s in gt_shapes]
        else:
            intrinsics = np.asarray(intrinsics, np.float64)
            if intrinsics.shape == (3, 3):
                Ks = [intrinsics] * n
            elif intrinsics.shape == (n, 3, 3):
                Ks = list(intrinsics)
            else:
                raise EvalError(f"intrinsics must be (3, 3) or ({n}, 3, 3), got {intrinsics.shape}")
        dgc_scale, ground_ratio, dgc_valid = _dgc_pass(
            pred_disps,
            gt_shapes,
            pred_depth_scale_factor,
            Ks,
            cam_height,
            s_max_deg,
            dgc_min_ground_ratio,
            batch_size,
            dgc_method,
        )
        dgc_scale = np.where(dgc_valid, dgc_scale, np.nan)
        fallback = float(np.median(dgc_scale[dgc_valid])) if dgc_valid.any() else 1.0

    def depth_and_mask(i):
        gt = np.asarray(gt_depths[i], np.float64)
        disp = resize_disp(pred_disps[i], *gt.shape)
        with np.errstate(divide="ignore"):
            pred = pred_depth_scale_factor / disp.astype(np.float64)
        return gt, pred, M.valid_mask(gt, use_crop, min_depth, max_depth)

    # Scales known before scoring: DGC's, and with one scale per drive the drives' medians (gt: its
    # own pass over the frames, needed before any frame is scored). Otherwise per frame, in the loop.
    preset, drive_gt = None, scale_scope == "drive" and scaling == "gt"
    if drive_gt:
        preset = [M.median_scale(g[m], p[m]) for g, p, m in map(depth_and_mask, range(n))]
        scales = drive_medians(preset, names, fallback)
    elif scaling == "dgc":
        scales = (
            drive_medians(np.where(dgc_valid, dgc_scale, np.nan), names, fallback)
            if scale_scope == "drive"
            else np.where(dgc_valid, dgc_scale, fallback)
        )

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
        rec = {
            "frame": i,
            "name": names[i],
            "ground_ratio": float(ground_ratio[i]),
            "dgc_scale": float(dgc_scale[i]),
            "gt_scale": float(gt_scale),
            "dgc_valid": bool(dgc_valid[i]),
            "scale": float(scale),
            "num_pixels": npix,
        }
        if npix > 0 and np.isfinite(scale):
            e = M.compute_errors(gt[mask], M.clip_depth(pred[mask] * scale, min_depth, max_depth))
            errors.append(e)
        else:
            e = np.full(len(M.METRIC_NAMES), np.nan)
        rec.update(M.metrics_dict(e))
        records.append(rec)

    mean = np.mean(errors, axis=0) if errors else np.full(len(M.METRIC_NAMES), np.nan)
    dgc_summary = None
    if run_dgc:
        rel = np.abs(dgc_scale - np.asarray(gt_ratios)) / np.asarray(gt_ratios)
        dgc_summary = {
            "num_valid": int(dgc_valid.sum()),
            "num_invalid": int(n - dgc_valid.sum()),
            "fallback_scale": fallback,
            "scale_stats": ratio_stats(dgc_scale[dgc_valid]),
            "ground_ratio_median": float(np.nanmedian(ground_ratio)),
            "ground_ratio_min": float(np.nanmin(ground_ratio)),
            "frames_over_1.03pct": int(np.sum(ground_ratio > 0.0103)),
            "median_abs_rel_scale_error_vs_gt": float(np.nanmedian(rel))
            if np.isfinite(rel).any()
            else float("nan"),
        }
    return {
        "metrics": M.metrics_dict(mean),
        "mean_errors": mean,
        "num_frames": n,
        "num_evaluated": len(errors),
        "scaling": scaling,
        "scale_scope": scale_scope,
        "scale_ratios": ratio_stats(applied),
        "gt_scale_ratios": ratio_stats(gt_ratios),
        "dgc": dgc_summary,
        "per_frame": records,
    }


# ----------------------------------------------------------------------------------------------
# Writing results


def write_results(
    result: dict, out_dir: str | Path, settings: dict | None = None
) -> tuple[Path, Path]:
    """``metrics.json`` (everything but the per-frame records, plus ``settings``) and ``per_frame.csv``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = {k: v for k, v in result.items() if k not in ("per_frame", "mean_errors")}
    summary["settings"] = settings or {}
    json_path = out / "metrics.json"
    json_path.write_text(json.dumps(json_safe(summary), indent=1))
    csv_path = out / "per_frame.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for rec in result["per_frame"]:
            w.writerow(
                {
                    k: ("" if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in rec.items()
                }
            )
    return json_path, csv_path


def write_benchmark_pngs(pred_disps, out_dir: str | Path, depth_scale=STEREO_SCALE_FACTOR) -> Path:
    """KITTI depth-benchmark submission: ``{i:010d}.png`` uint16 = clip(s/disp, 0, 80)·256 at 352×1216.

    ``depth_scale`` is a scalar or one value per frame (e.g. DGC scales times a factor).
    """
    save_dir = Path(out_dir) / "benchmark_predictions"
    save_dir.mkdir(parents=True, exist_ok=True)
    s = np.broadcast_to(np.asarray(depth_scale, np.float64), (len(pred_disps),))
    h, w = BENCHMARK_SIZE
    for i, disp in enumerate(pred_disps):
        depth = np.clip(s[i] / resize_disp(disp, h, w).astype(np.float64), 0, 80)
        cv2.imwrite(str(save_dir / f"{i:010d}.png"), np.uint16(depth * 256))
    return save_dir


def print_results(result: dict, log: Callable[[str], None] = print) -> None:
    """The reference's lines: scaling ratios (when scaled), the metric header and the ``&`` row."""
    if result["scaling"] != "disable":
        s = result["scale_ratios"]
        log(" Scaling ratios | med: {:0.3f} | std: {:0.3f}".format(s["median"], s["std"]))
    if result.get("dgc"):
        d = result["dgc"]
        log(
            f" DGC | valid frames: {d['num_valid']}/{result['num_frames']} | median ground ratio: "
            f"{d['ground_ratio_median']:.4f} | median |f_dgc - f_gt|/f_gt: {d['median_abs_rel_scale_error_vs_gt']:.4f}"
        )
    log("\n" + M.format_table(result["mean_errors"]))


# ----------------------------------------------------------------------------------------------
# The command


def _readlines(path: Path) -> list[str]:
    if not path.is_file():
        raise EvalError(
            f"split file {path} does not exist (check --splits_dir / --eval_split; KITTI "
            f"splits: python -m dnet_jax.data.splits --download {path.parent.parent})"
        )
    lines = [line.rstrip("\n") for line in path.read_text().splitlines() if line.strip()]
    for i, line in enumerate(lines, 1):  # 'folder frame [side]' (benchmark: 'image N')
        parts = line.split()
        if len(parts) < 2 or not parts[1].lstrip("-").isdigit():
            raise EvalError(f"{path}: line {i} {line!r}: expected 'folder frame [side]'")
    return lines


def _load_gt(path: Path) -> list[np.ndarray]:
    if not path.is_file():
        raise EvalError(
            f"ground-truth file {path} does not exist (export it with "
            f"`python -m dnet_jax.data.export_gt`)"
        )
    try:
        with np.load(path, fix_imports=True, encoding="latin1", allow_pickle=True) as z:
            data = z["data"]
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one bad-input message
        raise EvalError(
            f"ground-truth file {path} is unreadable ({type(exc).__name__}: {exc})"
        ) from None
    return [np.asarray(d, np.float32) for d in data]


def _load_ext_disps(path: Path) -> np.ndarray:
    if not path.is_file():
        raise EvalError(f"--ext_disp_to_eval {path} does not exist")
    try:
        disps = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001
        raise EvalError(f"--ext_disp_to_eval {path} is not a readable .npy array ({exc})") from None
    if disps.ndim == 4 and disps.shape[-1] == 1:
        disps = disps[..., 0]
    if disps.ndim != 3 or not np.issubdtype(disps.dtype, np.number):
        raise EvalError(
            f"--ext_disp_to_eval {path} must hold (N, H, W) disparities, got {disps.dtype} "
            f"{disps.shape}"
        )
    bad = ~np.isfinite(disps) | (disps < 0)
    if bad.any():
        i = int(np.argmax(bad.any(axis=(1, 2))))
        raise EvalError(
            f"--ext_disp_to_eval {path}: frame {i} has {int(bad[i].sum())} NaN, inf or negative "
            f"disparities ({int(bad.sum())} in all); disparities must be finite and >= 0"
        )
    return disps.astype(np.float32)


def _load_object_masks(mask_dir: Path | None, lines: list[str], root: Path) -> list[np.ndarray]:
    """One boolean mask per line: ``<mask_dir>/<folder>/<frame:010d>.npy`` (the reference's layout)
    or ``.png`` (non-zero = object); without ``mask_dir``, the synthetic set's vehicle masks."""
    masks = []
    for line in lines:
        folder, frame = line.split()[:2]
        if mask_dir is None:
            from dnet_jax.data import synthetic

            try:
                masks.append(synthetic.load_object_mask(root, folder, int(frame)) > 0)
            except FileNotFoundError as exc:
                raise EvalError(f"{exc} (--eval_object on the synthetic split)") from None
            continue
        base = mask_dir / folder / f"{int(frame):010d}"
        if base.with_suffix(".npy").is_file():
            masks.append(np.load(base.with_suffix(".npy")).astype(bool))
        elif base.with_suffix(".png").is_file():
            masks.append(cv2.imread(str(base.with_suffix(".png")), cv2.IMREAD_UNCHANGED) > 0)
        else:
            raise EvalError(f"object mask {base}.npy does not exist (check --object_mask_dir)")
    return masks


def _synthetic_truth_gt(root: Path, lines: list[str]) -> list[np.ndarray]:
    """Ground truth of synthetic lines from the dataset's exact dense truth (0 = sky)."""
    from dnet_jax.data import synthetic

    gt = []
    for line in lines:
        parts = line.split()
        try:
            t = synthetic.load_truth(
                root, parts[0], int(parts[1]), parts[2] if len(parts) > 2 else "l"
            )
        except FileNotFoundError as exc:
            raise EvalError(str(exc)) from None
        gt.append(np.asarray(t["depth"], np.float32))
    return gt


def _calib_intrinsics(
    root: Path, lines: list[str], gt_shapes, odometry: bool = False
) -> np.ndarray:
    """Each line's real calibration at its ground-truth size, (N, 3, 3).

    KITTI raw (and the synthetic set): ``P_rect_0{2,3}`` of ``<root>/<date>/calib_cam_to_cam.txt``
    (camera 2 for side l, 3 for r), in pixels of ``S_rect_0c``; odometry: ``P{2,3}`` of
    ``sequences/XX/calib.txt`` in pixels of the native image. Rows 0/1 are rescaled to the gt size.
    """
    from dnet_jax.data import kitti

    cache: dict = {}
    Ks = []
    for line, (gh, gw) in zip(lines, gt_shapes):
        folder, frame, side = kitti.parse_split_line(line)
        cam = kitti.SIDE_TO_CAM[side or "l"]
        key = (folder.split("/")[0] if not odometry else folder, cam)
        if key not in cache:
            if odometry:
                path = root / "sequences" / f"{int(folder):02d}" / "calib.txt"
                P = kitti.calib_matrix(kitti.read_calib_file(path), f"P{cam}", (3, 4), path)
                img = (
                    root / "sequences" / f"{int(folder):02d}" / f"image_{cam}" / f"{frame:06d}.png"
                )
                h, w = kitti.read_image(img).shape[:2]
            else:
                path = root / key[0] / "calib_cam_to_cam.txt"
                calib = kitti.read_calib_file(path)
                P = kitti.calib_matrix(calib, f"P_rect_0{cam}", (3, 4), path)
                s_key = f"S_rect_0{cam}" if f"S_rect_0{cam}" in calib else "S_rect_02"
                w, h = kitti.calib_matrix(calib, s_key, (2,), path)
            cache[key] = (np.asarray(P, np.float64)[:3, :3], float(h), float(w))
        K3, h, w = cache[key]
        K = K3.copy()
        K[0] *= gw / w
        K[1] *= gh / h
        Ks.append(K)
    return np.stack(Ks)


class _BenchmarkImages:
    """The KITTI depth-prediction test images: line ``image N`` -> ``<root>/image/%010d.png``."""

    def __init__(self, root: Path, lines: list[str], height: int, width: int, resize_filter: str):
        self.resize_filter = resize_filter
        self.paths = []
        for line in lines:
            folder, frame = line.split()[:2]
            p = root / folder / f"{int(frame):010d}.png"
            if not p.is_file():
                raise EvalError(
                    f"benchmark image {p} does not exist (--data_path should be "
                    "depth_selection/test_depth_prediction_anonymous)"
                )
            self.paths.append(p)
        self.height, self.width = height, width

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, i):
        from dnet_jax.data import kitti, pipeline

        raw = kitti.read_image(self.paths[i])
        return {
            "color_0": pipeline.resize_pyramid(
                raw, self.height, self.width, 1, resize_filter=self.resize_filter
            )[0][None]
        }


def predict_disparities(
    weights: dict,
    dataset,
    *,
    height: int,
    width: int,
    batch_size: int,
    post_process: bool,
    min_depth: float,
    max_depth: float,
    num_layers: int,
    dcp: bool,
) -> np.ndarray:
    """Network disparities ``1/D_rel`` (N, height, width) for every sample of ``dataset``.

    One jitted forward per batch (padded to ``batch_size``); with ``post_process`` the flipped
    batch runs alongside and Monodepth's flip averaging combines them.
    """
    from dnet_jax.inference.predictor import Predictor

    predictor = Predictor(
        weights["depth"], num_layers=num_layers, dcp=dcp, min_depth=min_depth, max_depth=max_depth
    )
    out = []
    n = len(dataset)
    for start in range(0, n, batch_size):
        idx = list(range(start, min(start + batch_size, n)))
        imgs = np.stack([_sample_image(dataset[i]) for i in idx]).astype(np.float32)
        if imgs.shape[1:3] != (height, width):
            raise EvalError(f"dataset returned {imgs.shape[1:3]} images, expected {height}x{width}")
        m = len(idx)
        if n > batch_size:
            (imgs,) = pad_batch(batch_size, imgs)
        if post_process:
            imgs = np.concatenate([imgs, imgs[:, :, ::-1]])
        depth = np.asarray(predictor(imgs)["depth"])[..., 0]
        disp = 1.0 / depth
        if post_process:
            half = disp.shape[0] // 2
            disp = batch_post_process_disparity(disp[:half], disp[half:, :, ::-1])
        out.append(disp[:m])
    return np.concatenate(out).astype(np.float32)


def _sample_image(sample: dict) -> np.ndarray:
    for key in ("color_0", ("color", 0, 0), "color"):
        if key in sample:
            img = np.asarray(sample[key])
            return img[0] if img.ndim == 4 else img
    raise EvalError(f"dataset sample has no colour image (keys: {sorted(map(str, sample))})")


def _make_dataset(cfg: EvalConfig, root: Path, lines: list[str], height: int, width: int):
    resize_filter = cfg.resize_filter or ("area" if cfg.eval_split == "synthetic" else "lanczos")
    if cfg.eval_split == "benchmark":
        return _BenchmarkImages(root, lines, height, width, resize_filter)
    from dnet_jax.data import kitti

    odom = cfg.eval_split in ("odom_9", "odom_10")
    cls = kitti.KITTIOdomDataset if odom else kitti.KITTIRAWDataset
    png = cfg.png or odom
    if cfg.eval_split == "synthetic" and not png:
        from dnet_jax.data import synthetic

        png = bool((synthetic.read_marker(root) or {}).get("png", False))
    ext = ".png" if png else ".jpg"
    try:
        return cls(
            str(root),
            lines,
            height,
            width,
            frame_ids=(0,),
            num_scales=1,
            is_train=False,
            img_ext=ext,
            load_depth=False,
            resize_filter=resize_filter,
        )
    except (FileNotFoundError, ValueError) as exc:
        raise EvalError(str(exc).splitlines()[0]) from None


def _check(cfg: EvalConfig) -> EvalConfig:
    if cfg.eval_mono and cfg.eval_stereo:
        raise EvalError("--eval_mono and --eval_stereo are exclusive: choose one")
    if cfg.eval_split not in SPLITS:
        raise EvalError(f"--eval_split {cfg.eval_split!r} is not one of {', '.join(SPLITS)}")
    if cfg.scale_scope not in SCALE_SCOPES:
        raise EvalError(
            f"--scale_scope {cfg.scale_scope!r} is not one of {', '.join(SCALE_SCOPES)}"
        )
    if cfg.batch_size <= 0:
        raise EvalError(f"--batch_size {cfg.batch_size} must be positive")
    if not 0 < cfg.min_depth < cfg.max_depth:
        raise EvalError(
            f"--min_depth {cfg.min_depth} / --max_depth {cfg.max_depth}: need 0 < min < max"
        )
    if not (math.isfinite(cfg.cam_height) and cfg.cam_height > 0):
        raise EvalError(f"--cam_height {cfg.cam_height} must be a positive number of metres")
    if not (math.isfinite(cfg.pred_depth_scale_factor) and cfg.pred_depth_scale_factor > 0):
        raise EvalError(f"--pred_depth_scale_factor {cfg.pred_depth_scale_factor} must be positive")
    if cfg.eval_eigen_to_benchmark and not cfg.ext_disp_to_eval:
        raise EvalError(
            "--eval_eigen_to_benchmark needs --ext_disp_to_eval (eigen-split predictions)"
        )
    if cfg.eval_stereo:
        cfg = cfg.replace(scaling="disable", pred_depth_scale_factor=STEREO_SCALE_FACTOR)
    return cfg


def evaluate(cfg: EvalConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the whole command for ``cfg``; returns the :func:`evaluate_predictions` dict plus
    ``out_dir``/``json``/``csv`` paths (or ``{"benchmark_dir": …}`` / ``{"pred_disps": …}``)."""
    log = log or ((lambda s: None) if cfg.quiet else print)
    cfg = _check(cfg)
    if cfg.eval_stereo:
        log(f"   Stereo evaluation - disabling median scaling, scaling by {STEREO_SCALE_FACTOR}")
    root = resolve_data_path(cfg.data_path)
    if cfg.eval_split == "synthetic" and not cfg.data_path:
        from dnet_jax.data import synthetic

        synthetic.prepare(root, default=True, log=log)
    splits = resolve_splits_dir(cfg.splits_dir, cfg.eval_split == "synthetic", root)
    split_name = "eigen_benchmark" if cfg.eval_eigen_to_benchmark else cfg.eval_split
    lines = _readlines(eval_split_file(splits, split_name))

    if cfg.ext_disp_to_eval:
        ext = Path(cfg.ext_disp_to_eval).expanduser()
        log(f"-> Loading predictions from {ext}")
        pred_disps = _load_ext_disps(ext)
        if cfg.eval_eigen_to_benchmark:
            ids_path = splits / "benchmark" / "eigen_to_benchmark_ids.npy"
            if not ids_path.is_file():
                raise EvalError(f"{ids_path} does not exist (needed by --eval_eigen_to_benchmark)")
            ids = np.load(ids_path)
            if ids.max(initial=-1) >= len(pred_disps):
                raise EvalError(
                    f"--ext_disp_to_eval {ext} has {len(pred_disps)} frames; "
                    f"{ids_path} indexes up to {int(ids.max())} (need eigen-split predictions)"
                )
            pred_disps = pred_disps[ids]
        default_out = ext.parent
    else:
        if not cfg.load_weights_folder:
            raise EvalError(
                "give --load_weights_folder (a checkpoint) or --ext_disp_to_eval (a .npy)"
            )
        from dnet_jax.training.checkpoint import load_weights_checked

        try:
            weights = load_weights_checked(
                cfg.load_weights_folder,
                cfg.num_layers or None,
                {"dcp": True, "baseline": False}.get(cfg.decoder),
            )
        except (FileNotFoundError, ValueError) as exc:
            raise EvalError(str(exc)) from None
        meta = weights["meta"]
        learned = meta.get("metric_scale")
        if learned and cfg.pred_depth_scale_factor == 1.0 and not cfg.no_metric_scale:
            log(f"   Scaling by the model's learned metric scale {learned:.4g}")
            cfg = cfg.replace(pred_depth_scale_factor=float(learned))
        height = cfg.height or meta.get("height") or 192
        width = cfg.width or meta.get("width") or 640
        from dnet_jax.inference.predictor import check_size

        try:
            check_size(height, width)
        except ValueError as exc:
            raise EvalError(f"--height/--width: {exc}") from None
        log(f"-> Loading weights from {cfg.load_weights_folder}")
        dataset = _make_dataset(cfg, root, lines, height, width)
        log(f"-> Computing predictions with size {width}x{height}")
        pred_disps = predict_disparities(
            weights,
            dataset,
            height=height,
            width=width,
            batch_size=cfg.batch_size,
            post_process=cfg.post_process,
            min_depth=cfg.min_depth,
            max_depth=cfg.max_depth,
            num_layers=meta["num_layers"],
            dcp=meta["dcp"],
        )
        default_out = Path(cfg.load_weights_folder).expanduser()

    tag = (
        f"eval_{split_name}_{cfg.scaling}"
        + ("_drive" if cfg.scale_scope == "drive" else "")
        + ("_object" if cfg.eval_object else "")
    )
    out_dir = Path(cfg.out_dir).expanduser() if cfg.out_dir else default_out / tag
    if len(pred_disps) != len(lines) and cfg.eval_split != "benchmark":
        raise EvalError(
            f"{len(pred_disps)} predicted frames for {len(lines)} lines of the {split_name} split"
        )

    if cfg.save_pred_disps:
        out_dir.mkdir(parents=True, exist_ok=True)
        p = out_dir / f"disps_{cfg.eval_split}_split.npy"
        log(f"-> Saving predicted disparities to {p}")
        np.save(p, pred_disps)
    if cfg.no_eval:
        log("-> Evaluation disabled. Done.")
        return {"pred_disps": pred_disps, "out_dir": out_dir}
    if cfg.eval_split == "benchmark":
        if cfg.scale_scope == "drive":
            raise EvalError(
                "--scale_scope drive: the benchmark split's lines name no drive; use frame"
            )
        scale = STEREO_SCALE_FACTOR if cfg.eval_stereo else cfg.pred_depth_scale_factor
        if cfg.scaling == "dgc":
            h, w = BENCHMARK_SIZE
            s, _, ok = _dgc_pass(
                pred_disps,
                [BENCHMARK_SIZE] * len(pred_disps),
                1.0,
                [average_intrinsics(h, w)] * len(pred_disps),
                cfg.cam_height,
                cfg.s_max_deg,
                cfg.dgc_min_ground_ratio,
                cfg.batch_size,
                cfg.dgc_method,
            )
            scale = np.where(
                ok, s, np.median(s[ok]) if ok.any() else 1.0
            )  # metric: replaces the factor
        save_dir = write_benchmark_pngs(pred_disps, out_dir, scale)
        log(
            f"-> Saved benchmark predictions to {save_dir}; no ground truth for the benchmark, not evaluating."
        )
        return {"benchmark_dir": save_dir, "out_dir": out_dir}

    gt_path = splits / split_name / "gt_depths.npz"
    if split_name == "synthetic" and not gt_path.is_file():
        from dnet_jax.data import export_gt

        try:
            gt_path = export_gt.export(root, "synthetic", splits)
            log(f"-> Exported the synthetic truth to {gt_path}")
        except OSError:  # e.g. a read-only dataset: read the truth files directly
            gt_path = None
    gt_depths = _load_gt(gt_path) if gt_path is not None else _synthetic_truth_gt(root, lines)
    if len(gt_depths) != len(pred_disps):
        raise EvalError(
            f"{splits / split_name / 'gt_depths.npz'} has {len(gt_depths)} frames, "
            f"the predictions {len(pred_disps)}"
        )
    object_masks = None
    if cfg.eval_object:
        mask_dir = Path(cfg.object_mask_dir).expanduser() if cfg.object_mask_dir else None
        if mask_dir is None and split_name != "synthetic":
            raise EvalError("--eval_object needs --object_mask_dir for KITTI splits")
        object_masks = _load_object_masks(mask_dir, lines, root)
    run_dgc = cfg.scaling == "dgc" or not cfg.no_dgc_report
    intrinsics = None
    if run_dgc and cfg.dgc_intrinsics == "calib":
        try:
            intrinsics = _calib_intrinsics(
                root, lines, [g.shape for g in gt_depths], odometry=split_name.startswith("odom")
            )
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise EvalError(f"--dgc_intrinsics calib: {exc}") from None
    log("-> Evaluating" + ("" if cfg.eval_stereo else f" (mono, scaling: {cfg.scaling})"))
    result = evaluate_predictions(
        pred_disps,
        gt_depths,
        use_crop=split_name in CROP_SPLITS,
        scaling=cfg.scaling,
        pred_depth_scale_factor=cfg.pred_depth_scale_factor,
        object_masks=object_masks,
        intrinsics=intrinsics,
        cam_height=cfg.cam_height,
        report_dgc=run_dgc,
        s_max_deg=cfg.s_max_deg,
        dgc_min_ground_ratio=cfg.dgc_min_ground_ratio,
        dgc_method=cfg.dgc_method,
        batch_size=cfg.batch_size,
        frame_names=lines,
        scale_scope=cfg.scale_scope,
    )
    settings = dict(
        dataclasses.asdict(cfg),
        data_path=str(root),
        splits_dir=str(splits),
        protocol="eigen (1e-3 < D* < 80, Garg crop)" if split_name in CROP_SPLITS else "D* > 0",
    )
    json_path, csv_path = write_results(result, out_dir, settings)
    print_results(result, print)
    log(f"-> Wrote {json_path} and {csv_path}")
    return dict(result, out_dir=out_dir, json=json_path, csv=csv_path)


def main(argv=None) -> int:
    cfg = parse_args(argv)
    try:
        evaluate(cfg)
    except (ValueError, OSError) as exc:  # EvalError and the data modules' one-line errors
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"python -m dnet_jax.evaluate: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
