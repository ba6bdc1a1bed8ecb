"""Table "Quantitative results", DNet rows: depth metrics with GT (median) and DGC (metric) scaling.

    python -m experiments.table_absolute [--load_weights_folder W | --ext_disp_to_eval D.npy]
        [--data_path KITTI --eval_split eigen --splits_dir splits] [--out_dir DIR]

Runs the model once over the split and scores it with ``--scaling gt`` and ``--scaling dgc``
(``dnet_jax.evaluate``), prints both beside the paper's DNet (and Monodepth2) rows, and writes
``table_absolute.json``. The extra row "DGC, ground > 1.03 %" averages the per-frame metrics of the
frames where DGC saw enough ground, the regime the paper calls reliable.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from experiments import paper_eval as PE
from experiments import paper_tables as PT

NAME = "table_absolute"


def mean_over(records, keep) -> dict[str, float]:
    """Mean of each metric over the per-frame records with ``keep(record)`` and finite metrics."""
    sel = [r for r in records if keep(r) and np.isfinite(r["abs_rel"])]
    if not sel:
        return {m: None for m in PT.METRICS} | {"n": 0}
    return {m: float(np.mean([r[m] for r in sel])) for m in PT.METRICS} | {"n": len(sel)}


def build_parser() -> argparse.ArgumentParser:
    p = PE.script_parser(NAME, __doc__.splitlines()[0])
    PE.add_model_args(p)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    split, model, res = PE.run_dnet(args)
    thr = PT.GROUND_RATIO_THRESHOLD
    reliable = mean_over(res["dgc"]["per_frame"], lambda r: r["ground_ratio"] > thr)
    tag = split.eval_split
    rows = [(f"paper {name} ({s}), KITTI", PT.ABSOLUTE[(name, s)]) for name, s in PT.ABSOLUTE]
    rows += [
        (f"ours (GT), {tag}", res["gt"]["metrics"]),
        (f"ours (DGC), {tag}", res["dgc"]["metrics"]),
        (f"ours (DGC, ground > {thr:.2%}: {reliable['n']} fr), {tag}", reliable),
    ]
    out = PE.record(
        NAME,
        split,
        model,
        paper={
            "data": PT.PAPER_DATA,
            **{f"{n} ({s})": PT.as_dict(v) for (n, s), v in PT.ABSOLUTE.items()},
        },
        ours={**PE.gt_dgc_summaries(res), "DGC_ground_over_threshold": reliable},
    )
    path = PE.write_json(args.out_dir / f"{NAME}.json", out)
    print(f"Quantitative results ({split.describe()}; model: {model.source})")
    print(PT.format_table(rows))
    d = res["dgc"]["dgc"] or {}
    print(
        f"DGC: {d.get('num_valid', 0)}/{res['dgc']['num_frames']} frames with a scale; "
        f"median |f_dgc - f_gt|/f_gt = {d.get('median_abs_rel_scale_error_vs_gt', float('nan')):.4f}"
    )
    print(f"-> Wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
