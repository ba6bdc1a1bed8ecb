"""The synthetic camera rig: Monodepth2's K, per-date KITTI calibration, rig motion, lidar beams.

Cameras 02/03 are ``BASELINE`` = 0.54 m apart with ``P_rect_0c = K [I | t_c]`` (``CAM_T``);
``R_rect_00`` and the velodyne pose (0.27 m behind, 0.08 m above camera 0) carry small per-date
rotations. World frame: x right, y down, z along the road; ground plane y = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dnet_jax import camera
from dnet_jax.data.calibration import write_calib_file

BASELINE = 0.54
# P_rect_0c = K [I | t_c]: camera c coordinates = rectified camera-0 coordinates + t_c.
CAM_T = {2: np.array([0.06, 0.0, 0.0027]), 3: np.array([0.06 - BASELINE, 0.0, 0.0027])}
# HDL-64E beam elevations, keeping those that can reach the camera frustum (vertical half-FOV
# atan(0.5/1.92) = 14.6°, plus margin for pitch and calibration).
_HDL64_ELEV_DEG = np.concatenate([2.0 - np.arange(32) / 3.0, -8.83 - 0.5 * np.arange(32)])
LIDAR_ELEV_DEG = _HDL64_ELEV_DEG[_HDL64_ELEV_DEG >= -17.0]
LIDAR_AZ_STEP_DEG = 0.16
LIDAR_AZ_HALF_FOV_DEG = 46.0
LIDAR_MAX_RANGE = 120.0


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about the x axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about the y axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about the z axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def attitude(seed: int, drive_index: int, attitude_deg: float) -> tuple[float, float]:
    """A drive's constant camera (pitch, roll) in degrees, uniform in ±``attitude_deg`` (its own
    random stream: the rest of the drive is the same as at 0)."""
    if attitude_deg <= 0:
        return 0.0, 0.0
    rng = np.random.default_rng([seed, drive_index, 7])
    p, r = rng.uniform(-attitude_deg, attitude_deg, 2)
    return float(p), float(r)


def grade(seed: int, drive_index: int, grade_pct: float, z_end: float) -> tuple[float, float]:
    """A drive's road break ``(z_b, g)`` (``Scene.ground_y``): the road is level under the rig
    and climbs (g > 0) or falls with a grade g uniform in ±``grade_pct`` % from z_b, 3-15 m
    past the last frame's rig (its own random stream). ``grade_pct`` 0: ``(inf, 0)``."""
    if grade_pct <= 0:
        return float("inf"), 0.0
    rng = np.random.default_rng([seed, drive_index, 8])
    g = rng.uniform(-grade_pct, grade_pct) / 100.0
    return float(z_end + rng.uniform(3.0, 15.0)), float(g)


def _rodrigues(v: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(v, dtype=np.float64).reshape(3, 1))
    return R


def intrinsics(height: int, width: int) -> np.ndarray:
    """The synthetic camera's (3, 3) K in pixels (pixel centres at integers): Monodepth2's."""
    return camera.intrinsics(height, width, dtype=np.float64)


@dataclass
class DateCalib:
    """Per-date calibration: K (3x3), R_rect (3x3), velodyne->camera-0 R (3x3) and T (3,)."""

    K: np.ndarray
    R_rect: np.ndarray
    R_velo: np.ndarray
    T_velo: np.ndarray
    height: int
    width: int

    def P_rect(self, cam: int) -> np.ndarray:
        return self.K @ np.hstack([np.eye(3), CAM_T[cam][:, None]])


def date_calib(seed: int, date_index: int, height: int, width: int) -> DateCalib:
    rng = np.random.default_rng([seed, 100_000 + date_index])
    R_rect = _rodrigues(rng.normal(0, np.deg2rad(0.3), 3))
    base = np.array(
        [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
    )  # velo (fwd,left,up)->cam
    R_velo = _rodrigues(rng.normal(0, np.deg2rad(0.4), 3)) @ base
    T_velo = np.array([-0.004, -0.076, -0.27]) + rng.normal(0, 0.005, 3)
    return DateCalib(intrinsics(height, width), R_rect, R_velo, T_velo, height, width)


def write_date_calib(date_dir: Path, c: DateCalib) -> None:
    """``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt`` in KITTI's format."""
    date_dir.mkdir(parents=True, exist_ok=True)
    cam = {"calib_time": "01-Jan-2030 12:00:00", "corner_dist": [9.95e-02]}
    cam_t = {0: np.zeros(3), 1: np.array([-BASELINE, 0.0, 0.0]), 2: CAM_T[2], 3: CAM_T[3]}
    for c_id in range(4):
        t = cam_t[c_id]
        P = c.K @ np.hstack([np.eye(3), t[:, None]])
        cam[f"S_0{c_id}"] = [c.width, c.height]
        cam[f"K_0{c_id}"] = c.K
        cam[f"D_0{c_id}"] = np.zeros(5)
        cam[f"R_0{c_id}"] = np.eye(3)
        cam[f"T_0{c_id}"] = -t
        cam[f"S_rect_0{c_id}"] = [c.width, c.height]
        cam[f"R_rect_0{c_id}"] = c.R_rect if c_id == 0 else np.eye(3)
        cam[f"P_rect_0{c_id}"] = P
    write_calib_file(date_dir / "calib_cam_to_cam.txt", cam)
    write_calib_file(
        date_dir / "calib_velo_to_cam.txt",
        {
            "calib_time": "01-Jan-2030 12:00:00",
            "R": c.R_velo,
            "T": c.T_velo,
            "delta_f": [0.0, 0.0],
            "delta_c": [0.0, 0.0],
        },
    )


RIG_SPEED = (0.85, 1.15)  # metres a frame, the range of a drive's mean speed
RIG_SPEED_WOBBLE = 0.08  # the speed's relative sinusoidal wobble within a drive
RIG_MIN_SPEED = RIG_SPEED[0] * (1 - RIG_SPEED_WOBBLE)  # the slowest any drive goes


def trajectory(
    rng, frames: int, lane_x: float, height: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame the rig centre (3,) and its camera-to-world R (3, 3): ~1 m a frame along z at
    ``height`` above the ground in lane ``x = lane_x``, with speed wobble, sway, yaw and pitch."""
    v0 = rng.uniform(*RIG_SPEED)
    ph = rng.uniform(0, 2 * np.pi, 4)
    f = np.arange(frames)
    speed = v0 * (1 + RIG_SPEED_WOBBLE * np.sin(2 * np.pi * f / rng.uniform(15, 30) + ph[0]))
    z = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    x = lane_x + 0.25 * np.sin(2 * np.pi * f / rng.uniform(20, 40) + ph[1])
    yaw = np.deg2rad(1.5) * np.sin(2 * np.pi * f / rng.uniform(12, 30) + ph[2])
    pitch = np.deg2rad(0.7) * np.sin(2 * np.pi * f / rng.uniform(6, 14) + ph[3])
    return [
        (np.array([x[i], -height, z[i]]), rot_y(yaw[i]) @ rot_x(pitch[i])) for i in range(frames)
    ]


def lidar_dirs():
    """Unit beam directions on the (beam, azimuth) grid in the velodyne frame (x fwd, y left,
    z up), as three (64, n_az) arrays, and the azimuths (radians, ascending)."""
    az = np.deg2rad(
        np.arange(-LIDAR_AZ_HALF_FOV_DEG, LIDAR_AZ_HALF_FOV_DEG + 1e-9, LIDAR_AZ_STEP_DEG)
    )
    el = np.deg2rad(LIDAR_ELEV_DEG)
    E, A = np.meshgrid(el, az, indexing="ij")
    return [np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], az
