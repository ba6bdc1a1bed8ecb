"""Trajectory error of predicted poses (Monodepth2's snippet ATE), numpy float64.

Local poses ``L_i`` (camera i -> camera i+1, (N, 4, 4)); a snippet of ``track_length`` frames
chains ``track_length − 1`` of them into positions; its ATE aligns the first points and a
least-squares scale (none for the metric ATE). The protocol: ``docs/evaluation.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dnet_jax.evaluation.config import TRACK_LENGTH, EvalError


def load_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI odometry ``poses/XX.txt`` (one 3×4 row-major matrix a line) -> (N, 4, 4) float64."""
    path = Path(path)
    if not path.is_file():
        raise EvalError(
            f"ground-truth poses {path} do not exist (KITTI odometry data_odometry_poses)"
        )
    try:
        raw = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise EvalError(f"ground-truth poses {path} are unreadable ({exc})") from None
    if raw.shape[1] != 12:
        raise EvalError(
            f"ground-truth poses {path}: expected 12 numbers a line, got {raw.shape[1]}"
        )
    out = np.tile(np.eye(4), (raw.shape[0], 1, 1))
    out[:, :3, :] = raw.reshape(-1, 3, 4)
    return out


def local_poses(global_poses: np.ndarray) -> np.ndarray:
    """Camera-to-world ``G`` (N, 4, 4) -> ``L_i = (G_i⁻¹ G_{i+1})⁻¹ = G_{i+1}⁻¹ G_i``,
    (N−1, 4, 4)."""
    G = np.asarray(global_poses, np.float64)
    return np.linalg.inv(np.linalg.inv(G[:-1]) @ G[1:])


def snippet_xyz(local: np.ndarray) -> np.ndarray:
    """Positions of one snippet: translations of ``C_0 = I, C_{k+1} = C_k L_k``;
    (n, 4, 4) -> (n+1, 3)."""
    C = np.eye(4)
    xyz = [C[:3, 3].copy()]
    for L in np.asarray(local, np.float64):
        C = C @ L
        xyz.append(C[:3, 3].copy())
    return np.stack(xyz)


def alignment_scale(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Least-squares ``s = Σ p·(p̂ + o) / Σ ‖p̂ + o‖²`` after aligning the first points,
    ``o = p_0 − p̂_0``; (n, 3) positions."""
    gt = np.asarray(gt_xyz, np.float64)
    pred = np.asarray(pred_xyz, np.float64) + (gt[0] - np.asarray(pred_xyz, np.float64)[0])
    den = float(np.sum(pred**2))
    return float(np.sum(gt * pred) / den) if den > 0 else 1.0


def compute_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray, align_scale: bool = True) -> float:
    """Snippet ATE ``‖s·(p̂ + o) − p‖_F / n`` with ``o = p_0 − p̂_0`` and s of
    :func:`alignment_scale` (``align_scale=False``: s = 1); the root of the summed squares over n,
    not an RMS, as the reference.

    Args:
      gt_xyz, pred_xyz: (n, 3) positions.
    """
    gt = np.asarray(gt_xyz, np.float64)
    pred = np.asarray(pred_xyz, np.float64)
    if gt.shape != pred.shape or gt.ndim != 2 or gt.shape[1] != 3:
        raise ValueError(f"compute_ate needs two (n, 3) arrays, got {gt.shape} and {pred.shape}")
    pred = pred + (gt[0] - pred[0])
    s = alignment_scale(gt, pred) if align_scale else 1.0
    return float(np.sqrt(np.sum((s * pred - gt) ** 2)) / gt.shape[0])


def snippet_positions(pred_local: np.ndarray, gt_local: np.ndarray, track_length: int):
    """(gt (n', 3), pred (n', 3)) positions of every snippet ``i = 0 .. n−1`` of one run of
    consecutive local poses (n, 4, 4): poses ``i .. i + track_length − 2``."""
    pred_local = np.asarray(pred_local, np.float64)
    gt_local = np.asarray(gt_local, np.float64)
    if pred_local.shape != gt_local.shape:
        raise ValueError(
            f"{len(pred_local)} predicted and {len(gt_local)} ground-truth local poses"
        )
    for i in range(len(gt_local)):
        k = slice(i, i + track_length - 1)
        yield snippet_xyz(gt_local[k]), snippet_xyz(pred_local[k])


def snippet_ates(
    pred_local: np.ndarray,
    gt_local: np.ndarray,
    track_length: int = TRACK_LENGTH,
    align_scale: bool = True,
) -> np.ndarray:
    """ATE of every snippet ``i = 0 .. n−1`` of one run of consecutive local poses (n, 4, 4)."""
    return np.array(
        [
            compute_ate(gt, pred, align_scale)
            for gt, pred in snippet_positions(pred_local, gt_local, track_length)
        ]
    )


def scale_translations(poses: np.ndarray, scales) -> np.ndarray:
    """``[R | t] -> [R | f·t]`` per pose; poses (N, 4, 4), scales scalar or (N,)."""
    out = np.array(poses, np.float64, copy=True)
    out[:, :3, 3] *= np.broadcast_to(np.asarray(scales, np.float64), (len(out),))[:, None]
    return out


def _mean_std(x) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "n": int(x.size)}


def evaluate_trajectory(
    pred_local: np.ndarray,
    gt_local: np.ndarray,
    runs: Sequence[slice] | None = None,
    metric_scales=None,
    track_length: int = TRACK_LENGTH,
) -> dict[str, Any]:
    """Aligned ATE (and metric ATE with ``metric_scales``) over the snippets of every run.

    Args:
      pred_local, gt_local: (N, 4, 4) local poses, entry i for the frame pair (i, i+1).
      runs: slices of consecutive poses (snippets stay inside one); default: one run.
      metric_scales: optional (N,) factors making the predicted translations metric (DGC).
    Returns:
      ``{"ate_aligned": {mean, std, n}, "ate_metric": {…} | None, "alignment_scale_median"}``.
    """
    pred_local = np.asarray(pred_local, np.float64)
    gt_local = np.asarray(gt_local, np.float64)
    runs = list(runs) if runs is not None else [slice(0, len(gt_local))]
    metric = None if metric_scales is None else scale_translations(pred_local, metric_scales)
    aligned, unaligned, scales = [], [], []
    for r in runs:
        p, g = pred_local[r], gt_local[r]
        aligned.append(snippet_ates(p, g, track_length, True))
        scales += [alignment_scale(*xyz) for xyz in snippet_positions(p, g, track_length)]
        if metric is not None:
            unaligned.append(snippet_ates(metric[r], g, track_length, False))
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    return {
        "ate_aligned": _mean_std(cat(aligned)),
        "ate_metric": _mean_std(cat(unaligned)) if metric is not None else None,
        "alignment_scale_median": float(np.median(scales)) if scales else float("nan"),
    }


def consecutive_runs(lines: Sequence[tuple[str, int]]) -> list[slice]:
    """Slices of ``lines`` ((folder, frame) pairs) where the folder stays and the frame steps
    by 1."""
    runs, start = [], 0
    for i in range(1, len(lines) + 1):
        if i == len(lines) or lines[i][0] != lines[i - 1][0] or lines[i][1] != lines[i - 1][1] + 1:
            runs.append(slice(start, i))
            start = i
    return runs
