"""Robustness of DGC against visible ground (the paper's figure): ground-point ratio vs (DGC − GT)/GT.

    python -m experiments.fig_ground_ratio [--load_weights_folder W | --ext_disp_to_eval D.npy]
        [--data_path KITTI --eval_split eigen --splits_dir splits] [--out_dir DIR] [--bins 0,0.0103,…]

Per frame (from ``dnet_jax.evaluate --scaling dgc``'s ``per_frame.csv``): the DGC ground-point
ratio ``r`` and the scale error ``e = (f_DGC − f_GT) / f_GT``, with ``f_GT`` the median ratio
``median(D*)/median(D)``. Writes ``fig_ground_ratio.png`` (scatter, log ratio axis, the paper's
1.03 % line), one panel per ``--dgc_method`` (default: paper and robust, side by side), and
``fig_ground_ratio.json``: per method the binned summary (per ratio bin ``[lo, hi)``, the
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


def plot(panels: dict, path: Path, title: str, threshold: float) -> Path:
    """Per method (``panels``: ``{method: (ratio, err)}``) a scatter of the per-frame scale error
    (%) against the ground ratio (%), with the threshold line; the panels side by side."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2 * len(panels), 4.0), dpi=120)
    FigureCanvasAgg(fig)
    for k, (method, (ratio, err)) in enumerate(panels.items()):
        ok = np.isfinite(err)
        x = np.maximum(ratio[ok], 1e-4) * 100.0  # log axis: frames with ~no ground at the left
        y = err[ok] * 100.0
        ax = fig.add_subplot(1, len(panels), k + 1)
        above = x > threshold * 100
        ax.scatter(x[above], y[above], s=10, c="tab:blue", label=f"ground > {threshold:.2%}")
        ax.scatter(x[~above], y[~above], s=10, c="tab:red", label=f"ground <= {threshold:.2%}")
        ground_ratio_axes(ax, threshold, f"{method} DGC")
    return save_figure(fig, path, title)


def ground_ratio_axes(ax, threshold: float, title: str) -> None:
    """The paper's figure's axes: the log ground ratio (%), the scale error (%), the threshold."""
    ax.axvline(threshold * 100, color="k", ls="--", lw=1, label=f"{threshold:.2%} (paper)")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("ground point ratio (%)")
    ax.set_ylabel("(DGC - GT) / GT scale (%)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)


def save_figure(fig, path: Path, title: str) -> Path:
    """``fig`` with its title, laid out and written to ``path`` (its folder made)."""
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = PE.script_parser(NAME, __doc__.splitlines()[0], side_by_side=True)
    PE.add_model_args(p)
    p.add_argument(
        "--bins",
        default=",".join(str(b) for b in DEFAULT_BINS),
        help="ground-ratio bin edges (fractions)",
    )
    return p


def method_summary(ratio: np.ndarray, err: np.ndarray, edges, res: dict, thr: float) -> dict:
    """One DGC method's binned summary, the same above / below ``thr``, and its evaluation."""
    return {
        "bins": binned_summary(ratio, err, edges),
        "above_threshold": _stats(err[ratio > thr]),
        "at_or_below_threshold": _stats(err[ratio <= thr]),
        "all": _stats(err),
        "per_frame_csv": res["csv"],
        "evaluation": PE.summary(res),
    }


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    edges = parse_bins(args.bins)
    runs = PE.dgc_runs(args)
    split, model, res = PE.run_dnet(args, runs, report_dgc=True)
    thr = PT.GROUND_RATIO_THRESHOLD
    panels = {r.partition(":")[2]: scale_errors(PE.read_per_frame(res[r]["csv"])) for r in runs}
    png = plot(panels, args.out_dir / f"{NAME}.png", f"DGC robustness: {split.describe()}", thr)
    methods = {
        m: method_summary(ratio, err, edges, res[f"dgc:{m}"], thr)
        for m, (ratio, err) in panels.items()
    }
    out = PE.record(
        NAME,
        split,
        model,
        threshold=thr,
        bin_rule="[lo, hi), last bin [lo, hi]; error = (dgc_scale - gt_scale) / gt_scale",
        methods=methods,
        png=png,
        paper=f"{PT.PAPER_DATA}: DGC comparable to GT scaling above {thr:.2%} ground points (figure only)",
    )
    path = PE.write_json(args.out_dir / f"{NAME}.json", out)
    n = len(next(iter(panels.values()))[0])
    print(f"Ground ratio vs DGC scale error on the {split.describe()} ({n} frames)")
    for m, rec in methods.items():
        print(
            f"{m + ' DGC':>12} | {'ratio bin':>17} | {'frames':>6} | {'with DGC':>8} | "
            f"{'median |e|':>10} | {'mean e':>8}"
        )
        for b in rec["bins"]:
            med = b["median_abs_scale_error"]
            med = "-" if med is None else f"{med:10.4f}"
            mean = "-" if b["mean_scale_error"] is None else f"{b['mean_scale_error']:8.4f}"
            print(
                f"{'':>12} | [{b['lo']:6.4f}, {b['hi']:6.4f}) | {b['n']:6d} | {b['n_valid']:8d} "
                f"| {med:>10} | {mean:>8}"
            )
        a = rec["above_threshold"]
        if a["median_abs_scale_error"] is not None:
            print(
                f"{'':>12}   above {thr:.2%}: median |e| = {a['median_abs_scale_error']:.4f} "
                f"over {a['n_valid']} frames"
            )
    print(f"-> Wrote {png} and {path}")
    return 0


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
