"""Result files and printed lines of the evaluations: ``metrics.json`` + ``per_frame.csv`` (depth),
``pose_metrics.json`` + ``poses.npy`` (pose), the reference's tables; JSON that every reader can
parse (no NaN tokens, no numpy types)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dnet_jax import metrics as M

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


def json_safe(x: Any) -> Any:
    """``x`` with NaN/inf → None, numpy scalars and arrays → Python numbers and lists, paths →
    str and dict keys → str, recursively through dicts, lists and tuples."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def write_results(
    result: dict, out_dir: str | Path, settings: dict | None = None
) -> tuple[Path, Path]:
    """``metrics.json`` (everything but the per-frame records, plus ``settings``) and
    ``per_frame.csv`` (one row a frame, :data:`CSV_FIELDS`, non-finite values empty)."""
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


def print_results(result: dict, log: Callable[[str], None] = print) -> None:
    """The reference's lines: scaling ratios (when scaled), the metric header and the ``&`` row."""
    if result["scaling"] != "disable":
        s = result["scale_ratios"]
        log(" Scaling ratios | med: {:0.3f} | std: {:0.3f}".format(s["median"], s["std"]))
    if result.get("dgc"):
        d = result["dgc"]
        log(
            f" DGC | valid frames: {d['num_valid']}/{result['num_frames']} | median ground ratio: "
            f"{d['ground_ratio_median']:.4f} | median |f_dgc - f_gt|/f_gt: "
            f"{d['median_abs_rel_scale_error_vs_gt']:.4f}"
        )
    log("\n" + M.format_table(result["mean_errors"]))


def write_pose_results(result: dict, poses: np.ndarray, out_dir: Path) -> tuple[Path, Path]:
    """``pose_metrics.json`` (``result``) and ``poses.npy`` (N, 4, 4) float32 local poses."""
    out_dir.mkdir(parents=True, exist_ok=True)
    poses_path = out_dir / "poses.npy"
    np.save(poses_path, np.asarray(poses).astype(np.float32))
    json_path = out_dir / "pose_metrics.json"
    json_path.write_text(json.dumps(json_safe(result), indent=1))
    return json_path, poses_path


def print_pose_results(result: dict, log: Callable[[str], None] = print) -> None:
    """Monodepth2's ``Trajectory error`` line, and the metric one when DGC or the model's learned
    metric scale scaled the translations."""
    a = result["ate_aligned"]
    log("\n   Trajectory error: {:0.3f}, std: {:0.3f}\n".format(a["mean"], a["std"]))
    if result["ate_metric"] is not None:
        m = result["ate_metric"]
        by = "learned" if result.get("metric_scale_source") == "learned" else "DGC"
        log(
            "   Metric trajectory error ({} scale, no alignment): {:0.3f}, std: {:0.3f}\n".format(
                by, m["mean"], m["std"]
            )
        )
