"""``--intrinsics``: K in pixels from numbers, a KITTI calibration file, a 3×3 text or JSON file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dnet_jax.data.calibration import read_calib_file


def parse_intrinsics(spec: list[str]) -> np.ndarray:
    """K (3, 3) float32 in pixels of the input image from ``--intrinsics``.

    Accepted: four numbers ``FX FY CX CY`` (or one ``fx,fy,cx,cy``); a KITTI calibration file
    (``calib_cam_to_cam.txt``: ``P_rect_02``; an odometry ``calib.txt``: ``P2``); a text file
    holding a 3×3 matrix; a JSON file holding a 3×3 list or ``{"fx", "fy", "cx", "cy"}``.
    Raises ValueError naming the flag and the value.
    """

    def from_numbers(vals, what):
        try:
            fx, fy, cx, cy = (float(v) for v in vals)
        except ValueError:
            raise ValueError(f"--intrinsics {what}: expected four numbers FX FY CX CY") from None
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float32)

    if len(spec) == 4:
        return from_numbers(spec, " ".join(spec))
    if len(spec) != 1:
        raise ValueError(f"--intrinsics {' '.join(spec)}: give FX FY CX CY, fx,fy,cx,cy or a file")
    s = spec[0]
    path = Path(s).expanduser()
    if not path.is_file():
        if "," in s:
            return from_numbers(s.split(","), s)
        raise ValueError(f"--intrinsics {s}: no such file, and not fx,fy,cx,cy")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".json":
            obj = json.loads(text)
            if isinstance(obj, dict):
                return from_numbers([obj[k] for k in ("fx", "fy", "cx", "cy")], s)
            K = np.asarray(obj, np.float64)
        elif ":" in text:
            calib = read_calib_file(path)
            key = next((k for k in ("P_rect_02", "P2") if k in calib), None)
            if key is None:
                raise ValueError("no P_rect_02 or P2 entry")
            K = np.asarray(calib[key], np.float64).reshape(3, 4)[:, :3]
        else:
            K = np.loadtxt(path, ndmin=2)
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"--intrinsics {s}: cannot read intrinsics ({e})") from None
    if K.shape != (3, 3):
        raise ValueError(f"--intrinsics {s}: expected a 3x3 matrix, got shape {K.shape}")
    return K.astype(np.float32)
