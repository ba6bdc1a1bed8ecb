"""Closed-form road scenes: exact depth maps of a pitched, rolled ground plane between walls.

Numpy only (float64), for checking ground-plane and scale recovery against exact truth. The
camera frame is X right, Y down, Z forward; the world is level, the camera pitched by p about
its X axis and rolled by r about its Z axis, so a world direction d appears as ``R d`` with
``R = R_x(p) R_z(r)``. The ground normal is then ``N_g = R (0, 1, 0) = (−sin r, cos p cos r,
sin p cos r)``, the ground plane ``N_g · P = h`` (h = camera height), and the walls
``R (±1, 0, 0) · P = w_±`` stand at lateral distances w_+ (right) and w_− (left). A ray that
meets nothing within ``far`` ends on a fronto-parallel backdrop ``Z = far`` (the sky of a
predicted depth map, which saturates at the maximum depth).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np

KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_SIZE = (375, 1242)  # H, W of a KITTI raw frame

LABEL_FAR, LABEL_GROUND, LABEL_WALL = 0, 1, 2


class PlanarScene(NamedTuple):
    depth: np.ndarray  # (H, W) float64, noiseless, metres
    label: np.ndarray  # (H, W) int: LABEL_FAR / LABEL_GROUND / LABEL_WALL
    normal: np.ndarray  # (3,) N_g in the camera frame

    @property
    def ground_ratio(self) -> float:
        return float(np.mean(self.label == LABEL_GROUND))


def camera_rotation(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """``R = R_x(p) R_z(r)``: world (level) directions to camera-frame directions."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return rx @ rz


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``K⁻¹ (u, v, 1)ᵀ`` for every pixel: (H, W, 3), r_z = 1 (so a ray's t is its depth)."""
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def render(
    K: np.ndarray,
    size: tuple[int, int],
    cam_height: float,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
    walls: Optional[tuple[float, float]] = None,
    far: float = 80.0,
) -> PlanarScene:
    """The exact depth of the scene described in the module docstring.

    Args:
      K: (3, 3) intrinsics in pixels of ``size``; size: (H, W).
      cam_height: h in metres; pitch_deg, roll_deg: the camera's attitude.
      walls: ``(w_right, w_left)`` lateral distances in metres, or None for an open road.
      far: the backdrop's depth.
    """
    R = camera_rotation(pitch_deg, roll_deg)
    normal = R @ np.array([0.0, 1.0, 0.0])
    planes = [(normal, cam_height, LABEL_GROUND)]
    if walls is not None:
        planes += [
            (R @ np.array([1.0, 0.0, 0.0]), walls[0], LABEL_WALL),
            (R @ np.array([-1.0, 0.0, 0.0]), walls[1], LABEL_WALL),
        ]
    ray = pixel_rays(K, size)
    depth = np.full(size, float(far))
    label = np.full(size, LABEL_FAR)
    for n, d, lab in planes:
        den = ray @ n
        hit_front = den > 1e-12
        t = np.where(hit_front, d / np.where(hit_front, den, 1.0), np.inf)
        nearer = t < depth
        depth = np.where(nearer, t, depth)
        label = np.where(nearer, lab, label)
    return PlanarScene(depth, label, normal)


def noisy(depth: np.ndarray, rel_sigma: float, seed: int) -> np.ndarray:
    """``D · (1 + ε)``, ε i.i.d. normal with standard deviation ``rel_sigma``, clipped at ±3σ."""
    rng = np.random.default_rng(seed)
    eps = np.clip(rng.standard_normal(depth.shape), -3.0, 3.0) * rel_sigma
    return depth * (1.0 + eps)
