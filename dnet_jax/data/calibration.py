"""KITTI calibration files: read and write them, and the projections they define.

``key: v1 v2 ...`` per line; raw drives have ``<date>/calib_cam_to_cam.txt`` and
``calib_velo_to_cam.txt``, odometry sequences ``sequences/XX/calib.txt``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np


def read_calib_file(path: str | os.PathLike) -> dict[str, np.ndarray | str]:
    """Parse a KITTI calibration file (``key: v1 v2 ...`` per line).

    Numeric values become float64 arrays; non-numeric values (``calib_time: 09-Jan-2012
    13:57:47``) are kept as stripped strings; blank lines are skipped.

    Raises:
      FileNotFoundError: naming the file when it is absent.
      ValueError: naming the file and line for a line without ``:``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    out: dict[str, np.ndarray | str] = {}
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            if ":" not in line:
                raise ValueError(f"{path}:{lineno}: expected 'key: values', got {line!r}")
            key, value = line.split(":", 1)
            try:
                out[key.strip()] = np.array([float(x) for x in value.split()], dtype=np.float64)
            except ValueError:
                out[key.strip()] = value.strip()
    return out


def write_calib_file(
    path: str | os.PathLike, entries: dict[str, np.ndarray | str | Sequence[float]]
) -> None:
    """Write ``entries`` in KITTI's format (numbers as ``%e``, strings verbatim)."""
    lines = []
    for key, value in entries.items():
        if isinstance(value, str):
            lines.append(f"{key}: {value}")
        else:
            lines.append(f"{key}: " + " ".join(f"{float(v):.6e}" for v in np.ravel(value)))
    Path(path).write_text("\n".join(lines) + "\n")


def calib_matrix(
    calib: dict, key: str, shape: tuple[int, ...], source: str | os.PathLike
) -> np.ndarray:
    """``calib[key]`` reshaped to ``shape``, with one clear error when absent or mis-sized."""
    if key not in calib:
        raise ValueError(f"{source}: no {key!r} entry (have {sorted(calib)})")
    v = calib[key]
    if isinstance(v, str) or v.size != int(np.prod(shape)):
        raise ValueError(f"{source}: {key!r} must hold {int(np.prod(shape))} numbers, got {v!r}")
    return v.reshape(shape)


def velo_to_image(calib_dir: str | os.PathLike, cam: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """KITTI raw projection from velodyne to camera ``cam``'s rectified image.

    ``P_velo→im = P_rect_0c · R_rect_00 · [R | T]`` (3x4, R_rect_00 and [R|T] padded to 4x4),
    and the image shape ``(H, W)`` from ``S_rect_02`` (as the reference does for both cameras).
    """
    calib_dir = Path(calib_dir)
    c2c_path = calib_dir / "calib_cam_to_cam.txt"
    v2c_path = calib_dir / "calib_velo_to_cam.txt"
    cam2cam = read_calib_file(c2c_path)
    velo2cam = read_calib_file(v2c_path)
    V = np.eye(4)
    V[:3, :3] = calib_matrix(velo2cam, "R", (3, 3), v2c_path)
    V[:3, 3] = calib_matrix(velo2cam, "T", (3,), v2c_path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = calib_matrix(cam2cam, "R_rect_00", (3, 3), c2c_path)
    P_rect = calib_matrix(cam2cam, f"P_rect_0{cam}", (3, 4), c2c_path)
    w, h = calib_matrix(cam2cam, "S_rect_02", (2,), c2c_path)
    return P_rect @ R_rect @ V, (int(h), int(w))


def odom_velo_to_image(calib_path: str | os.PathLike, cam: int = 2) -> np.ndarray:
    """KITTI odometry projection ``P_c · [Tr; 0 0 0 1]`` from ``sequences/XX/calib.txt``."""
    calib = read_calib_file(calib_path)
    Tr = np.eye(4)
    Tr[:3, :] = calib_matrix(calib, "Tr", (3, 4), calib_path)
    return calib_matrix(calib, f"P{cam}", (3, 4), calib_path) @ Tr
