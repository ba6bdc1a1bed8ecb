"""The data side of dnet_jax (numpy and cv2 only; never imports JAX).

* :mod:`~dnet_jax.data.kitti` -- KITTI raw / odometry datasets;
* :mod:`~dnet_jax.data.calibration`, :mod:`~dnet_jax.data.velodyne`,
  :mod:`~dnet_jax.data.images` -- calibration files, velodyne depth maps, image files;
* :mod:`~dnet_jax.data.pipeline` -- Monodepth2's augmentation and the threaded :class:`Loader`;
* :mod:`~dnet_jax.data.split_files` -- split files (read, or fetch with sha256 pins);
* :mod:`~dnet_jax.data.synthetic_kitti` -- procedural KITTI-format driving data with exact truth;
* :mod:`~dnet_jax.data.gt_depths` -- ``gt_depths.npz`` for a test split.

Names below are imported lazily: importing one module does not load the others (cv2, PIL).
"""

from __future__ import annotations

from dnet_jax.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(
    __name__,
    {
        "kitti": ("KITTIRAWDataset", "KITTIOdomDataset", "FileReport"),
        "images": ("CorruptImageError", "MissingFrameError"),
        "velodyne": ("generate_depth_map",),
        "calibration": ("read_calib_file",),
        "pipeline": ("Loader", "BadSampleError", "MONODEPTH2_K"),
        "splits": ("read_split",),
        "synthetic": ("generate", "ensure_dataset"),
    },
)
