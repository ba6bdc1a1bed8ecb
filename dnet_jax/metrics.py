"""The seven depth metrics of the Eigen protocol, the Garg/Eigen crop and median scaling.

For ground truth ``D*`` and prediction ``D`` over the ``n`` valid pixels of one frame:

  abs_rel  = mean(|D* − D| / D*)          sq_rel   = mean((D* − D)² / D*)
  rmse     = sqrt(mean((D* − D)²))        rmse_log = sqrt(mean((log D* − log D)²))
  a_k      = mean(max(D*/D, D/D*) < 1.25^k),   k = 1, 2, 3

averaged over frames; gt scaling ``r = median(D*) / median(D)``, the scaled ``D`` clipped to
``[MIN_DEPTH, MAX_DEPTH]``; crop ``GARG_CROP_FRACTIONS`` of (H, H, W, W). Numpy on the host.
Protocol: docs/evaluation.md.
"""

from __future__ import annotations

import numpy as np

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0
# (top, bottom) as fractions of H, (left, right) as fractions of W (Garg et al. 2016 crop).
GARG_CROP_FRACTIONS = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


def compute_errors(gt, pred) -> np.ndarray:
    """The seven metrics for one frame.

    Args:
      gt, pred: 1-D (or any equal-shape) arrays of positive depths of the valid pixels.
    Returns:
      float64 array (7,) in the order of ``METRIC_NAMES``.
    Raises:
      ValueError: when the shapes differ or there are no pixels.
    """
    gt = np.asarray(gt, np.float64).ravel()
    pred = np.asarray(pred, np.float64).ravel()
    if gt.shape != pred.shape:
        raise ValueError(
            f"gt and pred must have the same number of pixels, got {gt.size} and {pred.size}"
        )
    if gt.size == 0:
        raise ValueError("compute_errors needs at least one valid pixel, got 0")
    ratio = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    log_diff = np.log(gt) - np.log(pred)
    return np.array(
        [
            np.mean(np.abs(diff) / gt),
            np.mean(diff**2 / gt),
            np.sqrt(np.mean(diff**2)),
            np.sqrt(np.mean(log_diff**2)),
            np.mean(ratio < 1.25),
            np.mean(ratio < 1.25**2),
            np.mean(ratio < 1.25**3),
        ]
    )


def garg_crop(height: int, width: int) -> tuple[int, int, int, int]:
    """Integer crop ``(top, bottom, left, right)``: rows ``top:bottom``, columns ``left:right``.

    The fractions of ``GARG_CROP_FRACTIONS`` times (H, H, W, W), truncated toward zero as the
    reference's ``astype(np.int32)``. At 375×1242 this is rows 153:371, columns 44:1197.
    """
    f = GARG_CROP_FRACTIONS
    top, bottom, left, right = (
        int(v)
        for v in np.array([f[0] * height, f[1] * height, f[2] * width, f[3] * width]).astype(
            np.int32
        )
    )
    return top, bottom, left, right


def crop_mask(height: int, width: int) -> np.ndarray:
    """Boolean (H, W) mask, True inside the Garg crop."""
    top, bottom, left, right = garg_crop(height, width)
    mask = np.zeros((height, width), bool)
    mask[top:bottom, left:right] = True
    return mask


def valid_mask(
    gt_depth, use_crop: bool, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH
) -> np.ndarray:
    """Pixels that count for one (H, W) ground-truth map.

    ``use_crop=True`` (eigen protocol): ``min_depth < D* < max_depth`` and inside the Garg crop.
    ``use_crop=False`` (the other KITTI splits, as the reference): ``D* > 0``.
    """
    gt_depth = np.asarray(gt_depth)
    if gt_depth.ndim != 2:
        raise ValueError(f"ground-truth depth must be (H, W), got shape {gt_depth.shape}")
    if not use_crop:
        return gt_depth > 0
    mask = (gt_depth > min_depth) & (gt_depth < max_depth)
    return mask & crop_mask(*gt_depth.shape)


def median_scale(gt, pred) -> float:
    """Per-frame median ratio ``r = median(D*) / median(D)`` over the valid pixels (1-D arrays)."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.size == 0 or pred.size == 0:
        return float("nan")
    return float(np.median(gt) / np.median(pred))


def clip_depth(pred, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """Clip the (already scaled) prediction to ``[min_depth, max_depth]``."""
    return np.clip(np.asarray(pred), min_depth, max_depth)


def metrics_dict(values) -> dict[str, float]:
    """``{name: value}`` for a (7,) metric vector."""
    values = np.asarray(values, np.float64)
    if values.shape != (len(METRIC_NAMES),):
        raise ValueError(f"expected {len(METRIC_NAMES)} metric values, got shape {values.shape}")
    return {k: float(v) for k, v in zip(METRIC_NAMES, values)}


def format_table(mean_errors) -> str:
    """The two lines the reference prints: a ``abs_rel | sq_rel | ...`` header and ``&``-values."""
    header = "  " + ("{:>8} | " * 7).format(*METRIC_NAMES)
    values = ("&{: 8.3f}  " * 7).format(*np.asarray(mean_errors, np.float64).tolist()) + "\\\\"
    return header + "\n" + values
