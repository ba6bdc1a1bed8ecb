"""Robustness of DGC against visible ground (the paper's figure): ground-point ratio vs (DGC − GT)/GT.

    python -m experiments.fig_ground_ratio [--load_weights_folder W | --ext_disp_to_eval D.npy]
        [--data_path KITTI --eval_split eigen --splits_dir splits] [--out_dir DIR] [--bins 0,0.0103,…]

Per frame (from ``dnet_jax.evaluate --scaling dgc``'s ``per_frame.csv``): the DGC ground-point
ratio ``r`` and the scale error ``e = (f_DGC − f_GT) / f_GT``, with ``f_GT`` the median ratio
``median(D*)/median(D)``. Writes ``fig_ground_ratio.png`` (scatter, log ratio axis, the paper's
1.03 % line) and ``fig_ground_ratio.json``: the binned summary (per ratio bin ``[lo, hi)``, the
last closed: frames, frames with a DGC scale, median |e|, mean e), the same above / below 1.03 %,
and the CSV it was computed from. Frames without a DGC scale (no ground) count in ``n`` only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from experiments import paper_eval as PE
from experiments import paper_tables as PT

NAME = "fig_ground_ratio"
DEFAULT_BINS = (0.0, PT.GROUND_RATIO_THRESHOLD, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)


def parse_bins(text: str) -> tuple[float, ...]:
    try:
        edges = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise PE.ExperimentError(f"--bins {text!r}: expected comma-separated numbers") from None
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])) or edges[0] < 0:
        raise PE.ExperimentError(f"--bins {text!r}: need at least two increasing edges >= 0")
    return edges


def scale_errors(rows: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(ground_ratio, (dgc − gt)/gt) per CSV row; NaN error where DGC gave no scale."""
    ratio = np.array([r["ground_ratio"] for r in rows], np.float64)
    dgc = np.array([r["dgc_scale"] for r in rows], np.float64)
    gt = np.array([r["gt_scale"] for r in rows], np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return ratio, (dgc - gt) / gt


def _stats(err: np.ndarray) -> dict:
    ok = err[np.isfinite(err)]
    return {
        "n": int(err.size),
        "n_valid": int(ok.size),
        "median_abs_scale_error": float(np.median(np.abs(ok))) if ok.size else None,
        "mean_scale_error": float(np.mean(ok)) if ok.size else None,
        "max_abs_scale_error": float(np.max(np.abs(ok))) if ok.size else None,
    }


def binned_summary(ratio: np.ndarray, err: np.ndarray, edges: Sequence[float]) -> list[dict]:
    """Per bin ``[lo, hi)`` (the last one ``[lo, hi]``): ``{lo, hi, n, n_valid, median_abs_scale_error, …}``."""
    ratio = np.asarray(ratio, np.float64)
    err = np.asarray(err, np.float64)
    out = []
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = k == len(edges) - 2
        inside = (ratio >= lo) & ((ratio <= hi) if last else (ratio < hi))
        out.append({"lo": float(lo), "hi": float(hi), **_stats(err[inside])})
    return out


def plot(ratio: np.ndarray, err: np.ndarray, path: Path, title: str, threshold: float) -> Path:
    """Scatter of the per-frame scale error (%) against the ground ratio (%), with the threshold line."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = np.isfinite(err)
    x = np.maximum(ratio[ok], 1e-4) * 100.0  # log axis: frames with ~no ground at the left edge
    y = err[ok] * 100.0
    fig = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    above = x > threshold * 100
    ax.scatter(x[above], y[above], s=10, c="tab:blue", label=f"ground > {threshold:.2%}")
    ax.scatter(x[~above], y[~above], s=10, c="tab:red", label=f"ground <= {threshold:.2%}")
    ax.axvline(threshold * 100, color="k", ls="--", lw=1, label=f"{threshold:.2%} (paper)")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("ground point ratio (%)")
    ax.set_ylabel("(DGC - GT) / GT scale (%)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = PE.script_parser(NAME, __doc__.splitlines()[0])
    PE.add_model_args(p)
    p.add_argument(
        "--bins",
        default=",".join(str(b) for b in DEFAULT_BINS),
        help="ground-ratio bin edges (fractions)",
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    edges = parse_bins(args.bins)
    split, model, res = PE.run_dnet(args, ("dgc",), report_dgc=True)
    res = res["dgc"]
    rows = PE.read_per_frame(res["csv"])
    ratio, err = scale_errors(rows)
    thr = PT.GROUND_RATIO_THRESHOLD
    png = plot(ratio, err, args.out_dir / f"{NAME}.png", f"DGC robustness: {split.describe()}", thr)
    out = PE.record(
        NAME,
        split,
        model,
        threshold=thr,
        bin_rule="[lo, hi), last bin [lo, hi]; error = (dgc_scale - gt_scale) / gt_scale",
        bins=binned_summary(ratio, err, edges),
        above_threshold=_stats(err[ratio > thr]),
        at_or_below_threshold=_stats(err[ratio <= thr]),
        all=_stats(err),
        per_frame_csv=res["csv"],
        png=png,
        evaluation=PE.summary(res),
        paper=f"{PT.PAPER_DATA}: DGC comparable to GT scaling above {thr:.2%} ground points (figure only)",
    )
    path = PE.write_json(args.out_dir / f"{NAME}.json", out)
    print(f"Ground ratio vs DGC scale error on the {split.describe()} ({len(rows)} frames)")
    print(
        f"{'ratio bin':>17} | {'frames':>6} | {'with DGC':>8} | {'median |e|':>10} | {'mean e':>8}"
    )
    for b in out["bins"]:
        med = "-" if b["median_abs_scale_error"] is None else f"{b['median_abs_scale_error']:10.4f}"
        mean = "-" if b["mean_scale_error"] is None else f"{b['mean_scale_error']:8.4f}"
        print(
            f"[{b['lo']:6.4f}, {b['hi']:6.4f}) | {b['n']:6d} | {b['n_valid']:8d} | {med:>10} | {mean:>8}"
        )
    a = out["above_threshold"]
    if a["median_abs_scale_error"] is not None:
        print(
            f"above {thr:.2%}: median |e| = {a['median_abs_scale_error']:.4f} over {a['n_valid']} frames"
        )
    print(f"-> Wrote {png} and {path}")
    return 0


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
