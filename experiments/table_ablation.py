"""Table "Ablation study": Monodepth2's baseline decoder vs the DCP decoder, GT (median) scaling.

    python -m experiments.table_ablation [--baseline_weights B] [--dcp_weights D]
        [--data_path KITTI --eval_split eigen --splits_dir splits] [--out_dir DIR]

The two models default to what ``experiments.learn_synthetic --also_baseline`` writes
(``experiments/results/learn_synthetic/weights_baseline`` and ``…/weights``); an absent default
falls back to random weights with a warning. ``--baseline_ext_disp`` / ``--dcp_ext_disp`` score
saved disparities instead. Prints both rows beside the paper's, with the relative improvement
of DCP on the four error metrics ((baseline − DCP) / baseline, as the paper quotes it), and
writes ``table_ablation.json``. :func:`run_ablation` is shared with ``table_object``.
"""

from __future__ import annotations

import argparse
import sys

from experiments import paper_eval as PE
from experiments import paper_tables as PT

NAME = "table_ablation"
ERROR_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log")
# label -> (DCP decoder, default weights); its flags are --<label>_weights, --<label>_ext_disp
MODELS = {
    "baseline": (False, PE.DEFAULT_BASELINE_WEIGHTS),
    "dcp": (True, PE.DEFAULT_WEIGHTS),
}


def improvement(baseline: dict, dcp: dict) -> dict[str, float | None]:
    """``(baseline − dcp) / baseline`` for the four error metrics (positive: DCP is better)."""
    out = {}
    for m in ERROR_METRICS:
        b, d = baseline.get(m), dcp.get(m)
        out[m] = None if b in (None, 0) or d is None else (b - d) / b
    return out


def build_parser(name: str, description: str) -> argparse.ArgumentParser:
    p = PE.script_parser(name, description)
    p.add_argument(
        "--baseline_weights",
        default="",
        help=f"baseline model (default: {PE.DEFAULT_BASELINE_WEIGHTS})",
    )
    p.add_argument("--dcp_weights", default="", help=f"DCP model (default: {PE.DEFAULT_WEIGHTS})")
    p.add_argument(
        "--baseline_ext_disp", default="", help="score these baseline disparities (.npy) instead"
    )
    p.add_argument("--dcp_ext_disp", default="", help="score these DCP disparities (.npy) instead")
    return p


def run_ablation(args, name: str, paper: dict, eval_object: bool, title: str) -> int:
    split = PE.Split.from_args(args)
    models = [
        PE.resolve_model(
            getattr(args, f"{label}_weights"),
            default,
            dcp=dcp,
            label=label,
            ext_disp=getattr(args, f"{label}_ext_disp"),
            flag=f"--{label}_weights",
        )
        for label, (dcp, default) in MODELS.items()
    ]
    res = {
        m.label: PE.run_model(
            split, m, ("gt",), args.out_dir, eval_object=eval_object, report_dgc=False
        )["gt"]
        for m in models
    }
    tag = split.eval_split
    ours = {k: r["metrics"] for k, r in res.items()}
    rows = [
        ("paper baseline, KITTI", paper["baseline"]),
        ("paper DCP, KITTI", paper["dcp"]),
        (f"ours baseline, {tag}", ours["baseline"]),
        (f"ours DCP, {tag}", ours["dcp"]),
    ]
    gain_paper = improvement(PT.as_dict(paper["baseline"]), PT.as_dict(paper["dcp"]))
    gain_ours = improvement(ours["baseline"], ours["dcp"])
    out = {
        "script": name,
        "data": split.describe(),
        "synthetic": split.is_synthetic,
        "object_only": eval_object,
        "models": {m.label: m.source for m in models},
        "paper": {
            "data": PT.PAPER_DATA,
            "baseline": PT.as_dict(paper["baseline"]),
            "dcp": PT.as_dict(paper["dcp"]),
            "dcp_improvement": gain_paper,
        },
        "ours": {k: PE.summary(r) for k, r in res.items()} | {"dcp_improvement": gain_ours},
    }
    path = PE.write_json(args.out_dir / f"{name}.json", out)
    print(f"{title} ({split.describe()}; GT scaling)")
    for m in models:
        print(f"  {m.label}: {m.source}")
    print(PT.format_table(rows))

    def fmt(g):
        return ", ".join(f"{k} {'-' if v is None else f'{100 * v:+.2f}%'}" for k, v in g.items())  # noqa: E731

    print(f"DCP improvement, paper: {fmt(gain_paper)}")
    print(f"DCP improvement, ours:  {fmt(gain_ours)}")
    print(f"-> Wrote {path}")
    return 0


def main(argv=None) -> int:
    args = build_parser(NAME, __doc__.splitlines()[0]).parse_args(argv)
    return run_ablation(args, NAME, PT.ABLATION, eval_object=False, title="Ablation study")


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
