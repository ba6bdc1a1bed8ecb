"""Object-level ablation: baseline vs DCP decoder on object pixels only, GT (median) scaling.

    python -m experiments.table_object [--baseline_weights B] [--dcp_weights D]
        [--data_path KITTI --eval_split eigen --splits_dir splits --object_mask_dir MASKS] [--out_dir DIR]

As ``experiments.table_ablation`` with ``dnet_jax.evaluate --eval_object``: the scale is still the frame's
(median over all valid pixels, as the reference), the metrics use only pixels inside the object
mask. On the synthetic set the masks are the rendered vehicle instances; on KITTI give
``--object_mask_dir`` (``<dir>/<folder>/<frame:010d>.npy`` or ``.png``, e.g. Mask R-CNN cars as
in the paper). Writes ``table_object.json``.
"""

from __future__ import annotations

import sys

from experiments import paper_eval as PE
from experiments import paper_tables as PT
from experiments.table_ablation import build_parser, run_ablation

NAME = "table_object"


def main(argv=None) -> int:
    p = build_parser(NAME, __doc__.splitlines()[0])
    p.add_argument(
        "--object_mask_dir",
        default="",
        help="KITTI object masks (default for synthetic: the dataset's)",
    )
    args = p.parse_args(argv)
    if args.eval_split != "synthetic" and not args.object_mask_dir:
        raise PE.ExperimentError(
            f"--eval_split {args.eval_split} needs --object_mask_dir (one mask per frame)"
        )
    return run_ablation(args, NAME, PT.OBJECT, eval_object=True, title="Object-level ablation")


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
