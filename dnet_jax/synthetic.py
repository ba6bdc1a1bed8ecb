"""Procedural driving sequences written in the KITTI raw layout, with exact truth.

``python -m dnet_jax.synthetic --out DIR --drives N --frames M --height H --width W --seed S``
writes the set of :func:`dnet_jax.data.synthetic_kitti.generate` (layout: ``docs/synthetic.md``).
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Sequence

from dnet_jax.cli import check_ranges, flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.data.synthetic_kitti import DEFAULTS, generate


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """``python -m dnet_jax.synthetic``'s flags (defaults: the embedded default set's)."""

    out: str | None = flag(None, "output directory", required=True)
    drives: int = flag(DEFAULTS["drives"], "number of drives", ge=1)
    frames: int = flag(DEFAULTS["frames"], "frames per drive", ge=3)
    height: int = flag(DEFAULTS["height"], "image height (pixels)", ge=8)
    width: int = flag(DEFAULTS["width"], "image width (pixels)", ge=8)
    seed: int = flag(DEFAULTS["seed"], "seed of every random draw", ge=0)
    test_drives: int = flag(
        DEFAULTS["test_drives"],
        "drives held out as the test split (with fewer than this + 3 drives: the last one)",
        ge=1,
    )
    camera_height: tuple = flag(
        (DEFAULTS["camera_height"],), "camera height (metres): one value, or one per drive",
        nargs="+", type=float, gt=0,
    )  # fmt: skip
    png: bool = flag(False, "write PNG instead of JPEG")
    workers: int | None = flag(
        None, "drives rendered at once (default: the CPU count)", type=int, ge=1
    )
    attitude_deg: float = flag(
        0.0,
        "each drive's camera rig pitched and rolled by a constant drawn in ± this (degrees)",
        ge=0,
        le=10,
    )
    grade_pct: float = flag(
        0.0,
        "each drive's road breaks, past its last frame, into a grade drawn in ± this (%)",
        ge=0,
        le=15,
    )
    parked_trucks: float = flag(
        0.0,
        "in the training drives, trucks and vans parked in the kerb gaps, each place with this "
        "probability",
        ge=0,
        le=1,
    )


def main(argv: Sequence[str] | None = None) -> int:
    p = parser_from_dataclass(
        SyntheticConfig, "python -m dnet_jax.synthetic", __doc__.split("\n")[0]
    )
    a = parse_dataclass(SyntheticConfig, p, argv)

    def write():
        check_ranges(a)
        ch = a.camera_height[0] if len(a.camera_height) == 1 else list(a.camera_height)
        size = (a.drives, a.frames, a.height, a.width, a.seed, ch, a.png)
        rig = dict(
            workers=a.workers,
            attitude_deg=a.attitude_deg,
            grade_pct=a.grade_pct,
            parked_trucks=a.parked_trucks,
            test_drives=a.test_drives,
        )
        print(f"wrote synthetic dataset to {generate(a.out, *size, **rig)}")

    return run_or_exit_2(write)


if __name__ == "__main__":
    sys.exit(main())
