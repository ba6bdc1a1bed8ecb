"""Dynamic-object masks: the pixels a training run leaves out of the photometric loss.

A static-world photometric loss explains a vehicle that drives with the camera as a far (or, when
it closes in, a near) static surface, and learns that wrong depth (SGDepth, Klingner et al. 2020,
masks such pixels with a segmenter's dynamic classes). With ``--dynamic_mask_dir DIR`` the target
frame of every training sample brings a mask, and L_p,s becomes the mean over its static pixels
(``losses.total_loss``'s ``static``).

Layout: ``DIR/<folder>/image_0{2,3}/%010d.png``, the KITTI raw drive folder of the split line and
its camera (l = 02, r = 03), one 8- or 16-bit single-channel PNG per frame at the image's size;
nonzero marks a dynamic pixel (a segmenter's vehicle instances can be written as they are). For
the synthetic set, ``python -m experiments.dynamic_masks`` writes the exact masks of its moving
vehicles (``synthetic_kitti.load_moving_mask``).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from dnet_jax.data.images import MissingFrameError
from dnet_jax.data.pipeline import scale_shape


def mask_path(mask_dir: str | os.PathLike, folder: str, frame: int, cam: int) -> Path:
    """``mask_dir/<folder>/image_0{cam}/%010d.png``, ``cam`` 2 (left) or 3 (right)."""
    return Path(mask_dir) / folder / f"image_0{cam}" / f"{int(frame):010d}.png"


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """(h, w) bool: True where the PNG at ``path`` is nonzero (a dynamic pixel).

    Raises:
      MissingFrameError: the file is absent, does not decode, or is not single-channel.
    """
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise MissingFrameError(
            f"dynamic mask {path} does not exist or does not decode (check --dynamic_mask_dir)",
            str(path),
        )
    if m.ndim != 2:
        raise MissingFrameError(
            f"dynamic mask {path} has shape {m.shape}; it must be a single-channel PNG "
            f"(check --dynamic_mask_dir)",
            str(path),
        )
    return m != 0


def static_pyramid(
    dynamic: np.ndarray, height: int, width: int, num_scales: int, flip: bool = False
) -> list[np.ndarray]:
    """The static weight of every pixel of every scale: the share of it no dynamic pixel covers.

        m_s(u, v) = area-mean over the pixel's footprint of [dynamic == 0]      ∈ [0, 1]

    Args:
      dynamic: (h, w) bool mask at its native size.
      height, width, num_scales: the scale-0 size (H, W) and the number of scales.
      flip: mirror the columns, as the sample's images.
    Returns:
      ``num_scales`` float32 arrays, scale s of shape (H/2^s, W/2^s, 1).
    """
    static = (~np.asarray(dynamic, bool)).astype(np.float32)
    out = []
    for s in range(num_scales):
        h, w = scale_shape(height, width, s)
        same = static.shape == (h, w)
        m = static if same else cv2.resize(static, (w, h), interpolation=cv2.INTER_AREA)
        out.append(np.ascontiguousarray(m[:, ::-1] if flip else m)[..., None])
    return out
