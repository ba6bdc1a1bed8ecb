"""The scale of each evaluated frame: DGC's ``f = h_R / h_M`` (batched, invalid frames filled),
one median per drive, and the statistics of a set of scales."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from dnet_jax import dgc
from dnet_jax.data.pipeline import pad_batch
from dnet_jax.evaluation.disparity import resize_disp

DGC_MIN_DEPTH, DGC_MAX_DEPTH = 1e-6, 1e4  # DGC's input depth is clipped to this range


def ratio_stats(ratios) -> dict[str, float]:
    """Monodepth2's ``Scaling ratios | med | std`` (std of ratios / med) plus mean, min, max, n."""
    r = np.asarray([x for x in ratios if np.isfinite(x)], np.float64)
    if r.size == 0:
        nan = float("nan")
        return {"median": nan, "std": nan, "mean": nan, "min": nan, "max": nan, "n": 0}
    med = float(np.median(r))
    return {
        "median": med,
        "std": float(np.std(r / med)),
        "mean": float(r.mean()),
        "min": float(r.min()),
        "max": float(r.max()),
        "n": int(r.size),
    }


def drive_medians(scales, names: Sequence[str], fallback: float) -> np.ndarray:
    """``r_d = median_{i in d} r_i`` for every frame i of drive d (the first word of its split
    line), over the finite r_i; a drive with none takes ``fallback``. (N,) -> (N,)."""
    scales = np.asarray(scales, np.float64)
    drive = np.array([(str(nm).split() or [""])[0] for nm in names])
    out = np.empty_like(scales)
    for d in set(drive):
        sel = drive == d
        vals = scales[sel][np.isfinite(scales[sel])]
        out[sel] = float(np.median(vals)) if vals.size else fallback
    return out


def fill_invalid(scale, valid) -> tuple[np.ndarray, float]:
    """Invalid frames take the median of the valid scales (1.0 if none): (scales (N,), fallback)."""
    scale = np.asarray(scale, np.float64)
    valid = np.asarray(valid, bool)
    fallback = float(np.median(scale[valid])) if valid.any() else 1.0
    return np.where(valid, scale, fallback), fallback


def dgc_batch(depth, K, m: int, cam_height: float, **kw) -> tuple[np.ndarray, ...]:
    """``dgc.dgc_scale`` of a (padded) batch (B, H, W), K (B, 3, 3); the first ``m`` frames'
    (scale, ground_ratio, valid) as numpy (m,)."""
    res = dgc.dgc_scale(depth, K, cam_height, **kw)
    return tuple(np.asarray(a)[:m] for a in (res.scale, res.ground_ratio, res.valid))


def dgc_pass(
    pred_disps,
    gt_shapes,
    scale_factor: float,
    intrinsics,
    cam_height: float,
    s_max_deg: float,
    min_ground_ratio: float,
    batch_size: int,
    method: str = "paper",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DGC on ``D = clip(scale_factor / resize(disp), 1e-6, 1e4)`` at each ground-truth size with
    that frame's K (3, 3), frames batched by shape. Returns (scale, ground_ratio, valid), (N,)."""
    n = len(pred_disps)
    scale = np.ones(n)
    ratio = np.zeros(n)
    valid = np.zeros(n, bool)
    i = 0
    while i < n:
        shape = gt_shapes[i]
        j = i
        while j < n and j - i < batch_size and gt_shapes[j] == shape:
            j += 1
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.stack(
                [scale_factor / resize_disp(pred_disps[k], *shape) for k in range(i, j)]
            )
        # zero / infinite disparities (e.g. sky in 1/gt) must not invalidate the whole frame
        depth = np.clip(
            np.nan_to_num(depth, nan=DGC_MAX_DEPTH, posinf=DGC_MAX_DEPTH),
            DGC_MIN_DEPTH,
            DGC_MAX_DEPTH,
        )
        K = np.stack([intrinsics[k] for k in range(i, j)]).astype(np.float32)
        if n > batch_size:  # one compiled batch size per shape
            depth, K = pad_batch(batch_size, depth, K)
        scale[i:j], ratio[i:j], valid[i:j] = dgc_batch(
            depth,
            K,
            j - i,
            cam_height,
            s_max_deg=s_max_deg,
            min_ground_ratio=min_ground_ratio,
            method=method,
        )
        i = j
    return scale, ratio, valid
