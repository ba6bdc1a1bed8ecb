"""Export ground-truth depth for a test split to ``gt_depths.npz`` (as Monodepth2 does).

``python -m dnet_jax.export_gt --data_path DATA --split eigen|eigen_benchmark|synthetic
[--splits_dir DIR] [--output FILE]``: :func:`dnet_jax.data.gt_depths.export`, whose module
documents the sources of each split and the file's keys.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from dnet_jax.cli import run_or_exit_2
from dnet_jax.data.gt_depths import export


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m dnet_jax.export_gt", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--data_path", required=True, help="KITTI raw (or synthetic) root")
    ap.add_argument(
        "--split",
        required=True,
        help="eigen, eigen_benchmark, or a split folder name such as synthetic",
    )
    ap.add_argument(
        "--splits_dir",
        default=None,
        help="folder holding <split>/test_files.txt (default DATA/splits)",
    )
    ap.add_argument(
        "--output", default=None, help="output file (default <splits_dir>/<split>/gt_depths.npz)"
    )
    a = ap.parse_args(argv)
    return run_or_exit_2(
        lambda: print(f"wrote {export(a.data_path, a.split, a.splits_dir, a.output)}")
    )


if __name__ == "__main__":
    sys.exit(main())
