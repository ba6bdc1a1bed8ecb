"""One drive rendered and written: images, velodyne scans, exact truth and object masks."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dnet_jax.data.synthetic_kitti.render import box_rects, cast, lidar_rects, rotate, shade
from dnet_jax.data.synthetic_kitti.rig import (
    CAM_T,
    LIDAR_ELEV_DEG,
    LIDAR_MAX_RANGE,
    DateCalib,
    attitude,
    grade,
    lidar_dirs,
    rot_x,
    rot_z,
    trajectory,
)
from dnet_jax.data.synthetic_kitti.scene import (
    BOX,
    GROUND,
    SKY,
    Boxes,
    jam_timing,
    make_scene,
)


@dataclass
class Drive:
    """What one drive renders: index, date folder, drive folder, camera height, frames, jam,
    and the probability of a parked truck or van in a kerb gap (``scene.parked_trucks``)."""

    index: int
    date: str
    folder: str
    camera_height: float
    frames: int
    jam: bool
    truck_share: float = 0.0


# The random stream of the parked trucks and vans, ``default_rng([seed, index, TRUCK_STREAM])``:
# apart from the main stream, so that a drive without them is drawn as it always was.
TRUCK_STREAM = 1


def date_name(index: int) -> str:
    """The date folder ``2030_01_0k`` (k = index + 1)."""
    return f"2030_01_{index + 1:02d}"


def drive_folder(drive_index: int) -> str:
    """``<date>/<date>_drive_%04d_sync`` of drive ``drive_index`` (dates alternate)."""
    date = date_name(drive_index % 2)
    return f"{date}/{date}_drive_{drive_index + 1:04d}_sync"


def save_npz(path: Path, level: int = 1, **arrays) -> None:
    """``np.savez_compressed`` with a faster deflate level; readable by ``np.load``."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
        for name, a in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)


def drive_layout(drive: Drive, seed: int, attitude_deg: float = 0.0, grade_pct: float = 0.0):
    """Everything drive ``drive`` draws before rendering, in its fixed order from
    ``default_rng([seed, drive.index])``: returns ``(rng, road_half, poses, (pitch, roll),
    scene, (z_b, g))`` with ``poses`` the rig's per-frame (centre (3,), R (3, 3)) and ``rng``
    left where the renderer goes on drawing (the scans' reflectance noise)."""
    rng = np.random.default_rng([seed, drive.index])
    road_half = rng.uniform(5.5, 7.5)
    lane_x = road_half * rng.uniform(0.3, 0.4)
    poses = trajectory(rng, drive.frames, lane_x, drive.camera_height)
    pitch, roll = attitude(seed, drive.index, attitude_deg)
    if pitch or roll:
        A = rot_x(np.deg2rad(pitch)) @ rot_z(np.deg2rad(roll))
        poses = [(p, R @ A.T) for p, R in poses]
    z_end = poses[-1][0][2]
    scene = make_scene(
        rng,
        -40.0,
        z_end + 160.0,
        drive.jam,
        lane_x,
        road_half,
        drive.truck_share,
        np.random.default_rng([seed, drive.index, TRUCK_STREAM]),
    )
    z_b, g = grade(seed, drive.index, grade_pct, z_end)
    if g:
        scene.grade = (z_b, g)
        scene.boxes = scene.on_ground(scene.boxes)
    if scene.jam is not None:
        jam_timing(rng, scene.jam, drive.frames)
    return rng, road_half, poses, (pitch, roll), scene, (z_b, g)


def render_drive(
    root: Path,
    drive: Drive,
    calib: DateCalib,
    seed: int,
    png: bool,
    jpeg_quality: int,
    attitude_deg: float = 0.0,
    grade_pct: float = 0.0,
) -> dict:
    """Write one drive; returns its summary (ground ratios etc). With ``attitude_deg`` the
    whole rig (cameras and lidar) is pitched by p about its X axis and rolled by r about its Z
    axis (``attitude``): the road's normal in the camera frame is ``R_x(p) R_z(r) (0, 1, 0)``,
    the convention of ``dnet_jax.dgc.ground_plane``. With ``grade_pct`` the road ahead of the
    drive breaks into a grade (``rig.grade``); the rig stays on the level piece."""
    rng, road_half, poses, (pitch, roll), scene, (z_b, g) = drive_layout(
        drive, seed, attitude_deg, grade_pct
    )
    h, w = calib.height, calib.width
    K = calib.K
    cam_d = [
        ((np.arange(w) - K[0, 2]) / K[0, 0])[None, :],
        ((np.arange(h) - K[1, 2]) / K[1, 1])[:, None],
        1.0,
    ]
    lidar_d, lidar_az = lidar_dirs()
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
            rects = box_rects(boxes, R, centre, K, h, w)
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
            o, rotate(A, lidar_d), scene, boxes, lidar_rects(boxes, A, o, lidar_az, n_beams)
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
        parked_truck_share=drive.truck_share,
        instances=scene.instances,
        ground_ratio=ratios,
        road_half_width=road_half,
    )
    if g:
        info.update(road_grade_pct=100.0 * g, grade_break_z=z_b)
    (base / "truth" / "drive.json").write_text(json.dumps(info, indent=1))
    return info
