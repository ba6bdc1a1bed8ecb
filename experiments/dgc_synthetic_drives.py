"""DGC's paper method against the robust ground plane on every drive of a synthetic set (JSON).

    python -m experiments.dgc_synthetic_drives [--data_path SET] [--noise 0.01] [--out FILE]

Per drive, every frame of camera 02: the truth depth with i.i.d. multiplicative noise
(``--noise``), divided by one unknown scale c per drive (a network's scale holds over a drive),
and DGC run with each method at the set's camera height. Per method and drive: the frames with
a valid scale, and the error ``f · c⁻¹ − 1`` of (a) each valid frame's own scale, (b) the
temporal filter's (``dgc.smooth_scales``, window 9) on every frame from the first accepted one,
(c) one scale per drive (the median of the valid frames). The set's attitude and grade per
drive come from its marker (``python -m dnet_jax.synthetic --attitude_deg A --grade_pct G``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dnet_jax import dgc
from dnet_jax.dgc.scale_filter import smooth_scales
from dnet_jax.config import resolve_data_path
from dnet_jax.data import synthetic_kitti

METHODS = ("paper", "robust")


def _errors(e: np.ndarray) -> dict:
    """Median and worst |e|, the fraction within 1 % and 5 %, over the finite entries."""
    e = np.abs(e[np.isfinite(e)])
    if not e.size:
        return {"n": 0}
    return {
        "n": int(e.size),
        "median_abs": float(np.median(e)),
        "max_abs": float(e.max()),
        "within_1pct": float(np.mean(e <= 0.01)),
        "within_5pct": float(np.mean(e <= 0.05)),
    }


def drive_frames(root: Path, folder: str, frames: int, noise: float, rng) -> tuple:
    """(depth (T, H, W) with noise, K (3, 3), camera heights (T,), truth road ratios (T,))."""
    truth = [synthetic_kitti.load_truth(root, folder, f) for f in range(frames)]
    depth = np.stack([np.where(t["depth"] > 0, t["depth"], 1e3) for t in truth])
    depth = depth * (1.0 + noise * rng.standard_normal(depth.shape))
    heights = np.array([float(t["camera_height"]) for t in truth])
    road = np.array([float(t["ground_ratio"]) for t in truth])
    return depth.astype(np.float32), truth[0]["K"][:3, :3], heights, road


def score_drive(depth, K, heights, c: float, method: str, batch: int = 8) -> dict:
    """One method on one drive (depth already divided by ``c``): per-frame arrays and errors."""
    parts = [
        dgc.dgc_scale(depth[i : i + batch], K, heights[i : i + batch], method=method)
        for i in range(0, len(depth), batch)
    ]
    scale = np.concatenate([np.asarray(p.scale, np.float64) for p in parts])
    valid = np.concatenate([np.asarray(p.valid) for p in parts])
    smooth, carried = smooth_scales(scale, valid)
    own = np.where(valid, scale / c - 1.0, np.nan)
    temporal = smooth / c - 1.0
    per_drive = float(np.median(scale[valid])) / c - 1.0 if valid.any() else float("nan")
    return {
        "valid": int(valid.sum()),
        "frame": _errors(own),
        "temporal": _errors(temporal),
        "carried": int(carried.sum()),
        "drive_scale_error": per_drive,
        "own_error": own,
        "temporal_error": temporal,
    }


def run(root: Path, noise: float, seed: int) -> dict:
    marker = synthetic_kitti.read_marker(root)
    if marker is None:
        raise SystemExit(f"error: --data_path {root}: no complete synthetic set there")
    rng = np.random.default_rng(seed)
    drives, pooled, pooled_t = [], {m: [] for m in METHODS}, {m: [] for m in METHODS}
    for d, info in enumerate(marker["drives_info"]):
        depth, K, heights, road = drive_frames(root, info["folder"], marker["frames"], noise, rng)
        c = float(np.exp(rng.uniform(np.log(0.05), np.log(20.0))))
        row = {
            "folder": info["folder"],
            "jam": info["jam"],
            "pitch_deg": info["camera_pitch_deg"],
            "roll_deg": info["camera_roll_deg"],
            "grade_pct": info.get("road_grade_pct", 0.0),
            "frames_with_5pct_road": int((road >= 0.05).sum()),
        }
        for m in METHODS:
            r = score_drive(depth / c, K, heights, c, m)
            pooled[m].append(r.pop("own_error"))
            pooled_t[m].append(r.pop("temporal_error"))
            row[m] = r
        drives.append(row)
    summary = {
        m: {
            "valid_frames": int(sum(r[m]["valid"] for r in drives)),
            "frame": _errors(np.concatenate(pooled[m])),
            "temporal": _errors(np.concatenate(pooled_t[m])),
            "drive": _errors(np.array([r[m]["drive_scale_error"] for r in drives])),
        }
        for m in METHODS
    }
    params = {k: v for k, v in marker.items() if k != "drives_info"}
    return {"data": str(root), "set": params, "noise": noise, "summary": summary, "drives": drives}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data_path", default="", help="synthetic set (default: the default set)")
    ap.add_argument("--noise", type=float, default=0.01, help="i.i.d. relative depth noise")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="JSON file (default: print only)")
    a = ap.parse_args(argv)
    if not 0.0 <= a.noise < 0.5:
        print(f"error: --noise {a.noise} must be in [0, 0.5)", file=sys.stderr)
        return 2
    res = run(resolve_data_path(a.data_path), a.noise, a.seed)
    text = json.dumps(res, indent=1)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text)
    print(json.dumps({"data": res["data"], "noise": a.noise, **res["summary"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
