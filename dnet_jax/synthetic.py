"""Procedural driving sequences written in the KITTI raw layout, with exact truth.

``python -m dnet_jax.synthetic --out DIR --drives N --frames M --height H --width W --seed S``
writes the set of :func:`dnet_jax.data.synthetic.generate` (layout: ``docs/synthetic.md``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from dnet_jax.cli import run_or_exit_2
from dnet_jax.data.synthetic import DEFAULTS, generate


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m dnet_jax.synthetic", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", required=True, help="output directory")
    for name in ("drives", "frames", "height", "width", "seed"):
        ap.add_argument(f"--{name}", type=int, default=DEFAULTS[name])
    ap.add_argument(
        "--test_drives",
        type=int,
        default=DEFAULTS["test_drives"],
        help="drives held out as the test split (with fewer than this + 3 drives: the last one)",
    )
    ap.add_argument(
        "--camera_height",
        type=float,
        nargs="+",
        default=[DEFAULTS["camera_height"]],
        help="one value, or one per drive",
    )
    ap.add_argument("--png", action="store_true", help="write PNG instead of JPEG")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument(
        "--attitude_deg",
        type=float,
        default=0.0,
        help="each drive's camera rig pitched and rolled by a constant drawn in ± this (degrees)",
    )
    ap.add_argument(
        "--grade_pct",
        type=float,
        default=0.0,
        help="each drive's road breaks, past its last frame, into a grade drawn in ± this (%%)",
    )
    a = ap.parse_args(argv)
    ch = a.camera_height[0] if len(a.camera_height) == 1 else a.camera_height
    size = (a.drives, a.frames, a.height, a.width, a.seed, ch, a.png)
    rig = dict(
        workers=a.workers,
        attitude_deg=a.attitude_deg,
        grade_pct=a.grade_pct,
        test_drives=a.test_drives,
    )
    return run_or_exit_2(
        lambda: print(f"wrote synthetic dataset to {generate(a.out, *size, **rig)}")
    )


if __name__ == "__main__":
    sys.exit(main())
