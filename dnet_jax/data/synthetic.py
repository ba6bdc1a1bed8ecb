"""Procedural driving sequences written in the KITTI raw layout, with exact truth.

``python -m dnet_jax.data.synthetic --out DIR --drives N --frames M --height H --width W --seed S``

Scene (world frame: x right, y down, z along the road; ground plane y = 0): a textured road
with lane markings, kerbs, tiled sidewalks and verges; façades, fences and gaps along both
sides with a taller backdrop behind; parked and stopped cars (two boxes each: body and glass
cabin) and poles; sky at infinity. In some drives a truck and a van drive just ahead in a
traffic jam, coming as close as ~1.5 m, so the fraction of ground pixels spans < 1 % to > 30 %.
The camera rig moves ~1 m per frame along the road with small yaw, pitch and lateral sway.
Textures are multi-scale spectral noise plus patterns, mip-mapped, drawn anew for every drive.
Rendering is vectorised numpy ray casting (one ray per pixel centre); determinism: drive d
draws everything from ``default_rng([seed, d])``.

Files (``<date>`` = ``2030_01_0k``, k = 1 + drive index mod 2; ``<drive>`` =
``<date>/<date>_drive_%04d_sync``)::

    <date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt      KITTI format, KITTI-like numbers
    <drive>/image_0{2,3}/data/%010d.jpg (or .png)           left / right rectified colour
    <drive>/velodyne_points/data/%010d.bin                  float32 x y z reflectance, velodyne frame
                                                            (HDL-64E-like beams within the camera's view)
    <drive>/truth/image_0{2,3}/%010d.npz                    exact truth of that camera (below)
    <drive>/object_masks/image_02/%010d.png                 uint16 car instance ids, 0 = none
    <drive>/truth/drive.json                                drive parameters and instance list
    splits/synthetic/{train,val,test}_files.txt             Monodepth2 lines "folder frame side"
    synthetic_dataset.json                                  generation parameters, written last

Truth ``.npz`` keys: ``depth`` (H, W) float32 z-depth in metres, 0 for sky (no surface);
``instance`` (H, W) int32 vehicle instance id, 0 = none; ``ground`` (H, W) bool road-plane
pixels; ``pose`` (4, 4) float64 camera-to-world; ``camera_height`` float64 metres above the
ground plane; ``K`` (3, 3) float64 intrinsics of this image (pixel centres at integers);
``ground_ratio`` float64 = ground.mean(). Read with :func:`load_truth` and
:func:`load_object_mask`.

Calibration. Every date uses exactly Monodepth2's normalised K (fx = 0.58 W, fy = 1.92 H,
cx = W/2, cy = H/2) so its default intrinsics are exact here. ``P_rect_0c = K [I | t_c]`` with
cameras 02/03 0.54 m apart; ``R_rect_00`` and the velodyne pose (0.27 m behind, 0.08 m above
camera 0) carry small per-date rotations. P_rect uses the pixel-centres-at-integers convention
of the renderer; note that ``generate_depth_map`` (the KITTI devkit convention) then puts each
point one pixel up-left of its exact projection.

Splits. Test = the last drive (all frames, side l), val = the one before (frames 1..M−2,
l and r), train = the rest (frames 1..M−2, l and r); with fewer than 3 drives the splits share.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import shutil
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dnet_jax import camera
from dnet_jax.data.kitti import write_calib_file

VERSION = 1
MARKER = "synthetic_dataset.json"
SPLIT_NAME = "synthetic"
DEFAULTS = dict(drives=16, frames=40, height=188, width=620, seed=0, camera_height=1.65, png=False)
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

SKY, GROUND, WALL, BOX = 0, 1, 2, 3
BODY, GLASS, POLE, DARK = 0, 1, 2, 3  # box materials
FACADE, FENCE, BACKDROP = 0, 1, 2  # wall kinds
VEHICLE_KINDS = ("car", "truck", "van")
_EDGES = np.array(
    [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6), (5, 7), (6, 7)]
)


# --------------------------------------------------------------------------------------------
# Small geometry helpers


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# Textures


def spectral_noise(rng: np.random.Generator, h: int, w: int, beta: float) -> np.ndarray:
    """Periodic noise with power spectrum ∝ 1/f^β, zero mean, unit std, (h, w) float32."""
    spec = np.fft.rfft2(rng.standard_normal((h, w)))
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec *= f ** (-beta / 2.0)
    spec[0, 0] = 0.0
    n = np.fft.irfft2(spec, s=(h, w))
    return ((n - n.mean()) / (n.std() + 1e-12)).astype(np.float32)


def _mips(img: np.ndarray, levels: int = 7) -> list[np.ndarray]:
    out = [np.ascontiguousarray(img, dtype=np.float32)]
    while len(out) < levels and min(out[-1].shape[:2]) >= 4:
        a = out[-1]
        out.append(cv2.resize(a, (a.shape[1] // 2, a.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return out


@dataclass
class Texture:
    """A mip-mapped RGB atlas; ``ppm`` texels per metre; wraps in both axes."""

    mips: list[np.ndarray]
    ppm: float

    def sample(self, col: np.ndarray, row: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear lookup at level-0 texel coordinates, LOD = log2(footprint·ppm); (N, 3)."""
        n = col.shape[0]
        if n == 0:
            return np.empty((0, 3), np.float32)
        top = len(self.mips) - 1
        lod = np.clip(
            np.log2(np.maximum(footprint * self.ppm, 1e-6)), 0.0, max(top - 1e-3, 0.0)
        ).astype(np.float32)
        l0 = lod.astype(np.int8)
        order = np.argsort(l0, kind="stable")  # radix sort for int8
        bounds = np.searchsorted(l0[order], np.arange(top + 2))
        cs, rs = col[order], row[order]
        a = np.empty((n, 3), np.float32)
        b = np.empty((n, 3), np.float32)
        for level in range(top + 1):
            i, j = bounds[level], bounds[level + 1]
            if i == j:
                continue
            a[i:j] = self._at(level, cs[i:j], rs[i:j])
            b[i:j] = self._at(min(level + 1, top), cs[i:j], rs[i:j])
        b -= a
        b *= (lod - l0)[order, None]
        a += b
        out = np.empty((n, 3), np.float32)
        out[order] = a
        return out

    def _at(self, level: int, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        s = 2.0**level
        return _remap(self.mips[level], (col + 0.5) / s - 0.5, (row + 0.5) / s - 0.5)


def _remap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of ``img`` at float pixel coordinates; (N,) -> (N, C)."""
    n = x.shape[0]
    width = 1024
    rows = max(1, -(-n // width))
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(
        img,
        mx.reshape(rows, width),
        my.reshape(rows, width),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(rows * width, -1)[:n]


def _palette(rng, base, spread):
    return np.clip(np.asarray(base) + rng.uniform(-spread, spread, 3), 0.02, 0.98).astype(
        np.float32
    )


def ground_texture(
    rng,
    road_half: float,
    sidewalk: float,
    half_extent: float,
    ppm: float = 20.0,
    period: float = 24.0,
) -> Texture:
    """Road (asphalt, centre dashes, edge lines), kerbs, tiled sidewalks, verges over
    x ∈ [−half_extent, half_extent] (columns) and one z period (rows)."""
    rows, cols = int(period * ppm), int(2 * half_extent * ppm)
    z = (np.arange(rows) + 0.5) / ppm
    x = (np.arange(cols) + 0.5) / ppm - half_extent
    X, Z = np.meshgrid(x, z)
    ax = np.abs(X)
    fine, coarse, mid = (spectral_noise(rng, rows, cols, b) for b in (0.8, 3.2, 2.0))
    asphalt = _palette(rng, [0.3, 0.3, 0.31], 0.06)
    img = asphalt * (1 + 0.18 * fine + 0.16 * coarse)[..., None]
    # repair patches
    for _ in range(rng.integers(2, 7)):
        px, pz = rng.uniform(-road_half, road_half), rng.uniform(0, period)
        sx, sz = rng.uniform(0.5, 2.5), rng.uniform(0.5, 4.0)
        m = (np.abs(X - px) < sx) & (np.abs(((Z - pz + period / 2) % period) - period / 2) < sz)
        img[m] *= rng.uniform(0.7, 1.25)
    paint = np.float32(rng.uniform(0.78, 0.92)) * (1 + 0.08 * fine)[..., None]
    dash_period = float(rng.choice([6.0, 8.0, 12.0]))
    dash_len = dash_period * rng.uniform(0.35, 0.6)
    centre = (ax < 0.07) & ((Z % dash_period) < dash_len)
    edge = (
        (ax > road_half - 0.45) & (ax < road_half - 0.3)
        if rng.random() < 0.8
        else np.zeros_like(centre)
    )
    wear = mid > -0.6
    img = np.where(((centre | edge) & wear)[..., None], paint, img)
    kerb = (ax >= road_half) & (ax < road_half + 0.25)
    img[kerb] = _palette(rng, [0.62, 0.62, 0.6], 0.08) * (1 + 0.12 * fine[kerb])[:, None]
    tile = float(rng.choice([0.3, 0.4, 0.5, 0.6]))
    side = (ax >= road_half + 0.25) & (ax < road_half + sidewalk)
    ti = np.floor(X / tile).astype(np.int64) * 7919 + np.floor(Z / tile).astype(np.int64)
    tile_rand = np.random.default_rng(int(rng.integers(1 << 30))).uniform(0.85, 1.15, 4096)[
        ti % 4096
    ]
    grout = ((X / tile) % 1 < 0.07) | ((Z / tile) % 1 < 0.07)
    stone = _palette(rng, [0.55, 0.5, 0.45], 0.12)
    sw = stone * (tile_rand * (1 + 0.1 * fine) * np.where(grout, 0.6, 1.0))[..., None]
    img = np.where(side[..., None], sw, img)
    verge = ax >= road_half + sidewalk
    grass = _palette(rng, [0.3, 0.38, 0.2], 0.1)
    gv = grass * (1 + 0.3 * fine + 0.25 * coarse)[..., None]
    img = np.where(verge[..., None], gv, img)
    return Texture(_mips(np.clip(img, 0, 1)), ppm)


def facade_texture(
    rng, ppm: float = 16.0, period: float = 48.0, height: float = 24.0, haze: float = 0.0
) -> Texture:
    """Plaster walls with a window grid (rows = height above ground, columns = along z)."""
    rows, cols = int(height * ppm), int(period * ppm)
    y = (np.arange(rows) + 0.5) / ppm
    z = (np.arange(cols) + 0.5) / ppm
    Z, Y = np.meshgrid(z, y)
    n1, n2 = spectral_noise(rng, rows, cols, 1.0), spectral_noise(rng, rows, cols, 2.6)
    wall = _palette(rng, [0.6, 0.55, 0.5], 0.2)
    img = wall * (1 + 0.1 * n1 + 0.15 * n2)[..., None]
    floor_h = rng.uniform(2.8, 3.6)
    spacing = period / max(1, round(period / rng.uniform(2.2, 3.8)))
    win_w = min(spacing * 0.7, rng.uniform(0.8, 1.6))
    win_h = rng.uniform(1.1, 1.8)
    sill = rng.uniform(0.7, 1.0)
    fy = Y % floor_h
    fz = Z % spacing
    window = (
        (fy > sill)
        & (fy < sill + win_h)
        & (fz > (spacing - win_w) / 2)
        & (fz < (spacing + win_w) / 2)
    )
    window &= Y > floor_h * (0.0 if rng.random() < 0.5 else 1.0)
    frame = (
        (fy > sill - 0.1)
        & (fy < sill + win_h + 0.1)
        & (fz > (spacing - win_w) / 2 - 0.1)
        & (fz < (spacing + win_w) / 2 + 0.1)
    )
    glass = _palette(rng, [0.18, 0.22, 0.28], 0.06)
    img = np.where(
        frame[..., None], np.float32(rng.uniform(0.7, 0.95)) * (1 + 0.05 * n1)[..., None], img
    )
    img = np.where(window[..., None], glass * (1 + 0.25 * n2 + 0.1 * n1)[..., None], img)
    cornice = fy < 0.15
    img[cornice] *= 0.8
    if haze:
        img = img * (1 - haze) + haze * np.array([0.7, 0.75, 0.82], np.float32)
    return Texture(_mips(np.clip(img, 0, 1)), ppm)


def fence_texture(rng, ppm: float = 40.0, period: float = 8.0, height: float = 3.0) -> Texture:
    rows, cols = int(height * ppm), int(period * ppm)
    z = (np.arange(cols) + 0.5) / ppm
    y = (np.arange(rows) + 0.5) / ppm
    Z, Y = np.meshgrid(z, y)
    n = spectral_noise(rng, rows, cols, 1.2)
    slat = float(rng.choice([0.1, 0.125, 0.16, 0.2]))
    col = _palette(rng, [0.45, 0.35, 0.25], 0.15)
    gap = (Z % slat) < slat * 0.25
    img = col * (1 + 0.15 * n)[..., None] * np.where(gap, 0.45, 1.0)[..., None]
    rail = (np.abs(Y - 0.4) < 0.05) | (np.abs(Y - 1.3) < 0.05)
    img[rail] *= 0.7
    return Texture(_mips(np.clip(img, 0, 1)), ppm)


def noise_texture(rng, ppm: float = 64.0, period: float = 4.0) -> Texture:
    n = int(period * ppm)
    a, b = spectral_noise(rng, n, n, 1.0), spectral_noise(rng, n, n, 2.5)
    g = np.clip(1 + 0.12 * a + 0.12 * b, 0.5, 1.5)
    return Texture(_mips(np.repeat(g[..., None], 3, axis=2)), ppm)


# --------------------------------------------------------------------------------------------
# Scene


@dataclass
class Walls:
    """Vertical planes x = const facing the road, cut into segments along z."""

    x: np.ndarray  # (P,)
    side: np.ndarray  # (P,) −1 left, +1 right
    bounds: list[np.ndarray]  # per plane (n+1,) z boundaries
    seg_start: np.ndarray  # (P,) first global segment id of each plane
    heights: np.ndarray  # (S,) per global segment
    kinds: np.ndarray  # (S,)
    tints: np.ndarray  # (S, 3)
    offsets: np.ndarray  # (S,) texture offset along z
    textures: list[int]  # (S,) texture index


@dataclass
class Boxes:
    lo: np.ndarray  # (N, 3)
    hi: np.ndarray  # (N, 3)
    inst: np.ndarray  # (N,) vehicle instance id, 0 = none
    albedo: np.ndarray  # (N, 3)
    mat: np.ndarray  # (N,)

    @staticmethod
    def concat(parts: Sequence["Boxes"]) -> "Boxes":
        return Boxes(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("lo", "hi", "inst", "albedo", "mat")
            )
        )


@dataclass
class Scene:
    road_half: float
    sidewalk: float
    ground_half: float
    walls: Walls
    boxes: Boxes
    ground_tex: Texture
    wall_tex: list[Texture]
    box_tex: Texture
    sun: np.ndarray
    ambient: float
    sun_colour: np.ndarray
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    clouds: np.ndarray
    jam: dict | None
    instances: list[dict] = field(default_factory=list)

    def dynamic_boxes(self, rig_z: float, frame: int) -> Boxes | None:
        """The jam's truck and van at this frame (they drive with the camera)."""
        if self.jam is None:
            return None
        j = self.jam
        gap = j["gap_min"] + (j["gap_max"] - j["gap_min"]) * (
            1 - np.exp(-(((frame - j["centre"]) / j["width"]) ** 2))
        )
        parts = []
        for v, g in ((j["truck"], gap), (j["van"], gap * j["van_ratio"] + 1.0)):
            z0 = rig_z + g
            lo = v["lo"] + np.array([0, 0, z0])
            hi = v["hi"] + np.array([0, 0, z0])
            parts.append(Boxes(lo, hi, v["inst"], v["albedo"], v["mat"]))
        return Boxes.concat(parts)


def _car(
    rng, x_centre: float, z0: float, inst: int, length=None, width=None, facing=1
) -> tuple[Boxes, float]:
    L = length or rng.uniform(3.8, 4.8)
    W = width or rng.uniform(1.65, 1.9)
    body_top = rng.uniform(0.95, 1.15)
    cab_top = body_top + rng.uniform(0.4, 0.55)
    colour = _palette(
        rng,
        rng.choice(
            [
                [0.7, 0.1, 0.1],
                [0.1, 0.2, 0.6],
                [0.8, 0.8, 0.8],
                [0.15, 0.15, 0.15],
                [0.5, 0.5, 0.55],
                [0.1, 0.45, 0.2],
                [0.85, 0.7, 0.2],
            ]
        ),
        0.08,
    )
    cab_front = rng.uniform(0.8, 1.2)
    cab_back = rng.uniform(0.6, 1.0)
    lo = np.array(
        [[x_centre - W / 2, -body_top, z0], [x_centre - W / 2 + 0.1, -cab_top, z0 + cab_back]]
    )
    hi = np.array(
        [
            [x_centre + W / 2, -0.12, z0 + L],
            [x_centre + W / 2 - 0.1, -body_top + 0.01, z0 + L - cab_front],
        ]
    )
    if facing < 0:
        lo[1, 2], hi[1, 2] = z0 + cab_front, z0 + L - cab_back
    return Boxes(
        lo, hi, np.array([inst, inst]), np.stack([colour, colour]), np.array([BODY, GLASS])
    ), L


def _segments(
    rng, z_from, z_to, kinds_p, length_range, height_range
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bounds, kinds, heights = [z_from], [], []
    while bounds[-1] < z_to:
        kind = rng.choice(len(kinds_p), p=kinds_p)
        bounds.append(bounds[-1] + rng.uniform(*length_range[kind]))
        kinds.append(kind)
        heights.append(rng.uniform(*height_range[kind]))
    return np.array(bounds), np.array(kinds), np.array(heights)


def make_scene(
    rng: np.random.Generator, z_from: float, z_to: float, jam: bool, lane_x: float, road_half: float
) -> Scene:
    sidewalk = rng.uniform(1.8, 3.5)
    wall_x = road_half + sidewalk
    back_off = rng.uniform(8.0, 18.0)
    ground_half = wall_x + back_off + 2.0
    # walls: kinds 0 facade, 1 fence, 2 gap (height 0)
    wall_tex = [
        facade_texture(rng),
        facade_texture(rng),
        fence_texture(rng),
        facade_texture(rng, haze=0.35),
    ]
    xs, sides, bounds, seg_start = [], [], [], []
    heights, kinds, tints, offsets, texs = [], [], [], [], []
    for side in (-1, 1):
        for layer in (0, 1):
            if layer == 0:
                p = np.array([0.65, 0.2, 0.15]) if rng.random() < 0.7 else np.array([0.2, 0.6, 0.2])
                b, k, h = _segments(
                    rng, z_from, z_to, p, [(8, 30), (6, 25), (4, 12)], [(5, 18), (1.2, 2.2), (0, 0)]
                )
                x = side * wall_x
            else:
                b, k, h = _segments(
                    rng,
                    z_from,
                    z_to,
                    np.array([0.85, 0.0, 0.15]),
                    [(10, 40), (1, 2), (5, 15)],
                    [(10, 24), (0, 0), (0, 0)],
                )
                x = side * (wall_x + back_off)
            seg_start.append(len(heights))
            xs.append(x)
            sides.append(side)
            bounds.append(b)
            for kk, hh in zip(k, h):
                heights.append(0.0 if kk == 2 else hh)
                kinds.append(BACKDROP if layer else (FENCE if kk == 1 else FACADE))
                tints.append(rng.uniform(0.75, 1.25, 3) * rng.uniform(0.85, 1.15))
                offsets.append(rng.uniform(0, 48))
                texs.append(3 if layer else (2 if kk == 1 else (0 if side < 0 else 1)))
    walls = Walls(
        np.array(xs),
        np.array(sides),
        bounds,
        np.array(seg_start),
        np.array(heights),
        np.array(kinds),
        np.array(tints, dtype=np.float32),
        np.array(offsets),
        texs,
    )

    parts, instances = [], []
    inst = 0
    for side in (-1, 1):  # parked cars along both kerbs, density varying per drive and side
        density = rng.uniform(0.1, 0.75)
        z = z_from + rng.uniform(0, 6)
        while z < z_to:
            if rng.random() < density:
                inst += 1
                box, L = _car(rng, side * (road_half - 1.15), z, inst, facing=side)
                parts.append(box)
                instances.append({"id": inst, "kind": "car", "parked": True})
                z += L + rng.uniform(0.8, 3.0)
            else:
                z += rng.uniform(3.0, 12.0)
    z = z_from + rng.uniform(10, 30)  # stopped cars in the opposite lane
    while z < z_to:
        inst += 1
        box, L = _car(rng, -lane_x + rng.uniform(-0.3, 0.3), z, inst, facing=-1)
        parts.append(box)
        instances.append({"id": inst, "kind": "car", "parked": False})
        z += L + rng.uniform(15, 45)
    z = z_from + rng.uniform(0, 10)  # poles on the sidewalks
    pole = []
    while z < z_to:
        for side in (-1, 1):
            if rng.random() < 0.7:
                x = side * (road_half + 0.5)
                h = rng.uniform(3.5, 7.0)
                pole.append(([x - 0.09, -h, z - 0.09], [x + 0.09, 0.0, z + 0.09]))
        z += rng.uniform(12, 30)
    if pole:
        lo, hi = (np.array(v, dtype=np.float64) for v in zip(*pole))
        grey = _palette(rng, [0.45, 0.45, 0.47], 0.1)
        parts.append(
            Boxes(
                lo,
                hi,
                np.zeros(len(lo), np.int64),
                np.tile(grey, (len(lo), 1)),
                np.full(len(lo), POLE),
            )
        )
    boxes = (
        Boxes.concat(parts)
        if parts
        else Boxes(
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
        )
    )

    jam_spec = None
    if jam:
        t_id, v_id = inst + 1, inst + 2
        instances += [
            {"id": t_id, "kind": "truck", "parked": False},
            {"id": v_id, "kind": "van", "parked": False},
        ]
        tw, th, tl = rng.uniform(2.4, 2.55), rng.uniform(3.4, 3.9), rng.uniform(7, 10)
        tcol = _palette(rng, [0.75, 0.75, 0.72], 0.2)
        truck = dict(
            lo=np.array([[lane_x - tw / 2, -th, 0.0], [lane_x - tw / 2 + 0.15, -0.45, 0.3]]),
            hi=np.array([[lane_x + tw / 2, -0.45, tl], [lane_x + tw / 2 - 0.15, 0.0, tl - 0.5]]),
            inst=np.array([t_id, t_id]),
            albedo=np.stack([tcol, np.full(3, 0.08, np.float32)]),
            mat=np.array([BODY, DARK]),
        )
        vw, vh, vl = rng.uniform(1.9, 2.1), rng.uniform(2.3, 2.8), rng.uniform(4.8, 6)
        vcol = _palette(rng, [0.8, 0.8, 0.85], 0.15)
        vx = -lane_x
        van = dict(
            lo=np.array([[vx - vw / 2, -vh, 0.0]]),
            hi=np.array([[vx + vw / 2, -0.15, vl]]),
            inst=np.array([v_id]),
            albedo=vcol[None],
            mat=np.array([BODY]),
        )
        jam_spec = dict(
            truck=truck,
            van=van,
            gap_min=rng.uniform(1.0, 1.4),
            gap_max=rng.uniform(25, 40),
            centre=None,
            width=None,
            van_ratio=rng.uniform(0.8, 1.1),
        )

    sun_el, sun_az = np.deg2rad(rng.uniform(25, 65)), rng.uniform(-np.pi, np.pi)
    sun = np.array(
        [np.cos(sun_el) * np.sin(sun_az), -np.sin(sun_el), np.cos(sun_el) * np.cos(sun_az)]
    )
    clouds = np.clip(spectral_noise(rng, 128, 512, 3.0) * 0.6 + rng.uniform(-0.8, 0.2), 0, 1)
    return Scene(
        road_half=road_half,
        sidewalk=sidewalk,
        ground_half=ground_half,
        walls=walls,
        boxes=boxes,
        ground_tex=ground_texture(rng, road_half, sidewalk, ground_half),
        wall_tex=wall_tex,
        box_tex=noise_texture(rng),
        sun=sun,
        ambient=float(rng.uniform(0.45, 0.6)),
        sun_colour=rng.uniform(0.95, 1.1, 3).astype(np.float32),
        sky_horizon=_palette(rng, [0.78, 0.84, 0.92], 0.06),
        sky_zenith=_palette(rng, [0.35, 0.55, 0.85], 0.08),
        clouds=clouds.astype(np.float32),
        jam=jam_spec,
        instances=instances,
    )


# --------------------------------------------------------------------------------------------
# Ray casting (structure of arrays on a 2-D ray grid; boxes tested inside screen rectangles)


@dataclass
class Hits:
    t: np.ndarray  # (R, C) ray parameter (z-depth for camera rays, range for unit rays), inf = sky
    mat: np.ndarray  # (R, C) SKY/GROUND/WALL/BOX
    ref: np.ndarray  # (R, C) global wall segment or box index, −1 otherwise


def rotate(R: np.ndarray, d: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``R @ d`` for a direction field given as three broadcastable component arrays."""
    return [R[i, 0] * d[0] + R[i, 1] * d[1] + R[i, 2] * d[2] for i in range(3)]


def cast(
    origin: np.ndarray, d: Sequence[np.ndarray], scene: Scene, boxes: Boxes, rects=None
) -> Hits:
    """Nearest surface along the rays ``origin + t·d`` (world frame).

    Args:
      d: three (R, C) arrays, the ray directions' x, y, z.
      rects: per box ``(r0, r1, c0, c1)`` (exclusive ends) of the grid that can see it, or None
        for an invisible box; ``rects=None`` tests every box on the whole grid.
    """
    dx, dy, dz = (np.ascontiguousarray(a, dtype=np.float64) for a in d)
    shape = dx.shape
    inv = [1.0 / np.where(np.abs(a) < 1e-12, 1e-12, a) for a in (dx, dy, dz)]
    t = np.where(dy > 1e-12, -origin[1] * inv[1], np.inf)
    mat = np.where(np.isfinite(t), np.int8(GROUND), np.int8(SKY)).astype(np.int8)
    ref = np.full(shape, -1, np.int64)
    w = scene.walls
    for p in range(len(w.x)):
        facing = dx * w.side[p] > 1e-12
        cols = np.nonzero(facing.any(axis=0))[0]  # only columns with rays towards the plane
        if cols.size == 0:
            continue
        sl = (slice(None), slice(cols[0], cols[-1] + 1))
        tw = (w.x[p] - origin[0]) * inv[0][sl]
        y = origin[1] + tw * dy[sl]
        z = origin[2] + tw * dz[sl]
        b = w.bounds[p]
        seg = np.searchsorted(b, z, side="right") - 1
        inside = (seg >= 0) & (seg < len(b) - 1)
        seg = np.clip(seg, 0, len(b) - 2) + w.seg_start[p]
        tcur = t[sl]
        ok = facing[sl] & (tw < tcur) & inside & (y <= 0) & (y >= -w.heights[seg])
        tcur[ok] = tw[ok]
        mat[sl][ok] = WALL
        ref[sl][ok] = seg[ok]
    full = (0, shape[0], 0, shape[1])
    for k in range(len(boxes.lo)):
        rect = full if rects is None else rects[k]
        if rect is None:
            continue
        sl = (slice(rect[0], rect[1]), slice(rect[2], rect[3]))
        tmin = np.full(t[sl].shape, -np.inf)
        tmax = np.full(t[sl].shape, np.inf)
        for a in range(3):
            iv = inv[a][sl]
            ta = (boxes.lo[k, a] - origin[a]) * iv
            tb = (boxes.hi[k, a] - origin[a]) * iv
            tmin = np.maximum(tmin, np.minimum(ta, tb))
            tmax = np.minimum(tmax, np.maximum(ta, tb))
        tc = t[sl]
        hit = (tmax >= tmin) & (tmin > 1e-6) & (tmin < tc)
        if hit.any():
            tc[hit] = tmin[hit]
            mat[sl][hit] = BOX
            ref[sl][hit] = k
    return Hits(t, mat, ref)


def _corners(boxes: Boxes) -> np.ndarray:
    """(N, 8, 3) box corners; bit a of the corner index selects ``hi`` on axis a."""
    bits = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], bool)
    return np.where(bits[None], boxes.hi[:, None], boxes.lo[:, None])


def _box_rects(
    boxes: Boxes,
    R: np.ndarray,
    centre: np.ndarray,
    K: np.ndarray,
    h: int,
    w: int,
    max_range: float = 150.0,
    near: float = 0.05,
):
    """Each box's screen bounding rectangle ``(r0, r1, c0, c1)`` (None when off screen).

    The box is clipped to ``z ≥ near`` (corners in front plus edge crossings), then its points
    are projected; a pinhole maps segments to segments, so the rectangle is conservative.
    """
    cam = (_corners(boxes) - centre) @ R  # X_c = Rᵀ (X − c), row form
    out = []
    for k in range(len(boxes.lo)):
        P = cam[k]
        zs = P[:, 2]
        if (zs <= near).all() or np.sqrt((P * P).sum(1)).min() > max_range:
            out.append(None)
            continue
        pts = [P[zs > near]]
        a, b = P[_EDGES[:, 0]], P[_EDGES[:, 1]]
        za, zb = a[:, 2], b[:, 2]
        cross = (za - near) * (zb - near) < 0
        if cross.any():
            s = (near - za[cross]) / (zb[cross] - za[cross])
            pts.append(a[cross] + s[:, None] * (b[cross] - a[cross]))
        Q = np.concatenate(pts)
        u = K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2]
        v = K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]
        c0, c1 = max(0, int(np.floor(u.min())) - 1), min(w, int(np.ceil(u.max())) + 2)
        r0, r1 = max(0, int(np.floor(v.min())) - 1), min(h, int(np.ceil(v.max())) + 2)
        out.append((r0, r1, c0, c1) if c0 < c1 and r0 < r1 else None)
    return out


def _lidar_rects(
    boxes: Boxes,
    A_world: np.ndarray,
    origin: np.ndarray,
    az: np.ndarray,
    n_beams: int,
    max_range: float = LIDAR_MAX_RANGE,
):
    """Each box's azimuth interval on the (beam, azimuth) grid, all beams (None when unseen).

    The top view of a box is a convex polygon; when it lies in front of the scanner its
    azimuth extremes are at corners, so the interval is conservative.
    """
    v = (_corners(boxes) - origin) @ A_world  # velodyne-frame corners
    out = []
    n_az = len(az)
    for k in range(len(boxes.lo)):
        P = v[k]
        if (P[:, 0] <= 0).all() or np.sqrt((P * P).sum(1)).min() > max_range:
            out.append(None)
            continue
        if (P[:, 0] <= 0).any():
            out.append((0, n_beams, 0, n_az))
            continue
        a = np.arctan2(P[:, 1], P[:, 0])
        c0 = max(0, int(np.searchsorted(az, a.min(), side="left")) - 1)
        c1 = min(n_az, int(np.searchsorted(az, a.max(), side="right")) + 1)
        out.append((0, n_beams, c0, c1) if c0 < c1 else None)
    return out


# --------------------------------------------------------------------------------------------
# Shading


def shade(
    origin: np.ndarray,
    d: Sequence[np.ndarray],
    hits: Hits,
    scene: Scene,
    boxes: Boxes,
    fx: float,
    rects=None,
) -> np.ndarray:
    """RGB in [0, 1], (R·C, 3), of camera rays (directions with camera-z = 1, so t = z-depth).

    ``rects`` (the boxes' screen rectangles) enables contact shadows under vehicles."""
    dx, dy, dz = (np.ascontiguousarray(a).ravel() for a in d)
    t = hits.t.ravel()
    mat = hits.mat.ravel()
    ref = hits.ref.ravel()
    n = t.shape[0]
    rgb = np.zeros((n, 3), np.float32)
    norm_d = np.sqrt(dx * dx + dy * dy + dz * dz)
    tf = np.where(np.isfinite(t), t, 0.0)
    Px, Py, Pz = origin[0] + tf * dx, origin[1] + tf * dy, origin[2] + tf * dz
    amb = scene.ambient

    def footprint(idx, cos):  # metres per pixel on the surface, widened at grazing angles
        return t[idx] / fx / np.sqrt(np.maximum(np.abs(cos), 0.03))

    s = np.nonzero(mat == SKY)[0]
    if s.size:
        el = np.clip(-dy[s] / norm_d[s], -0.2, 1.0)
        a = (np.clip(el / 0.6, 0, 1) ** 0.7)[:, None]
        col = scene.sky_horizon * (1 - a) + scene.sky_zenith * a
        az = np.arctan2(dx[s], dz[s])
        cl = _remap(
            scene.clouds,
            ((az / (2 * np.pi)) % 1.0) * scene.clouds.shape[1],
            np.clip(el, 0, 1) * (scene.clouds.shape[0] - 1),
        )
        rgb[s] = col * (1 - 0.8 * cl) + 0.76 * cl
    g = np.nonzero(mat == GROUND)[0]
    if g.size:
        tex = scene.ground_tex
        gx, gz = Px[g], Pz[g]
        col = np.clip((gx + scene.ground_half) * tex.ppm - 0.5, 0, tex.mips[0].shape[1] - 1)
        alb = tex.sample(col, gz * tex.ppm - 0.5, footprint(g, dy[g] / norm_d[g]))
        ax = np.abs(gx)
        wall_x = scene.road_half + scene.sidewalk
        shade_g = (1 - 0.35 * np.exp(-np.abs(ax - wall_x) / 0.6) * (ax < wall_x)) * (
            amb + (1 - amb) * max(0.0, -scene.sun[1])
        )
        if rects is not None:  # contact shadows around the base of visible vehicles
            hh, ww = hits.t.shape
            occl = np.ones((hh, ww))
            Px2, Pz2, g2 = Px.reshape(hh, ww), Pz.reshape(hh, ww), (mat == GROUND).reshape(hh, ww)
            for k in np.nonzero((boxes.inst > 0) & (boxes.hi[:, 1] > -0.2))[0]:
                if rects[k] is None:
                    continue
                r0, r1, c0, c1 = rects[k]
                win = (slice(r0, min(hh, r1 + 6)), slice(max(0, c0 - 6), min(ww, c1 + 6)))
                lo, hi = boxes.lo[k], boxes.hi[k]
                x, z = Px2[win], Pz2[win]
                dxo = np.maximum(np.maximum(lo[0] - x, x - hi[0]), 0)
                dzo = np.maximum(np.maximum(lo[2] - z, z - hi[2]), 0)
                m = g2[win] & (dxo < 0.3) & (dzo < 0.3)
                if m.any():
                    occl[win][m] *= 0.35 + 0.65 * np.clip(np.hypot(dxo[m], dzo[m]) / 0.3, 0, 1)
            shade_g = shade_g * occl.ravel()[g]
        rgb[g] = alb * shade_g[:, None].astype(np.float32)
    wl = np.nonzero(mat == WALL)[0]
    if wl.size:
        w = scene.walls
        seg = ref[wl]
        plane = np.searchsorted(w.seg_start, seg, side="right") - 1
        lam = (amb + (1 - amb) * np.maximum(0.0, -w.side[plane] * scene.sun[0])).astype(np.float32)
        fp = footprint(wl, dx[wl] / norm_d[wl])
        tex_idx = np.asarray(w.textures)[seg]
        for ti in np.unique(tex_idx):
            m = np.nonzero(tex_idx == ti)[0]
            tex = scene.wall_tex[ti]
            sm = seg[m]
            col = (Pz[wl[m]] + w.offsets[sm]) * tex.ppm - 0.5
            row = np.clip(-Py[wl[m]] * tex.ppm - 0.5, 0, tex.mips[0].shape[0] - 1)
            rgb[wl[m]] = tex.sample(col, row, fp[m]) * w.tints[sm] * lam[m, None]
    bx = np.nonzero(mat == BOX)[0]
    if bx.size:
        k = ref[bx]
        lo, hi = boxes.lo[k], boxes.hi[k]
        Pb = np.stack([Px[bx], Py[bx], Pz[bx]], axis=1)
        dlo, dhi = np.abs(Pb - lo), np.abs(Pb - hi)
        axis = np.argmin(np.minimum(dlo, dhi) / np.maximum(hi - lo, 1e-6), axis=1)
        ar = np.arange(len(bx))
        sign = np.where(dhi[ar, axis] < dlo[ar, axis], 1.0, -1.0)
        local = Pb - lo
        u = np.where(axis == 0, local[:, 2], local[:, 0])
        v = np.where(axis == 1, local[:, 2], local[:, 1])
        dcomp = np.stack([dx[bx], dy[bx], dz[bx]], axis=1)[ar, axis]
        tex = scene.box_tex
        nse = tex.sample(u * tex.ppm - 0.5, v * tex.ppm - 0.5, footprint(bx, dcomp / norm_d[bx]))
        alb = boxes.albedo[k] * nse
        bm = boxes.mat[k]
        glass = bm == GLASS
        alb[glass] = (
            np.array([0.12, 0.14, 0.18], np.float32) * nse[glass]
            + 0.15 * ((axis[glass] == 1) & (sign[glass] < 0))[:, None]
        )
        band = (bm == BODY) & (axis != 1) & (local[:, 1] > (hi[:, 1] - lo[:, 1]) - 0.25)
        alb[band] *= 0.45  # bumper / wheel band near the ground
        lam = amb + (1 - amb) * np.maximum(0.0, sign * scene.sun[axis])
        rgb[bx] = alb * lam[:, None].astype(np.float32)
    return np.clip(rgb * scene.sun_colour, 0, 1)


# --------------------------------------------------------------------------------------------
# Drives


@dataclass
class Drive:
    index: int
    date: str
    folder: str
    camera_height: float
    frames: int
    jam: bool


def _date_name(index: int) -> str:
    return f"2030_01_{index + 1:02d}"


def drive_folder(drive_index: int) -> str:
    date = _date_name(drive_index % 2)
    return f"{date}/{date}_drive_{drive_index + 1:04d}_sync"


def _trajectory(rng, frames: int, lane_x: float, height: float):
    v0 = rng.uniform(0.85, 1.15)
    ph = rng.uniform(0, 2 * np.pi, 4)
    f = np.arange(frames)
    speed = v0 * (1 + 0.08 * np.sin(2 * np.pi * f / rng.uniform(15, 30) + ph[0]))
    z = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    x = lane_x + 0.25 * np.sin(2 * np.pi * f / rng.uniform(20, 40) + ph[1])
    yaw = np.deg2rad(1.5) * np.sin(2 * np.pi * f / rng.uniform(12, 30) + ph[2])
    pitch = np.deg2rad(0.7) * np.sin(2 * np.pi * f / rng.uniform(6, 14) + ph[3])
    return [
        (np.array([x[i], -height, z[i]]), _rot_y(yaw[i]) @ _rot_x(pitch[i])) for i in range(frames)
    ]


def _lidar_dirs():
    """Unit beam directions on the (beam, azimuth) grid in the velodyne frame (x fwd, y left,
    z up), as three (64, n_az) arrays, and the azimuths (radians, ascending)."""
    az = np.deg2rad(
        np.arange(-LIDAR_AZ_HALF_FOV_DEG, LIDAR_AZ_HALF_FOV_DEG + 1e-9, LIDAR_AZ_STEP_DEG)
    )
    el = np.deg2rad(LIDAR_ELEV_DEG)
    E, A = np.meshgrid(el, az, indexing="ij")
    return [np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], az


def save_npz(path: Path, level: int = 1, **arrays) -> None:
    """``np.savez_compressed`` with a faster deflate level; readable by ``np.load``."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
        for name, a in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)


def render_drive(
    root: Path,
    drive: Drive,
    calib: DateCalib,
    seed: int,
    png: bool,
    jpeg_quality: int,
    attitude_deg: float = 0.0,
) -> dict:
    """Write one drive; returns its summary (ground ratios etc). With ``attitude_deg`` the
    whole rig (cameras and lidar) is pitched by p about its X axis and rolled by r about its Z
    axis (``attitude``): the road's normal in the camera frame is ``R_x(p) R_z(r) (0, 1, 0)``,
    the convention of ``dnet_jax.ground_plane``."""
    rng = np.random.default_rng([seed, drive.index])
    h, w = calib.height, calib.width
    road_half = rng.uniform(5.5, 7.5)
    lane_x = road_half * rng.uniform(0.3, 0.4)
    poses = _trajectory(rng, drive.frames, lane_x, drive.camera_height)
    pitch, roll = attitude(seed, drive.index, attitude_deg)
    if pitch or roll:
        A = _rot_x(np.deg2rad(pitch)) @ _rot_z(np.deg2rad(roll))
        poses = [(p, R @ A.T) for p, R in poses]
    z_end = poses[-1][0][2]
    scene = make_scene(rng, -40.0, z_end + 160.0, drive.jam, lane_x, road_half)
    if scene.jam is not None:
        scene.jam["centre"] = float(rng.uniform(0.35, 0.65) * (drive.frames - 1))
        scene.jam["width"] = float(max(2.0, drive.frames * rng.uniform(0.12, 0.2)))
    K = calib.K
    cam_d = [
        ((np.arange(w) - K[0, 2]) / K[0, 0])[None, :],
        ((np.arange(h) - K[1, 2]) / K[1, 1])[:, None],
        1.0,
    ]
    lidar_d, lidar_az = _lidar_dirs()
    n_beams = len(LIDAR_ELEV_DEG)
    refl_base = np.array([0.0, 0.25, 0.4, 0.55])
    base = root / drive.folder
    ext = ".png" if png else ".jpg"
    params = [] if png else [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    for sub in (
        "image_02/data",
        "image_03/data",
        "velodyne_points/data",
        "truth/image_02",
        "truth/image_03",
        "object_masks/image_02",
    ):
        (base / sub).mkdir(parents=True, exist_ok=True)
    ratios = []
    for f, (p, R) in enumerate(poses):
        dyn = scene.dynamic_boxes(p[2], f)
        boxes = scene.boxes if dyn is None else Boxes.concat([scene.boxes, dyn])
        for cam in (2, 3):
            centre = p - R @ CAM_T[cam]
            d = [np.broadcast_to(c, (h, w)) for c in rotate(R, cam_d)]
            rects = _box_rects(boxes, R, centre, K, h, w)
            hits = cast(centre, d, scene, boxes, rects)
            rgb = shade(centre, d, hits, scene, boxes, K[0, 0], rects)
            img = np.round(rgb.reshape(h, w, 3) * 255).astype(np.uint8)
            depth = np.where(np.isfinite(hits.t), hits.t, 0.0).astype(np.float32)
            inst = np.zeros((h, w), np.int32)
            on_box = hits.mat == BOX
            inst[on_box] = boxes.inst[hits.ref[on_box]]
            ground = hits.mat == GROUND
            cv2.imwrite(
                str(base / f"image_0{cam}/data/{f:010d}{ext}"),
                cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                params,
            )
            pose = np.eye(4)
            pose[:3, :3] = R
            pose[:3, 3] = centre
            ratio = float(ground.mean())
            save_npz(
                base / f"truth/image_0{cam}/{f:010d}.npz",
                depth=depth,
                instance=inst,
                ground=ground,
                pose=pose,
                camera_height=np.float64(-centre[1]),
                K=K,
                ground_ratio=np.float64(ratio),
            )
            if cam == 2:
                ratios.append(ratio)
                cv2.imwrite(
                    str(base / f"object_masks/image_02/{f:010d}.png"), inst.astype(np.uint16)
                )
        # velodyne: rays from the scanner centre; points = range · unit direction (velodyne frame)
        A = R @ calib.R_rect @ calib.R_velo
        o = p + R @ (calib.R_rect @ calib.T_velo)
        hits = cast(
            o, rotate(A, lidar_d), scene, boxes, _lidar_rects(boxes, A, o, lidar_az, n_beams)
        )
        ok = np.isfinite(hits.t) & (hits.t < LIDAR_MAX_RANGE) & (hits.mat != SKY)
        pts = np.stack([c[ok] * hits.t[ok] for c in lidar_d], axis=1)
        refl = refl_base[hits.mat[ok]] + rng.uniform(-0.05, 0.05, int(ok.sum()))
        np.hstack([pts, refl[:, None]]).astype(np.float32).tofile(
            base / f"velodyne_points/data/{f:010d}.bin"
        )
    info = dict(
        folder=drive.folder,
        camera_height=drive.camera_height,
        camera_pitch_deg=pitch,
        camera_roll_deg=roll,
        frames=drive.frames,
        jam=drive.jam,
        instances=scene.instances,
        ground_ratio=ratios,
        road_half_width=road_half,
    )
    (base / "truth" / "drive.json").write_text(json.dumps(info, indent=1))
    return info


# --------------------------------------------------------------------------------------------
# Dataset


def _params(drives, frames, height, width, seed, camera_height, png) -> dict:
    ch = (
        [float(camera_height)] * drives
        if np.isscalar(camera_height)
        else [float(c) for c in camera_height]
    )
    if len(ch) != drives:
        raise ValueError(f"camera_height has {len(ch)} values for {drives} drives")
    if drives < 1 or frames < 3 or height < 8 or width < 8:
        raise ValueError(
            f"need drives >= 1, frames >= 3, height/width >= 8; got {drives}, {frames}, {height}x{width}"
        )
    return dict(
        version=VERSION,
        drives=int(drives),
        frames=int(frames),
        height=int(height),
        width=int(width),
        seed=int(seed),
        camera_height=ch,
        png=bool(png),
    )


def split_drives(drives: int) -> dict[str, list[int]]:
    """Drive indices of train / val / test (module docstring)."""
    if drives >= 3:
        return dict(train=list(range(drives - 2)), val=[drives - 2], test=[drives - 1])
    if drives == 2:
        return dict(train=[0], val=[0], test=[1])
    return dict(train=[0], val=[0], test=[0])


def _jam_drives(drives: int, seed: int) -> set[int]:
    rng = np.random.default_rng([seed, 999_999])
    jam = {d for d in range(drives) if rng.random() < 0.5}
    jam |= {0, drives - 1}
    return jam


def generate(
    out_dir: str | os.PathLike,
    drives: int = DEFAULTS["drives"],
    frames: int = DEFAULTS["frames"],
    height: int = DEFAULTS["height"],
    width: int = DEFAULTS["width"],
    seed: int = DEFAULTS["seed"],
    camera_height: float | Sequence[float] = DEFAULTS["camera_height"],
    png: bool = DEFAULTS["png"],
    jpeg_quality: int = 95,
    workers: int | None = None,
    attitude_deg: float = 0.0,
) -> Path:
    """Write the dataset under ``out_dir`` (see the module docstring) and return its path.

    Drives render in parallel in ``workers`` processes (default: min(drives, cpu count)); the
    result does not depend on it. The marker file is written last.
    """
    root = Path(out_dir)
    params = _params(drives, frames, height, width, seed, camera_height, png)
    if not 0.0 <= attitude_deg <= 10.0:
        raise ValueError(f"attitude_deg must be in [0, 10] degrees, got {attitude_deg}")
    if attitude_deg > 0:  # only then: a level set keeps the marker (and cache) it always had
        params["attitude_deg"] = float(attitude_deg)
    root.mkdir(parents=True, exist_ok=True)
    (root / MARKER).unlink(missing_ok=True)
    jam = _jam_drives(drives, seed)
    calibs = {}
    for d in range(min(2, drives)):
        calibs[d] = date_calib(seed, d, height, width)
        write_date_calib(root / _date_name(d), calibs[d])
    jobs = [
        Drive(d, _date_name(d % 2), drive_folder(d), params["camera_height"][d], frames, d in jam)
        for d in range(drives)
    ]
    for j in jobs:
        shutil.rmtree(root / j.folder, ignore_errors=True)
    workers = min(drives, os.cpu_count() or 1) if workers is None else max(1, int(workers))
    if workers == 1:
        infos = [
            render_drive(root, j, calibs[j.index % 2], seed, png, jpeg_quality, attitude_deg)
            for j in jobs
        ]
    else:
        with cf.ThreadPoolExecutor(workers) as pool:
            futs = [
                pool.submit(
                    render_drive,
                    root,
                    j,
                    calibs[j.index % 2],
                    seed,
                    png,
                    jpeg_quality,
                    attitude_deg,
                )
                for j in jobs
            ]
            infos = [f.result() for f in futs]
    split_dir = root / "splits" / SPLIT_NAME
    split_dir.mkdir(parents=True, exist_ok=True)
    for name, ds in split_drives(drives).items():
        lines = []
        for d in ds:
            if name == "test":
                lines += [f"{drive_folder(d)} {f} l" for f in range(frames)]
            else:
                lines += [
                    f"{drive_folder(d)} {f} {s}" for f in range(1, frames - 1) for s in ("l", "r")
                ]
        (split_dir / f"{name}_files.txt").write_text("\n".join(lines) + "\n")
    summary = dict(
        params,
        drives_info=[
            dict(
                folder=i["folder"],
                jam=i["jam"],
                camera_height=i["camera_height"],
                camera_pitch_deg=i["camera_pitch_deg"],
                camera_roll_deg=i["camera_roll_deg"],
                ground_ratio_min=min(i["ground_ratio"]),
                ground_ratio_max=max(i["ground_ratio"]),
            )
            for i in infos
        ],
    )
    (root / MARKER).write_text(json.dumps(summary, indent=1))
    return root


def read_marker(root: str | os.PathLike) -> dict | None:
    """The generation parameters recorded in ``root``, or None when absent/incomplete."""
    p = Path(root) / MARKER
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


def ensure_dataset(
    root: str | os.PathLike,
    drives: int = DEFAULTS["drives"],
    frames: int = DEFAULTS["frames"],
    height: int = DEFAULTS["height"],
    width: int = DEFAULTS["width"],
    seed: int = DEFAULTS["seed"],
    camera_height: float | Sequence[float] = DEFAULTS["camera_height"],
    png: bool = DEFAULTS["png"],
    workers: int | None = None,
) -> Path:
    """Generate the dataset under ``root`` unless a complete one with these parameters is there."""
    params = _params(drives, frames, height, width, seed, camera_height, png)
    if _matches(read_marker(root), params):
        return Path(root)
    return generate(root, drives, frames, height, width, seed, camera_height, png, workers=workers)


def _matches(marker: dict | None, params: dict) -> bool:
    return marker is not None and all(marker.get(k) == v for k, v in params.items())


def prepare(root: str | os.PathLike, default: bool, log=None) -> Path:
    """Make the set under ``root`` ready for training or evaluation.

    The default set is generated where no complete set is. At the default location
    (``default``: dnet_jax's own cache, no ``--data_path``) a set made with other parameters than
    today's :data:`DEFAULTS` is replaced; a set at a user's ``--data_path`` never is.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    marker = read_marker(root)
    if marker is None:
        log(f"generating the synthetic dataset under {root} ...")
        return generate(root, **DEFAULTS)
    if default and not _matches(marker, _params(**DEFAULTS)):
        log(
            f"the default synthetic set is now {DEFAULTS['drives']} drives (found "
            f"{marker.get('drives')}): regenerating {root} ..."
        )
        return generate(root, **DEFAULTS)
    return Path(root)


# --------------------------------------------------------------------------------------------
# Truth readers (for evaluation)


def truth_path(root: str | os.PathLike, folder: str, frame: int, side: str = "l") -> Path:
    cam = {"l": 2, "r": 3}[side]
    return Path(root) / folder / "truth" / f"image_0{cam}" / f"{int(frame):010d}.npz"


def load_truth(
    root: str | os.PathLike, folder: str, frame: int, side: str = "l"
) -> dict[str, np.ndarray]:
    """The truth of one frame (keys in the module docstring)."""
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


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m dnet_jax.data.synthetic", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--drives", type=int, default=DEFAULTS["drives"])
    ap.add_argument("--frames", type=int, default=DEFAULTS["frames"])
    ap.add_argument("--height", type=int, default=DEFAULTS["height"])
    ap.add_argument("--width", type=int, default=DEFAULTS["width"])
    ap.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    ap.add_argument(
        "--camera_height",
        type=float,
        nargs="+",
        default=[DEFAULTS["camera_height"]],
        help="one value, or one per drive",
    )
    ap.add_argument("--png", action="store_true", help="write PNG instead of JPEG")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument(
        "--attitude_deg",
        type=float,
        default=0.0,
        help="each drive's camera rig pitched and rolled by a constant drawn in ± this (degrees)",
    )
    a = ap.parse_args(argv)
    ch = a.camera_height[0] if len(a.camera_height) == 1 else a.camera_height
    try:
        root = generate(
            a.out,
            a.drives,
            a.frames,
            a.height,
            a.width,
            a.seed,
            ch,
            a.png,
            workers=a.workers,
            attitude_deg=a.attitude_deg,
        )
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote synthetic dataset to {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
