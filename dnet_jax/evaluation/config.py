"""The flags of ``python -m dnet_jax.evaluate`` and ``python -m dnet_jax.evaluate_pose``: one
frozen dataclass each (a field a flag), their help texts, their checks and the command runner."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from typing import Any, Callable, ClassVar

from dnet_jax.cli import parser_from_dataclass, run_or_exit_2
from dnet_jax.models import PRECISIONS
from dnet_jax.ops import conv
from dnet_jax.camera import KITTI_CAMERA_HEIGHT
from dnet_jax.dgc.validity import DEFAULT_MIN_GROUND_RATIO

STEREO_SCALE_FACTOR = 5.4  # KITTI baseline 0.54 m over the nominal 0.1 of stereo training
SYNTHETIC_SPLITS = ("synthetic", "synthetic_jam")  # the synthetic set's test drives; its jam drive
SPLITS = (*SYNTHETIC_SPLITS, "eigen", "eigen_benchmark", "benchmark", "odom_9", "odom_10")
POSE_SPLITS = (*SYNTHETIC_SPLITS, "odom_9", "odom_10")
SCALE_SCOPES = ("frame", "drive")
TRACK_LENGTH = 5  # Monodepth2's snippet length in frames


class EvalError(ValueError):
    """Bad input to an evaluation; the message is one line naming the file, flag or value."""


_SPLIT_HELP = {
    "height": "network input height (default: the weights', else 192)",
    "width": "network input width (default: the weights', else 640)",
    "s_max_deg": "new: DGC ground-normal tolerance S_max (degrees)",
}


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """The flags both evaluations take: the model, the split, the input size, DGC's camera and
    where the results go."""

    load_weights_folder: str = ""
    eval_split: str = "synthetic"
    data_path: str = ""
    splits_dir: str = ""
    png: bool = False
    height: int = 0
    width: int = 0
    batch_size: int = 16
    min_depth: float = 0.1
    max_depth: float = 100.0
    cam_height: float = KITTI_CAMERA_HEIGHT
    dgc_intrinsics: str = "average"
    s_max_deg: float = 5.0
    dgc_min_ground_ratio: float = 0.0
    out_dir: str = ""
    quiet: bool = False

    HELP: ClassVar[dict[str, str]] = {}
    CHOICES: ClassVar[dict[str, tuple]] = {}

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)

    @classmethod
    def parser(cls, prog: str, description: str) -> argparse.ArgumentParser:
        return parser_from_dataclass(cls, prog, description, cls.HELP, cls.CHOICES)

    @classmethod
    def parse(cls, prog: str, description: str, argv=None):
        return cls(**vars(cls.parser(prog, description).parse_args(argv)))


@dataclasses.dataclass(frozen=True)
class EvalConfig(SplitConfig):
    """``python -m dnet_jax.evaluate``'s flags (Monodepth2/DNet ``evaluate_depth.py`` names)."""

    eval_mono: bool = False
    eval_stereo: bool = False
    resize_filter: str = ""
    num_layers: int = 0
    decoder: str = ""
    scaling: str = "gt"
    dgc_method: str = "paper"
    scale_scope: str = "frame"
    no_dgc_report: bool = False
    post_process: bool = False
    ext_disp_to_eval: str = ""
    save_pred_disps: bool = False
    no_eval: bool = False
    eval_eigen_to_benchmark: bool = False
    eval_object: bool = False
    object_mask_dir: str = ""
    pred_depth_scale_factor: float = 1.0
    no_metric_scale: bool = False
    precision: str = "f32"
    conv_backend: str = "xla"

    HELP: ClassVar[dict[str, str]] = {
        **_SPLIT_HELP,
        "load_weights_folder": "DNet/orbax checkpoint, training checkpoint or folder of reference "
        ".pth files",
        "eval_mono": "mono evaluation (scaling by --scaling); the default when neither is given",
        "eval_stereo": "stereo evaluation: no median scaling, depths x5.4",
        "eval_split": "which split to run eval on (synthetic: the synthetic set's 8 test drives; "
        "synthetic_jam: its traffic-jam drive)",
        "data_path": "dataset root (default: the synthetic set, generated when absent)",
        "splits_dir": "new: folder of split files (default: <data_path>/splits for synthetic, else "
        "./splits as fetched by `python -m dnet_jax.splits`)",
        "png": "if set, reads raw KITTI png files (instead of jpgs)",
        "resize_filter": "new: area (cv2 INTER_AREA) or lanczos (PIL's Lanczos chained, as the "
        "reference) (default: area for --eval_split synthetic, else lanczos)",
        "batch_size": "new: evaluation batch size (network and DGC)",
        "num_layers": "number of resnet layers (default: the weights')",
        "decoder": "new: dcp or baseline (default: the weights')",
        "min_depth": "minimum depth of the network's disparity range",
        "max_depth": "maximum depth of the network's disparity range",
        "scaling": "which scaling method to run eval on",
        "cam_height": "camera height h_R through calibration (metres)",
        "dgc_intrinsics": "new: K given to DGC: 'average' (Monodepth2's normalised K, as DNet) or "
        "'calib' (the drive's P_rect), both at ground-truth resolution",
        "dgc_min_ground_ratio": "new: DGC frames under this ground-point ratio count as invalid "
        "(default 0)",
        "dgc_method": "new: DGC's ground: 'paper' (normals within S_max, as DNet) or 'robust' (a "
        "fitted ground plane, robust to camera pitch and roll, noise and walls)",
        "scale_scope": "new: 'frame' (one scale per frame, the protocol) or 'drive' (each frame "
        "takes the median of its drive's per-frame scales)",
        "no_dgc_report": "new: skip DGC when --scaling is not dgc (CSV dgc columns empty)",
        "post_process": "flip post-processing from the original monodepth paper",
        "ext_disp_to_eval": "optional path to a .npy disparities file (N, h, w) to evaluate",
        "save_pred_disps": "if set saves predicted disparities",
        "no_eval": "if set disables evaluation",
        "eval_eigen_to_benchmark": "evaluate eigen-split predictions from --ext_disp_to_eval on "
        "eigen_benchmark",
        "eval_object": "evaluate on object pixels only (--object_mask_dir)",
        "object_mask_dir": "masks <dir>/<folder>/<frame:010d>.npy (default for synthetic: the "
        "dataset's)",
        "pred_depth_scale_factor": "multiply predictions by this (stereo: 5.4; default: the "
        "model's learned metric scale, 1 for a model without one)",
        "no_metric_scale": "new: ignore the model's learned metric scale (relative depth)",
        "precision": "new: the network's compute precision (bf16: bf16 compute)",
        "conv_backend": "new: convolutions by XLA or by oneDNN (CPU; pip install "
        "'dnet_jax[onednn]')",
        "out_dir": "new: folder for metrics.json, per_frame.csv and benchmark PNGs",
        "quiet": "new: print only the table",
    }
    CHOICES: ClassVar[dict[str, tuple]] = {
        "eval_split": SPLITS,
        "resize_filter": ("", "area", "lanczos"),
        "scaling": ("gt", "dgc", "disable"),
        "scale_scope": SCALE_SCOPES,
        "dgc_intrinsics": ("average", "calib"),
        "dgc_method": ("paper", "robust"),
        "decoder": ("", "dcp", "baseline"),
        "num_layers": (0, 18, 34, 50, 101, 152),
        "precision": tuple(PRECISIONS),
        "conv_backend": conv.BACKENDS,
    }


@dataclasses.dataclass(frozen=True)
class PoseEvalConfig(SplitConfig):
    """``python -m dnet_jax.evaluate_pose``'s flags (Monodepth2 ``evaluate_pose.py`` names)."""

    batch_size: int = 8
    dgc_min_ground_ratio: float = DEFAULT_MIN_GROUND_RATIO
    dgc: bool = False
    no_metric_scale: bool = False
    track_length: int = TRACK_LENGTH

    HELP: ClassVar[dict[str, str]] = {
        **_SPLIT_HELP,
        "load_weights_folder": "checkpoint with a pose network (DNet/orbax, training checkpoint "
        "or .pth folder)",
        "eval_split": "odom_9 / odom_10 (KITTI odometry), or synthetic / synthetic_jam (the "
        "synthetic set's test drives / its traffic-jam drive)",
        "data_path": "dataset root (KITTI odometry, or the synthetic set; default: the synthetic "
        "set)",
        "splits_dir": "new: folder of split files (default: <data_path>/splits for synthetic, else "
        "./splits)",
        "png": "if set, reads png images (odometry images are png anyway)",
        "batch_size": "frame pairs per forward pass",
        "min_depth": "minimum depth of the network's disparity range (for --dgc)",
        "max_depth": "maximum depth of the network's disparity range (for --dgc)",
        "dgc": "new: also report the metric ATE, translations scaled by DGC (no alignment)",
        "cam_height": "camera height h_R (metres) for --dgc",
        "dgc_intrinsics": "new: K for DGC: 'average' (Monodepth2's) or 'calib' (the sequence's "
        "calibration)",
        "dgc_min_ground_ratio": "new: frames under this ground ratio take the median DGC scale",
        "no_metric_scale": "new: without --dgc, do not report the metric ATE of the model's "
        "learned metric scale",
        "track_length": "new: snippet length in frames (Monodepth2: 5)",
        "out_dir": "new: folder for poses.npy and pose_metrics.json",
        "quiet": "new: print only the result lines",
    }
    CHOICES: ClassVar[dict[str, tuple]] = {
        "eval_split": POSE_SPLITS,
        "dgc_intrinsics": ("average", "calib"),
    }


def _check_split_config(cfg: SplitConfig, splits: tuple[str, ...]) -> None:
    if cfg.eval_split not in splits:
        raise EvalError(f"--eval_split {cfg.eval_split!r} is not one of {', '.join(splits)}")
    if cfg.batch_size <= 0:
        raise EvalError(f"--batch_size {cfg.batch_size} must be positive")
    if not 0 < cfg.min_depth < cfg.max_depth:
        raise EvalError(
            f"--min_depth {cfg.min_depth} / --max_depth {cfg.max_depth}: need 0 < min < max"
        )
    if not (math.isfinite(cfg.cam_height) and cfg.cam_height > 0):
        raise EvalError(f"--cam_height {cfg.cam_height} must be a positive number of metres")


def check_eval_config(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` checked; ``--eval_stereo`` turns into no scaling and a factor of 5.4."""
    if cfg.eval_mono and cfg.eval_stereo:
        raise EvalError("--eval_mono and --eval_stereo are exclusive: choose one")
    _check_split_config(cfg, SPLITS)
    if cfg.scale_scope not in SCALE_SCOPES:
        raise EvalError(
            f"--scale_scope {cfg.scale_scope!r} is not one of {', '.join(SCALE_SCOPES)}"
        )
    if not (math.isfinite(cfg.pred_depth_scale_factor) and cfg.pred_depth_scale_factor > 0):
        raise EvalError(f"--pred_depth_scale_factor {cfg.pred_depth_scale_factor} must be positive")
    if cfg.eval_eigen_to_benchmark and not cfg.ext_disp_to_eval:
        raise EvalError(
            "--eval_eigen_to_benchmark needs --ext_disp_to_eval (eigen-split predictions)"
        )
    try:
        conv.parse_backend(cfg.conv_backend, os.environ)
    except ValueError as e:
        raise EvalError(f"--conv_backend {cfg.conv_backend}: {e}") from None
    if cfg.eval_stereo:
        cfg = cfg.replace(scaling="disable", pred_depth_scale_factor=STEREO_SCALE_FACTOR)
    return cfg


def check_pose_config(cfg: PoseEvalConfig) -> None:
    if not cfg.load_weights_folder:
        raise EvalError("give --load_weights_folder (a checkpoint with a pose network)")
    if cfg.track_length < 2:
        raise EvalError(f"--track_length {cfg.track_length} must be at least 2")
    _check_split_config(cfg, POSE_SPLITS)


def run_command(prog: str, run: Callable[[Any], Any], cfg: SplitConfig) -> int:
    """``run(cfg)``: exit status 0, or 2 with a bad input (ValueError, OSError: EvalError and the
    data modules' one-line errors) said in one line ``<prog>: error: …`` on stderr."""

    def status() -> int:
        run(cfg)  # its result (the metrics) is not an exit status
        return 0

    return run_or_exit_2(status, prog=prog)
