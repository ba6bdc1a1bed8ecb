"""The synthetic set's exact dynamic-object masks, for ``train --dynamic_mask_dir``.

    python -m experiments.dynamic_masks --out DIR [--data_path ROOT]

Writes ``DIR/<folder>/image_0{2,3}/%010d.png`` (``dnet_jax.data.dynamic_masks``' layout), 255
on the pixels of the drive's moving vehicles (the jam's truck and van:
``synthetic_kitti.load_moving_mask``) and 0 elsewhere, for every frame of both cameras of every
drive of the set at ROOT (default: the embedded synthetic set, generated when absent). They
stand in for a segmenter's dynamic-class masks on KITTI.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dnet_jax.cli import flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.config import resolve_data_path
from dnet_jax.data import dynamic_masks, synthetic_kitti


@dataclasses.dataclass(frozen=True)
class MaskConfig:
    out: str | None = flag(None, "output folder of the masks", required=True)
    data_path: str | None = flag(None, "the synthetic set (default: the embedded one)")


def write_masks(root: Path, out: Path) -> dict:
    """Write the masks of every drive of the set at ``root``; returns per-drive pixel shares."""
    marker = synthetic_kitti.read_marker(root)
    if marker is None:
        raise FileNotFoundError(f"{root} is not a synthetic set (no synthetic_dataset.json)")
    shares = {}
    for truth in sorted(root.glob("*/*/truth/drive.json")):
        folder = str(truth.parent.parent.relative_to(root))
        info = synthetic_kitti.load_drive_info(root, folder)
        ids = synthetic_kitti.moving_instance_ids(info)
        covered = []
        for side, cam in (("l", 2), ("r", 3)):
            cam_dir = synthetic_kitti.truth_path(root, folder, 0, side).parent
            for npz in sorted(cam_dir.glob("*.npz")):
                frame = int(npz.stem)
                m = synthetic_kitti.load_moving_mask(root, folder, frame, side, ids)
                p = dynamic_masks.mask_path(out, folder, frame, cam)
                p.parent.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(p), m.astype(np.uint8) * 255):
                    raise OSError(f"cannot write {p}")
                covered.append(float(m.mean()))
        shares[folder] = {"frames": len(covered), "moving_share_mean": float(np.mean(covered))}
    if not shares:
        raise FileNotFoundError(f"{root} holds no drive with a truth/drive.json")
    return shares


def main(argv: Sequence[str] | None = None) -> int:
    p = parser_from_dataclass(
        MaskConfig, "python -m experiments.dynamic_masks", __doc__.split("\n")[0]
    )
    a = parse_dataclass(MaskConfig, p, argv)

    def go():
        root = resolve_data_path(a.data_path)
        if a.data_path is None:
            synthetic_kitti.prepare(root, default=True)
        shares = write_masks(root, Path(a.out).expanduser())
        print(json.dumps({"out": a.out, "drives": shares}, indent=1))

    return run_or_exit_2(go)


if __name__ == "__main__":
    sys.exit(main())
