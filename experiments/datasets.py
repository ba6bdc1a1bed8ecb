"""The two views of a KITTI-layout set (KITTI raw or the synthetic set) that the experiments read."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from dnet_jax.data import kitti, split_files


def triplets(
    root: str | os.PathLike, height: int, width: int, lines: Sequence[str] | None = None, **kw
) -> kitti.KITTIRAWDataset:
    """Training samples: frames 0, −1, 1 at 4 scales of ``lines`` (default: the synthetic train
    split of ``root``); ``kw`` goes to ``KITTIRAWDataset`` (``is_train``, ``load_depth``, …)."""
    if lines is None:
        lines = split_files.read_split(Path(root) / "splits", "synthetic", "train")
    return kitti.KITTIRAWDataset(
        str(root), lines, height, width, frame_ids=(0, -1, 1), num_scales=4, **kw
    )


def depth_frames(
    root: str | os.PathLike,
    lines: Sequence[str],
    height: int,
    width: int,
    num_scales: int = 1,
    **kw,
) -> kitti.KITTIRAWDataset:
    """Frame 0 of each of ``lines`` with its ground-truth depth ``depth_gt``, unaugmented."""
    return kitti.KITTIRAWDataset(
        str(root),
        lines,
        height,
        width,
        frame_ids=(0,),
        num_scales=num_scales,
        load_depth=True,
        **kw,
    )
