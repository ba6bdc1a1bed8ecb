"""Velodyne scans (KITTI ``.bin``) and the sparse depth maps they project to."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dnet_jax.data.calibration import velo_to_image


def load_velodyne_points(path: str | os.PathLike) -> np.ndarray:
    """A KITTI ``.bin`` scan as (N, 4) float32 (x, y, z, reflectance) in the velodyne frame."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"velodyne file {path} does not exist")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"velodyne file {path} holds {raw.size} floats, not a multiple of 4")
    return raw.reshape(-1, 4)


def project_velodyne(
    points: np.ndarray, P_velo2im: np.ndarray, im_shape: tuple[int, int], vel_depth: bool = False
) -> np.ndarray:
    """Sparse depth map of a scan: ``generate_depth_map`` semantics.

    Keep points with x ≥ 0; ``(u, v, z) = P·[x y z 1]``, divide by z; pixel
    ``(round(u) − 1, round(v) − 1)`` (the devkit's 1-based convention); keep pixels inside the
    image; depth = z (or the velodyne x with ``vel_depth``); where points share a pixel the
    smallest depth wins; negative depths become 0.

    Returns:
      (H, W) float32 depth, 0 where no point landed.
    """
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[pts[:, 0] >= 0]
    hom = np.concatenate([pts[:, :3], np.ones((len(pts), 1))], axis=1)
    im = hom @ np.asarray(P_velo2im, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = im[:, :2] / im[:, 2:3]
    depth = pts[:, 0] if vel_depth else im[:, 2]
    u = np.round(uv[:, 0]) - 1
    v = np.round(uv[:, 1]) - 1
    h, w = im_shape
    ok = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, depth = u[ok].astype(np.int64), v[ok].astype(np.int64), depth[ok]
    out = np.full(h * w, np.inf)
    np.minimum.at(out, v * w + u, depth)
    out[~np.isfinite(out)] = 0.0
    out[out < 0] = 0.0
    return out.reshape(h, w).astype(np.float32)


def generate_depth_map(
    calib_dir: str | os.PathLike,
    velo_filename: str | os.PathLike,
    cam: int = 2,
    vel_depth: bool = False,
) -> np.ndarray:
    """Project one velodyne scan into camera ``cam`` of the drive's date folder ``calib_dir``.

    Returns:
      (H, W) float32 depth at the size given by ``S_rect_02``, 0 = no data.
    """
    P, shape = velo_to_image(calib_dir, cam)
    return project_velodyne(load_velodyne_points(velo_filename), P, shape, vel_depth)
