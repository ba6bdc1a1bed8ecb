"""Readers of the synthetic set's exact truth (keys in ``docs/synthetic.md``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np


def truth_path(root: str | os.PathLike, folder: str, frame: int, side: str = "l") -> Path:
    cam = {"l": 2, "r": 3}[side]
    return Path(root) / folder / "truth" / f"image_0{cam}" / f"{int(frame):010d}.npz"


def load_truth(
    root: str | os.PathLike, folder: str, frame: int, side: str = "l"
) -> dict[str, np.ndarray]:
    """The truth of one frame of camera ``side`` (l = 02, r = 03): ``depth`` (H, W) float32
    z-depth in metres (0 = sky), ``instance`` (H, W) int32 (0 = none), ``ground`` (H, W) bool,
    ``pose`` (4, 4) camera-to-world, ``camera_height``, ``K`` (3, 3), ``ground_ratio``."""
    p = truth_path(root, folder, frame, side)
    if not p.is_file():
        raise FileNotFoundError(f"synthetic truth {p} does not exist")
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def object_mask_path(root: str | os.PathLike, folder: str, frame: int) -> Path:
    return Path(root) / folder / "object_masks" / "image_02" / f"{int(frame):010d}.png"


def load_object_mask(root: str | os.PathLike, folder: str, frame: int) -> np.ndarray:
    """(H, W) int32 vehicle instance ids of the left image, 0 = none."""
    p = object_mask_path(root, folder, frame)
    m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise FileNotFoundError(f"object mask {p} does not exist or does not decode")
    return m.astype(np.int32)


def load_drive_info(root: str | os.PathLike, folder: str) -> dict:
    """A drive's ``truth/drive.json``: its parameters and ``instances`` (id, kind, parked)."""
    p = Path(root) / folder / "truth" / "drive.json"
    if not p.is_file():
        raise FileNotFoundError(f"synthetic drive record {p} does not exist")
    return json.loads(p.read_text())


# The kinds of vehicle that move: the jam's truck and van (``scene.dynamic_boxes``), the ones not
# parked; parked cars, trucks and vans and the cars stopped in the opposite lane stand still.
MOVING_KINDS = ("truck", "van")


def moving_instance_ids(info: dict) -> list[int]:
    """The instance ids of a drive's moving vehicles (a kind of :data:`MOVING_KINDS`, not
    parked), from its ``truth/drive.json`` record."""
    return [
        int(i["id"]) for i in info["instances"] if i["kind"] in MOVING_KINDS and not i["parked"]
    ]


def load_moving_mask(
    root: str | os.PathLike, folder: str, frame: int, side: str = "l", ids=None
) -> np.ndarray:
    """(H, W) bool: the pixels of camera ``side`` that show a moving vehicle at ``frame``
    (``ids``: :func:`moving_instance_ids` of the drive, read from its record when None)."""
    if ids is None:
        ids = moving_instance_ids(load_drive_info(root, folder))
    return np.isin(load_truth(root, folder, frame, side)["instance"], np.asarray(ids, np.int32))
