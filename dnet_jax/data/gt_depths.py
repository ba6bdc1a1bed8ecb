"""Export ground-truth depth for a test split to ``gt_depths.npz`` (as Monodepth2 does).

Run as ``python -m dnet_jax.export_gt``. For every line ``folder frame side`` of
``<splits_dir>/<split>/test_files.txt``: ``eigen`` projects the velodyne scan into camera 02
(``generate_depth_map(..., cam=2, vel_depth=True)``); ``eigen_benchmark`` reads the annotated
uint16 PNG / 256; other splits read ``truth/image_0X/%010d.npz`` when present, else as eigen.
``data`` is (N, H, W) float32, or an object array of (H_i, W_i) maps; synthetic truth adds
``instances``, ``camera_height``, ``ground_ratio`` and ``K``. Details: docs/data.md.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dnet_jax.data.kitti import SIDE_TO_CAM, parse_split_line
from dnet_jax.data.split_files import read_split
from dnet_jax.data.velodyne import generate_depth_map


def _as_array(maps: list[np.ndarray]) -> np.ndarray:
    """Stack equal-shaped maps; otherwise an object array holding each map."""
    if len({m.shape for m in maps}) == 1:
        return np.stack(maps)
    out = np.empty(len(maps), dtype=object)
    for i, m in enumerate(maps):
        out[i] = m
    return out


def gt_sources(
    data_path: str | os.PathLike, split: str, lines: Sequence[str]
) -> list[tuple[str, Path]]:
    """(kind, path) of the ground truth of each line: kind is velodyne, png or truth."""
    data_path = Path(data_path)
    out = []
    for line in lines:
        folder, frame, side = parse_split_line(line)
        cam = SIDE_TO_CAM[side or "l"]
        if split == "eigen_benchmark":
            out.append(
                (
                    "png",
                    data_path
                    / folder
                    / "proj_depth"
                    / "groundtruth"
                    / "image_02"
                    / f"{frame:010d}.png",
                )
            )
            continue
        truth = data_path / folder / "truth" / f"image_0{cam}" / f"{frame:010d}.npz"
        if split != "eigen" and truth.is_file():
            out.append(("truth", truth))
        else:
            out.append(
                ("velodyne", data_path / folder / "velodyne_points" / "data" / f"{frame:010d}.bin")
            )
    return out


def export(
    data_path: str | os.PathLike,
    split: str,
    splits_dir: str | os.PathLike | None = None,
    output: str | os.PathLike | None = None,
) -> Path:
    """Write ``gt_depths.npz`` for ``split`` and return its path (see the module docstring).

    Raises:
      FileNotFoundError: data_path, the split file, or ground-truth files are missing (count
        and the first paths).
    """
    data_path = Path(data_path)
    if not data_path.is_dir():
        raise FileNotFoundError(f"--data_path {data_path} is not a directory")
    splits_dir = Path(splits_dir) if splits_dir is not None else data_path / "splits"
    lines = read_split(splits_dir, split, "test")
    sources = gt_sources(data_path, split, lines)
    missing = [str(p) for _, p in sources if not p.is_file()]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} of {len(lines)} ground-truth files of split {split!r} are missing under "
            f"{data_path}; first: {', '.join(missing[:3])}"
        )
    depths, extras = [], {"instances": [], "camera_height": [], "ground_ratio": [], "K": []}
    for line, (kind, path) in zip(lines, sources):
        folder, frame, side = parse_split_line(line)
        if kind == "png":
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"ground-truth PNG {path} could not be decoded")
            depths.append(img.astype(np.float32) / 256.0)
        elif kind == "truth":
            with np.load(path) as z:
                depths.append(z["depth"].astype(np.float32))
                extras["instances"].append(z["instance"].astype(np.int32))
                extras["camera_height"].append(float(z["camera_height"]))
                extras["ground_ratio"].append(float(z["ground_ratio"]))
                extras["K"].append(z["K"].astype(np.float64))
        else:
            calib_dir = data_path / folder.split("/")[0]
            cam = 2 if split == "eigen" else SIDE_TO_CAM[side or "l"]
            depths.append(generate_depth_map(calib_dir, path, cam, vel_depth=True))
    out = Path(output) if output is not None else splits_dir / split / "gt_depths.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"data": _as_array(depths)}
    if len(extras["instances"]) == len(depths):
        arrays.update(
            instances=_as_array(extras["instances"]),
            camera_height=np.array(extras["camera_height"]),
            ground_ratio=np.array(extras["ground_ratio"]),
            K=np.stack(extras["K"]),
        )
    np.savez_compressed(out, **arrays)
    return out
