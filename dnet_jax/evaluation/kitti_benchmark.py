"""The KITTI depth-prediction benchmark: its test images, the eigen -> eigen_benchmark frame map,
and the uint16 PNGs its server takes (no ground truth here, so no metrics)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dnet_jax.camera import intrinsics
from dnet_jax.data.images import read_image
from dnet_jax.data.pipeline import resize_pyramid
from dnet_jax.evaluation.config import STEREO_SCALE_FACTOR, EvalConfig, EvalError
from dnet_jax.evaluation.disparity import resize_disp
from dnet_jax.evaluation.scaling import dgc_pass, fill_invalid

BENCHMARK_SIZE = (352, 1216)  # (H, W) of the KITTI depth-prediction benchmark images


class BenchmarkImages:
    """The benchmark's test images: line ``image N`` -> ``<root>/image/%010d.png``."""

    def __init__(self, root: Path, lines: list[str], height: int, width: int, resize_filter: str):
        self.resize_filter = resize_filter
        self.paths = []
        for line in lines:
            folder, frame = line.split()[:2]
            p = root / folder / f"{int(frame):010d}.png"
            if not p.is_file():
                raise EvalError(
                    f"benchmark image {p} does not exist (--data_path should be "
                    "depth_selection/test_depth_prediction_anonymous)"
                )
            self.paths.append(p)
        self.height, self.width = height, width

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, i):
        raw = read_image(self.paths[i])
        return {
            "color_0": resize_pyramid(
                raw, self.height, self.width, 1, resize_filter=self.resize_filter
            )[0][None]
        }


def eigen_to_benchmark(pred_disps: np.ndarray, splits_dir: Path, source: Path) -> np.ndarray:
    """Eigen-split predictions reordered to the eigen_benchmark lines by
    ``<splits_dir>/benchmark/eigen_to_benchmark_ids.npy``."""
    ids_path = splits_dir / "benchmark" / "eigen_to_benchmark_ids.npy"
    if not ids_path.is_file():
        raise EvalError(f"{ids_path} does not exist (needed by --eval_eigen_to_benchmark)")
    ids = np.load(ids_path)
    if ids.max(initial=-1) >= len(pred_disps):
        raise EvalError(
            f"--ext_disp_to_eval {source} has {len(pred_disps)} frames; "
            f"{ids_path} indexes up to {int(ids.max())} (need eigen-split predictions)"
        )
    return pred_disps[ids]


def write_benchmark_pngs(pred_disps, out_dir: str | Path, depth_scale=STEREO_SCALE_FACTOR) -> Path:
    """Submission files ``{i:010d}.png``, uint16 ``clip(s_i / disp_i, 0, 80)·256`` at 352×1216.

    ``depth_scale`` is a scalar or one value per frame (e.g. DGC scales times a factor).
    """
    save_dir = Path(out_dir) / "benchmark_predictions"
    save_dir.mkdir(parents=True, exist_ok=True)
    s = np.broadcast_to(np.asarray(depth_scale, np.float64), (len(pred_disps),))
    h, w = BENCHMARK_SIZE
    for i, disp in enumerate(pred_disps):
        depth = np.clip(s[i] / resize_disp(disp, h, w).astype(np.float64), 0, 80)
        cv2.imwrite(str(save_dir / f"{i:010d}.png"), np.uint16(depth * 256))
    return save_dir


def benchmark_scales(pred_disps: Sequence[np.ndarray], cfg: EvalConfig):
    """The factor ``s`` of ``D = s / disp`` for every frame: ``--pred_depth_scale_factor``, or
    under ``--scaling dgc`` DGC's metric scale at 352×1216 with the average K (it replaces the
    factor; invalid frames take the median of the valid ones)."""
    if cfg.scale_scope == "drive":
        raise EvalError("--scale_scope drive: the benchmark split's lines name no drive; use frame")
    if cfg.scaling != "dgc":
        return cfg.pred_depth_scale_factor
    n = len(pred_disps)
    s, _, ok = dgc_pass(
        pred_disps,
        [BENCHMARK_SIZE] * n,
        1.0,
        [intrinsics(*BENCHMARK_SIZE, dtype=np.float64)] * n,
        cfg.cam_height,
        cfg.s_max_deg,
        cfg.dgc_min_ground_ratio,
        cfg.batch_size,
        cfg.dgc_method,
    )
    return fill_invalid(s, ok)[0]
