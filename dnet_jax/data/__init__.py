"""The data side of dnet_jax (numpy and cv2 only; never imports JAX).

* :mod:`~dnet_jax.data.kitti` -- KITTI raw / odometry datasets, calibration, velodyne depth maps;
* :mod:`~dnet_jax.data.pipeline` -- Monodepth2's augmentation and the threaded :class:`Loader`;
* :mod:`~dnet_jax.data.splits` -- split files (read, or fetch with sha256 pins);
* :mod:`~dnet_jax.data.synthetic` -- procedural KITTI-format driving data with exact truth;
* :mod:`~dnet_jax.data.export_gt` -- ``gt_depths.npz`` for a test split.

Names below are imported lazily, so ``python -m dnet_jax.data.<module>`` runs cleanly.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "KITTIRAWDataset": "kitti",
    "KITTIOdomDataset": "kitti",
    "CorruptImageError": "kitti",
    "MissingFrameError": "kitti",
    "FileReport": "kitti",
    "generate_depth_map": "kitti",
    "read_calib_file": "kitti",
    "Loader": "pipeline",
    "BadSampleError": "pipeline",
    "MONODEPTH2_K": "pipeline",
    "read_split": "splits",
    "generate": "synthetic",
    "ensure_dataset": "synthetic",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'dnet_jax.data' has no attribute {name!r}")
