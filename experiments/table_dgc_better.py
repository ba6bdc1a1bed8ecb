"""Fraction of frames where DGC scaling beats GT (median) scaling, per metric (the paper's last tables).

    python -m experiments.table_dgc_better [--load_weights_folder W | --ext_disp_to_eval D.npy]
        [--data_path KITTI --eval_split eigen --splits_dir splits] [--out_dir DIR] [--examples 4]

Scores the model's disparities with ``--scaling gt`` and ``--scaling dgc`` and compares the
per-frame metrics of the same frame: DGC is better when its error is strictly lower (abs_rel,
sq_rel, rmse, rmse_log) or its accuracy strictly higher (δ thresholds). Fractions are over the
frames scored under both; ties are counted apart. Each ``--dgc_method`` given (default: paper
and robust) is a row of its own. Also listed: the same over frames with ground
ratio > 1.03 %, and the ``--examples`` frames where DGC gains most in abs_rel (the paper's
"scenes where DGC performs better", with their ground ratios). Writes ``table_dgc_better.json``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

import numpy as np

from experiments import paper_eval as PE
from experiments import paper_tables as PT

NAME = "table_dgc_better"
LOWER_IS_BETTER = ("abs_rel", "sq_rel", "rmse", "rmse_log")
GATED = "ground_over_threshold"


def dgc_better_fractions(
    gt_records: Sequence[dict], dgc_records: Sequence[dict]
) -> dict[str, dict]:
    """Per metric: ``{fraction, better, ties, worse, n}`` of DGC against GT on the same frames."""
    if len(gt_records) != len(dgc_records):
        raise ValueError(
            f"{len(gt_records)} GT-scaled and {len(dgc_records)} DGC-scaled frame records"
        )
    out = {}
    for m in PT.METRICS:
        g = np.array([r[m] for r in gt_records], np.float64)
        d = np.array([r[m] for r in dgc_records], np.float64)
        ok = np.isfinite(g) & np.isfinite(d)
        diff = (g - d) if m in LOWER_IS_BETTER else (d - g)  # > 0: DGC better
        better, ties = int(np.sum(diff[ok] > 0)), int(np.sum(diff[ok] == 0))
        n = int(ok.sum())
        out[m] = {
            "fraction": better / n if n else None,
            "better": better,
            "ties": ties,
            "worse": n - better - ties,
            "n": n,
        }
    return out


def best_examples(gt_records, dgc_records, k: int) -> list[dict]:
    """The ``k`` frames where DGC gains most in abs_rel over GT scaling (only frames it improves)."""
    gain = [
        (g["abs_rel"] - d["abs_rel"], i)
        for i, (g, d) in enumerate(zip(gt_records, dgc_records))
        if np.isfinite(g["abs_rel"]) and np.isfinite(d["abs_rel"]) and d["abs_rel"] < g["abs_rel"]
    ]
    out = []
    for _, i in sorted(gain, reverse=True)[:k]:
        g, d = gt_records[i], dgc_records[i]
        out.append(
            {
                "frame": i,
                "name": g["name"],
                "ground_ratio": d["ground_ratio"],
                "GT": {m: g[m] for m in LOWER_IS_BETTER},
                "DGC": {m: d[m] for m in LOWER_IS_BETTER},
            }
        )
    return out


def build_parser() -> argparse.ArgumentParser:
    p = PE.script_parser(NAME, __doc__.splitlines()[0], side_by_side=True)
    PE.add_model_args(p)
    p.add_argument("--examples", type=int, default=4, help="frames to list where DGC gains most")
    return p


def method_record(gt: Sequence[dict], dgc: Sequence[dict], res: dict, examples: int) -> dict:
    """One DGC method's fractions on all frames and on those over the ground-ratio threshold,
    its best examples and its evaluation summary."""
    sel = [i for i, r in enumerate(dgc) if r["ground_ratio"] > PT.GROUND_RATIO_THRESHOLD]
    return {
        "all_frames": dgc_better_fractions(gt, dgc),
        GATED: dgc_better_fractions([gt[i] for i in sel], [dgc[i] for i in sel]),
        "examples": best_examples(gt, dgc, examples),
        "DGC": PE.summary(res),
    }


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    runs = PE.dgc_runs(args)
    split, model, res = PE.run_dnet(args, ("gt", *runs))
    gt = res["gt"]["per_frame"]
    methods = {
        r.partition(":")[2]: method_record(gt, res[r]["per_frame"], res[r], args.examples)
        for r in runs
    }
    out = PE.record(
        NAME,
        split,
        model,
        rule="DGC better: strictly lower error / strictly higher accuracy on the same frame",
        paper={"data": PT.PAPER_DATA, "fraction": PT.DGC_BETTER},
        ours={"GT": PE.summary(res["gt"]), **methods},
    )
    path = PE.write_json(args.out_dir / f"{NAME}.json", out)
    thr = PT.GROUND_RATIO_THRESHOLD
    cols = LOWER_IS_BETTER + ("a1",)
    rows = [("paper, KITTI", PT.DGC_BETTER)]
    for m, rec in methods.items():
        for label, key in ((split.eval_split, "all_frames"), (f"ground > {thr:.2%}", GATED)):
            fr = rec[key]
            rows.append(
                (
                    f"{m} DGC, {label} ({fr['abs_rel']['n']} fr)",
                    {c: fr[c]["fraction"] for c in cols},
                )
            )
    print(f"Frames where DGC beats GT scaling ({split.describe()}; model: {model.source})")
    print(PT.format_table(rows, columns=cols))
    for m, rec in methods.items():
        for e in rec["examples"]:
            print(
                f"  {m}: frame {e['frame']} ({e['name']}, ground {e['ground_ratio']:.2%}): "
                f"abs_rel GT {e['GT']['abs_rel']:.3f} -> DGC {e['DGC']['abs_rel']:.3f}"
            )
    print(f"-> Wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
