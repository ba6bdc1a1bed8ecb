"""Procedural driving sequences written in the KITTI raw layout, with exact truth.

Numpy and cv2 only. The files, truth keys, calibration and splits: ``docs/synthetic.md``.

* :mod:`~dnet_jax.data.synthetic_kitti.textures` -- spectral-noise textures, mip-mapped;
* :mod:`~dnet_jax.data.synthetic_kitti.scene` -- one drive's road, walls, vehicles, poles and sky;
* :mod:`~dnet_jax.data.synthetic_kitti.render` -- ray casting and shading;
* :mod:`~dnet_jax.data.synthetic_kitti.rig` -- camera rig, KITTI calibration files, lidar beams;
* :mod:`~dnet_jax.data.synthetic_kitti.drive` -- one drive's images, scans, truth and masks on disk;
* :mod:`~dnet_jax.data.synthetic_kitti.dataset` -- :func:`generate`, :func:`ensure_dataset`, splits;
* :mod:`~dnet_jax.data.synthetic_kitti.truth` -- :func:`load_truth`, :func:`load_object_mask`,
  :func:`load_moving_mask`.
"""

from dnet_jax.data.synthetic_kitti.dataset import (
    DEFAULTS,
    JAM_SPLIT_NAME,
    MARKER,
    SPLIT_NAME,
    VERSION,
    ensure_dataset,
    generate,
    jam_drives,
    prepare,
    read_marker,
    split_drives,
)
from dnet_jax.data.synthetic_kitti.drive import drive_folder, render_drive, save_npz
from dnet_jax.data.synthetic_kitti.rig import (
    BASELINE,
    CAM_T,
    DateCalib,
    attitude,
    date_calib,
    intrinsics,
)
from dnet_jax.data.synthetic_kitti.truth import (
    MOVING_KINDS,
    load_drive_info,
    load_moving_mask,
    load_object_mask,
    load_truth,
    moving_instance_ids,
    object_mask_path,
    truth_path,
)

__all__ = [
    "BASELINE",
    "CAM_T",
    "DEFAULTS",
    "JAM_SPLIT_NAME",
    "MARKER",
    "MOVING_KINDS",
    "SPLIT_NAME",
    "VERSION",
    "DateCalib",
    "attitude",
    "date_calib",
    "drive_folder",
    "ensure_dataset",
    "generate",
    "intrinsics",
    "jam_drives",
    "load_drive_info",
    "load_moving_mask",
    "load_object_mask",
    "load_truth",
    "moving_instance_ids",
    "object_mask_path",
    "prepare",
    "read_marker",
    "render_drive",
    "save_npz",
    "split_drives",
    "truth_path",
]
