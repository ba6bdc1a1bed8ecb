"""Predicted disparities as arrays: read from ``--ext_disp_to_eval``, resized to a ground-truth
size, flip post-processed."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dnet_jax.evaluation.config import EvalError


def resize_disp(disp: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) disparity -> (height, width) by ``cv2.resize`` (bilinear), as the reference."""
    disp = np.asarray(disp, np.float32)
    if disp.shape == (height, width):
        return disp
    return cv2.resize(disp, (width, height))


def batch_post_process_disparity(l_disp: np.ndarray, r_disp: np.ndarray) -> np.ndarray:
    """Monodepth's flip post-processing of (N, H, W) disparities.

    ``r_disp`` is the prediction on the flipped image, flipped back. With ``x`` in [0, 1] across the
    width, ``m_l(x) = 1 − clip(20 (x − 0.05), 0, 1)`` and ``m_r(x) = m_l(1 − x)``:
    ``d = m_r·d_l + m_l·d_r + (1 − m_l − m_r)·(d_l + d_r)/2`` — the 5 % border columns take the
    view that sees them, the rest the mean.
    """
    l_disp = np.asarray(l_disp)
    r_disp = np.asarray(r_disp)
    if l_disp.shape != r_disp.shape or l_disp.ndim != 3:
        raise ValueError(
            f"post-processing needs two (N, H, W) disparities, got {l_disp.shape} and "
            f"{r_disp.shape}"
        )
    w = l_disp.shape[2]
    x = np.linspace(0.0, 1.0, w)
    m_l = 1.0 - np.clip(20.0 * (x - 0.05), 0.0, 1.0)
    m_r = m_l[::-1]
    mean = 0.5 * (l_disp + r_disp)
    return (m_r * l_disp + m_l * r_disp + (1.0 - m_l - m_r) * mean).astype(l_disp.dtype)


def load_ext_disps(path: Path) -> np.ndarray:
    """``--ext_disp_to_eval``: a .npy of (N, H, W) (or (N, H, W, 1)) finite disparities >= 0."""
    if not path.is_file():
        raise EvalError(f"--ext_disp_to_eval {path} does not exist")
    try:
        disps = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001
        raise EvalError(f"--ext_disp_to_eval {path} is not a readable .npy array ({exc})") from None
    if disps.ndim == 4 and disps.shape[-1] == 1:
        disps = disps[..., 0]
    if disps.ndim != 3 or not np.issubdtype(disps.dtype, np.number):
        raise EvalError(
            f"--ext_disp_to_eval {path} must hold (N, H, W) disparities, got {disps.dtype} "
            f"{disps.shape}"
        )
    bad = ~np.isfinite(disps) | (disps < 0)
    if bad.any():
        i = int(np.argmax(bad.any(axis=(1, 2))))
        raise EvalError(
            f"--ext_disp_to_eval {path}: frame {i} has {int(bad[i].sum())} NaN, inf or negative "
            f"disparities ({int(bad.sum())} in all); disparities must be finite and >= 0"
        )
    return disps.astype(np.float32)


def check_disparities(pred_disps, frame_names=None) -> None:
    """Every frame (h, w), finite, >= 0 and somewhere > 0: a bad prediction must not turn into a
    silent NaN table."""
    for i, d in enumerate(pred_disps):
        d = np.asarray(d)
        if d.ndim != 2:
            raise EvalError(
                f"predicted disparities must be (N, h, w), got frames of shape {np.shape(d)}"
            )
        bad = int(np.sum(~np.isfinite(d) | (d < 0)))
        if bad or not np.any(d > 0):
            what = f"{bad} NaN, inf or negative values" if bad else "no positive value"
            name = f" ({frame_names[i]})" if frame_names is not None else ""
            raise EvalError(
                f"predicted disparity of frame {i}{name} has {what}: disparities must be "
                f"finite and >= 0"
            )
