"""Export ground-truth depth for a test split to ``gt_depths.npz`` (as Monodepth2 does).

``python -m dnet_jax.export_gt --data_path DATA --split eigen|eigen_benchmark|synthetic
[--splits_dir DIR] [--output FILE]``: :func:`dnet_jax.data.gt_depths.export`, whose module
documents the sources of each split and the file's keys.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Sequence

from dnet_jax.cli import flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.data.gt_depths import export


@dataclasses.dataclass(frozen=True)
class ExportGtConfig:
    """``python -m dnet_jax.export_gt``'s flags (Monodepth2's ``export_gt_depth.py`` names)."""

    data_path: str | None = flag(None, "KITTI raw (or synthetic) root", required=True)
    split: str | None = flag(
        None, "eigen, eigen_benchmark, or a split folder name such as synthetic", required=True
    )
    splits_dir: str | None = flag(
        None, "folder holding <split>/test_files.txt (default DATA/splits)"
    )
    output: str | None = flag(None, "output file (default <splits_dir>/<split>/gt_depths.npz)")


def main(argv: Sequence[str] | None = None) -> int:
    p = parser_from_dataclass(
        ExportGtConfig, "python -m dnet_jax.export_gt", __doc__.split("\n")[0]
    )
    a = parse_dataclass(ExportGtConfig, p, argv)
    return run_or_exit_2(
        lambda: print(f"wrote {export(a.data_path, a.split, a.splits_dir, a.output)}")
    )


if __name__ == "__main__":
    sys.exit(main())
