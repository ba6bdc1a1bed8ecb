"""The camera model's one home: Monodepth2's normalised KITTI intrinsics and K in pixels.

Monodepth2 (and DNet) use one K for every KITTI frame, normalised by the image size::

    K_norm = [[f_x/W, 0, c_x/W], [0, f_y/H, c_y/H], [0, 0, 1]]
           = [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]

so that at a size (H, W) ``K = diag(W, H, 1) · K_norm`` (row 0 × W, row 1 × H). Numpy only.
"""

from __future__ import annotations

import numpy as np

# KITTI's camera height above the road, h_R in metres (DNet's DGC; the synthetic rig's too).
KITTI_CAMERA_HEIGHT = 1.65

# (3, 3) f_x/W, f_y/H, c_x/W, c_y/H averaged over KITTI by Monodepth2.
MONODEPTH2_K_NORMALISED = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]])


def intrinsics(
    height: float,
    width: float,
    K_norm: np.ndarray = MONODEPTH2_K_NORMALISED,
    *,
    homogeneous: bool = False,
    dtype=np.float32,
) -> np.ndarray:
    """``K = diag(W, H, 1) · K_norm`` in pixels of (height, width).

    Args:
      height, width: image size (H, W) in pixels.
      K_norm: (3, 3) normalised intrinsics (default Monodepth2's).
      homogeneous: return the (4, 4) form ``[[K, 0], [0, 1]]`` the training batches carry.
    Returns:
      (3, 3) or (4, 4) array of ``dtype``.
    """
    K = np.asarray(K_norm, np.float64)[:3, :3] * np.array([[width], [height], [1.0]])
    if homogeneous:
        K4 = np.eye(4)
        K4[:3, :3] = K
        K = K4
    return K.astype(dtype)


def normalised_intrinsics(K3: np.ndarray, height: float, width: float) -> np.ndarray:
    """The inverse of :func:`intrinsics`: pixel K (3, 3) of an image of (height, width) →
    ``K_norm`` as the (4, 4) homogeneous float32 form, row 0 / W and row 1 / H."""
    K = np.eye(4)
    K[0, :3] = K3[0] / width
    K[1, :3] = K3[1] / height
    return K.astype(np.float32)
