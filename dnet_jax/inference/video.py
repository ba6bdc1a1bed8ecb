"""Metric depth over a sequence: batched network, DGC per frame, the scale over time, outputs.

For frames t = 0, 1, … :func:`predict_sequence` runs the depth network on batches of
``batch_size`` frames (the last padded: one compiled size), DGC per frame (``dgc.dgc_scale``)
for f_t, smooths it over time (``temporal="median"``: :mod:`dnet_jax.dgc.scale_filter`;
``"none"``: f_t itself), or with ``learned_scale`` uses that one scale, and writes per frame
``<name>_disp.png`` and ``D_abs = f_t · D_rel`` at the input's size as ``<name>_depth.npy``
(metres), or ``<name>_depth_rel.npy`` for a frame with no scale; ``scales.csv`` has one row per
frame (:data:`CSV_FIELDS`), and ``video_path`` a side-by-side video. Outputs: docs/inference.md.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Callable, Iterable, Optional

import cv2
import matplotlib
import numpy as np

from dnet_jax import dgc
from dnet_jax.dgc import scale_filter
from dnet_jax.data.pipeline import pad_batch, resize_pyramid
from dnet_jax.training.run_log import colormap_disparity
from dnet_jax.camera import KITTI_CAMERA_HEIGHT

CSV_FIELDS = (
    "frame",
    "raw_scale",
    "smoothed_scale",
    "valid",
    "carried",
    "ground_ratio",
    "pitch_deg",
    "roll_deg",
    "units",
)
TEMPORAL = ("median", "none")
VIS_MAX_DEPTH_M = 80.0  # the colour map's far end (KITTI's evaluation cap)
BAR_WIDTH = 64


class SequenceError(RuntimeError):
    """A one-line, user-facing error (bad output path, unwritable video)."""


def depth_colours(depth: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W) depth → (H, W, 3) uint8 RGB: magma of ``1 − clip(D / vmax, 0, 1)`` (near bright)."""
    x = 1.0 - np.clip(np.nan_to_num(depth, nan=vmax) / vmax, 0.0, 1.0)
    return (matplotlib.colormaps["magma"](x)[..., :3] * 255).astype(np.uint8)


def colour_bar(height: int, vmax: float, label: str) -> np.ndarray:
    """(height, BAR_WIDTH, 3) uint8: the colour scale of :func:`depth_colours`, 0 at the top, with
    ticks at quarters of ``vmax`` and ``label`` ("m" or "relative")."""
    col = np.linspace(0.0, vmax, height)[:, None]
    bar = np.zeros((height, BAR_WIDTH, 3), np.uint8)
    bar[:, :16] = depth_colours(np.repeat(col, 16, 1), vmax)
    scale = max(0.3, height / 600.0)
    for q in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(round(q * (height - 1)))
        bar[y, 16:22] = 255
        text = f"{q * vmax:.0f}"
        ty = min(max(y + 4, 10), height - 2)
        cv2.putText(bar, text, (24, ty), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1)
    cv2.putText(bar, label, (18, height // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1)
    return bar


def side_by_side(rgb: np.ndarray, depth: np.ndarray, metric: bool) -> np.ndarray:
    """``[input | colour-mapped depth | colour bar]``, (H, 2W + BAR_WIDTH, 3) uint8 RGB. Relative
    depth is shown against its own 95th percentile (its units are arbitrary)."""
    vmax = VIS_MAX_DEPTH_M if metric else float(np.percentile(depth, 95)) or 1.0
    panel = depth_colours(depth, vmax)
    bar = colour_bar(rgb.shape[0], vmax, "m" if metric else "relative")
    return np.concatenate([rgb, panel, bar], axis=1)


class VideoOut:
    """An mp4 written frame by frame (opened at the first frame, when its size is known)."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps, self.writer, self.frames = Path(path), fps, None, 0

    def write(self, rgb: np.ndarray) -> None:
        if self.writer is None:
            h, w = rgb.shape[:2]
            self.writer = cv2.VideoWriter(
                str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h)
            )
            if not self.writer.isOpened():
                raise SequenceError(f"cannot write the video {self.path}")
        self.writer.write(np.ascontiguousarray(rgb[..., ::-1]))
        self.frames += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def _batches(frames: Iterable, size: int):
    batch = []
    for item in frames:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def predict_sequence(
    frames: Iterable[tuple[str, np.ndarray]],
    depth_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    K_of: Callable[[int, int], np.ndarray],
    out_dir: Path,
    *,
    height: int,
    width: int,
    batch_size: int = 8,
    resize_filter: str = "lanczos",
    cam_height: float = KITTI_CAMERA_HEIGHT,
    dgc_method: str = "paper",
    s_max_deg: float = 5.0,
    min_ground_ratio: float = dgc.DEFAULT_MIN_GROUND_RATIO,
    temporal: str = "median",
    window: int = 9,
    video_path: Optional[Path] = None,
    fps: float = 10.0,
    learned_scale: Optional[float] = None,
    on_frame: Callable[[dict], None] = lambda row: None,
) -> list[dict]:
    """The pipeline of the module docstring; returns the CSV rows (also written to
    ``out_dir/scales.csv``).

    Args:
      frames: ``(name, rgb uint8 (H0, W0, 3))`` in time order.
      depth_fn: float images (B, height, width, 3) in [0, 1] → ``(disp, depth)`` (B, height,
        width, 1) relative (``Predictor.__call__`` without K).
      K_of: ``(H0, W0) → K (3, 3)`` in pixels of the input frame.
      learned_scale: the model's learned metric scale s: every frame is then written as s · D
        (``smoothed_scale`` = s, never carried; DGC's own f_t is still in ``raw_scale``).
      on_frame: called with each row as it is written (the CLI prints it).
    """
    if temporal not in TEMPORAL:
        raise ValueError(f"temporal must be one of {TEMPORAL}, got {temporal!r}")
    out_dir = Path(out_dir)
    video = VideoOut(video_path, fps) if video_path is not None else None
    state, rows = scale_filter.ScaleState(), []
    try:
        for batch in _batches(frames, batch_size):
            x = np.stack(
                [
                    resize_pyramid(rgb, height, width, 1, resize_filter=resize_filter)[0]
                    for _, rgb in batch
                ]
            )
            K = np.stack(
                [_net_K(K_of(*rgb.shape[:2]), rgb.shape[:2], height, width) for _, rgb in batch]
            )
            m = len(batch)
            x, K = pad_batch(batch_size, x, K)
            disp, depth = (np.asarray(a) for a in depth_fn(x))
            res = dgc.dgc_scale(
                depth,
                K,
                cam_height,
                s_max_deg=s_max_deg,
                min_ground_ratio=min_ground_ratio,
                method=dgc_method,
            )
            res = {k: None if v is None else np.asarray(v) for k, v in res._asdict().items()}
            for i, (name, rgb) in enumerate(batch[:m]):
                raw, valid = float(res["scale"][i]), bool(res["valid"][i])
                if learned_scale is not None:
                    smoothed, carried = float(learned_scale), False
                elif temporal == "median":
                    state, smoothed, carried = scale_filter.step(state, raw, valid, window=window)
                    carried = carried and math.isfinite(smoothed)
                else:
                    smoothed, carried = (raw if valid else math.nan), False
                metric = math.isfinite(smoothed)
                row = _write_frame(
                    name, rgb, disp[i, ..., 0], depth[i, ..., 0], smoothed, metric, out_dir, video
                )
                row.update(
                    raw_scale=raw,
                    smoothed_scale=smoothed,
                    valid=int(valid),
                    carried=int(carried),
                    ground_ratio=float(res["ground_ratio"][i]),
                    pitch_deg=_angle(res["pitch_deg"], res["ground_ratio"], i),
                    roll_deg=_angle(res["roll_deg"], res["ground_ratio"], i),
                )
                rows.append(row)
                on_frame(row)
    finally:
        if video is not None:
            video.close()
    with open(out_dir / "scales.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows({k: row[k] for k in CSV_FIELDS} for row in rows)
    return rows


def _angle(a, ground_ratio, i):
    """The robust fit's pitch / roll of frame i; NaN for the paper's method or no plane at all."""
    return math.nan if a is None or ground_ratio[i] == 0 else float(a[i])


def _net_K(K0: np.ndarray, size0, height: int, width: int) -> np.ndarray:
    h0, w0 = size0
    return (
        np.asarray(K0, np.float32)[:3, :3] * np.array([[width / w0], [height / h0], [1]])
    ).astype(np.float32)


def _write_frame(name, rgb, disp, depth_rel, scale, metric, out_dir, video) -> dict:
    h0, w0 = rgb.shape[:2]
    disp_full = cv2.resize(disp, (w0, h0), interpolation=cv2.INTER_LINEAR)
    depth_full = cv2.resize(depth_rel, (w0, h0), interpolation=cv2.INTER_LINEAR)
    if metric:
        depth_full = depth_full * np.float32(scale)
    png = (colormap_disparity(disp_full) * 255).astype(np.uint8)
    if not cv2.imwrite(str(out_dir / f"{name}_disp.png"), png[..., ::-1]):
        raise SequenceError(f"cannot write {out_dir / f'{name}_disp.png'}")
    suffix = "_depth.npy" if metric else "_depth_rel.npy"
    np.save(out_dir / f"{name}{suffix}", depth_full.astype(np.float32))
    if video is not None:
        video.write(side_by_side(rgb, depth_full, metric))
    return {"frame": name, "units": "m" if metric else "relative"}
