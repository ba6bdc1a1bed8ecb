"""The flags of ``python -m dnet_jax.evaluate`` and ``python -m dnet_jax.evaluate_pose``: one
frozen dataclass each (a field a flag), their help texts, their checks and the command runner."""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any, Callable

from dnet_jax.cli import check_ranges, flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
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


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """The flags both evaluations take: the model, the split, the input size, DGC's camera and
    where the results go."""

    load_weights_folder: str | None = flag(
        None, "DNet/orbax checkpoint, training checkpoint or folder of reference .pth files"
    )
    eval_split: str = flag(
        "synthetic",
        "which split to run eval on (synthetic: the synthetic set's 8 test drives; "
        "synthetic_jam: its traffic-jam drive)",
        choices=SPLITS,
    )
    data_path: str | None = flag(
        None, "dataset root (default: the synthetic set, generated when absent)"
    )
    splits_dir: str | None = flag(
        None,
        "new: folder of split files (default: <data_path>/splits for synthetic, else ./splits "
        "as fetched by `python -m dnet_jax.splits`)",
    )
    png: bool = flag(False, "if set, reads raw KITTI png files (instead of jpgs)")
    height: int | None = flag(
        None, "network input height (default: the weights', else 192)", type=int, ge=32
    )
    width: int | None = flag(
        None, "network input width (default: the weights', else 640)", type=int, ge=32
    )
    batch_size: int = flag(16, "new: evaluation batch size (network and DGC)", ge=1)
    min_depth: float = flag(0.1, "minimum depth of the network's disparity range", gt=0)
    max_depth: float = flag(100.0, "maximum depth of the network's disparity range", gt=0)
    cam_height: float = flag(
        KITTI_CAMERA_HEIGHT, "camera height h_R through calibration (metres)", gt=0
    )
    dgc_intrinsics: str = flag(
        "average",
        "new: K given to DGC: 'average' (Monodepth2's normalised K, as DNet) or 'calib' (the "
        "drive's P_rect), both at ground-truth resolution",
        choices=("average", "calib"),
    )
    s_max_deg: float = flag(5.0, "new: DGC ground-normal tolerance S_max (degrees)", gt=0, lt=90)
    dgc_min_ground_ratio: float = flag(
        0.0, "new: DGC frames under this ground-point ratio count as invalid", ge=0, lt=1
    )
    out_dir: str | None = flag(
        None, "new: folder for metrics.json, per_frame.csv and benchmark PNGs"
    )
    quiet: bool = flag(False, "new: print only the table")

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)

    @classmethod
    def parser(cls, prog: str, description: str) -> argparse.ArgumentParser:
        return parser_from_dataclass(cls, prog, description)

    @classmethod
    def parse(cls, prog: str, description: str, argv=None):
        return parse_dataclass(cls, cls.parser(prog, description), argv)


@dataclasses.dataclass(frozen=True)
class EvalConfig(SplitConfig):
    """``python -m dnet_jax.evaluate``'s flags (Monodepth2/DNet ``evaluate_depth.py`` names)."""

    eval_mono: bool = flag(
        False, "mono evaluation (scaling by --scaling); the default when neither is given"
    )
    eval_stereo: bool = flag(False, "stereo evaluation: no median scaling, depths x5.4")
    resize_filter: str | None = flag(
        None,
        "new: area (cv2 INTER_AREA) or lanczos (PIL's Lanczos chained, as the reference) "
        "(default: area for --eval_split synthetic, else lanczos)",
        choices=("area", "lanczos"),
    )
    num_layers: int | None = flag(
        None,
        "number of resnet layers (default: the weights')",
        type=int,
        choices=(18, 34, 50, 101, 152),
    )
    decoder: str | None = flag(
        None, "new: dcp or baseline (default: the weights')", choices=("dcp", "baseline")
    )
    scaling: str = flag(
        "gt", "which scaling method to run eval on", choices=("gt", "dgc", "disable")
    )
    dgc_method: str = flag(
        "paper",
        "new: DGC's ground: 'paper' (normals within S_max, as DNet) or 'robust' (a fitted "
        "ground plane, robust to camera pitch and roll, noise and walls)",
        choices=("paper", "robust"),
    )
    scale_scope: str = flag(
        "frame",
        "new: 'frame' (one scale per frame, the protocol) or 'drive' (each frame takes the "
        "median of its drive's per-frame scales)",
        choices=SCALE_SCOPES,
    )
    no_dgc_report: bool = flag(
        False, "new: skip DGC when --scaling is not dgc (CSV dgc columns empty)"
    )
    post_process: bool = flag(False, "flip post-processing from the original monodepth paper")
    ext_disp_to_eval: str | None = flag(
        None, "optional path to a .npy disparities file (N, h, w) to evaluate"
    )
    save_pred_disps: bool = flag(False, "if set saves predicted disparities")
    no_eval: bool = flag(False, "if set disables evaluation")
    eval_eigen_to_benchmark: bool = flag(
        False, "evaluate eigen-split predictions from --ext_disp_to_eval on eigen_benchmark"
    )
    eval_object: bool = flag(False, "evaluate on object pixels only (--object_mask_dir)")
    object_mask_dir: str | None = flag(
        None, "masks <dir>/<folder>/<frame:010d>.npy (default for synthetic: the dataset's)"
    )
    pred_depth_scale_factor: float = flag(
        1.0,
        "multiply predictions by this (stereo: 5.4; default: the model's learned metric scale, "
        "1 for a model without one)",
        gt=0,
    )
    no_metric_scale: bool = flag(
        False, "new: ignore the model's learned metric scale (relative depth)"
    )
    precision: str = flag(
        "f32",
        "new: the network's compute precision (bf16: bf16 compute)",
        choices=tuple(PRECISIONS),
    )
    conv_backend: str = flag(
        "xla",
        "new: convolutions by XLA or by oneDNN (CPU; pip install 'dnet_jax[onednn]')",
        choices=conv.BACKENDS,
    )


@dataclasses.dataclass(frozen=True)
class PoseEvalConfig(SplitConfig):
    """``python -m dnet_jax.evaluate_pose``'s flags (Monodepth2 ``evaluate_pose.py`` names)."""

    load_weights_folder: str | None = flag(
        None, "checkpoint with a pose network (DNet/orbax, training checkpoint or .pth folder)"
    )
    eval_split: str = flag(
        "synthetic",
        "odom_9 / odom_10 (KITTI odometry), or synthetic / synthetic_jam (the synthetic set's "
        "test drives / its traffic-jam drive)",
        choices=POSE_SPLITS,
    )
    data_path: str | None = flag(
        None, "dataset root (KITTI odometry, or the synthetic set; default: the synthetic set)"
    )
    splits_dir: str | None = flag(
        None,
        "new: folder of split files (default: <data_path>/splits for synthetic, else ./splits)",
    )
    png: bool = flag(False, "if set, reads png images (odometry images are png anyway)")
    batch_size: int = flag(8, "frame pairs per forward pass", ge=1)
    min_depth: float = flag(0.1, "minimum depth of the network's disparity range (for --dgc)", gt=0)
    max_depth: float = flag(
        100.0, "maximum depth of the network's disparity range (for --dgc)", gt=0
    )
    cam_height: float = flag(KITTI_CAMERA_HEIGHT, "camera height h_R (metres) for --dgc", gt=0)
    dgc_intrinsics: str = flag(
        "average",
        "new: K for DGC: 'average' (Monodepth2's) or 'calib' (the sequence's calibration)",
        choices=("average", "calib"),
    )
    dgc_min_ground_ratio: float = flag(
        DEFAULT_MIN_GROUND_RATIO,
        "new: frames under this ground ratio take the median DGC scale",
        ge=0,
        lt=1,
    )
    out_dir: str | None = flag(None, "new: folder for poses.npy and pose_metrics.json")
    quiet: bool = flag(False, "new: print only the result lines")
    dgc: bool = flag(
        False, "new: also report the metric ATE, translations scaled by DGC (no alignment)"
    )
    no_metric_scale: bool = flag(
        False,
        "new: without --dgc, do not report the metric ATE of the model's learned metric scale",
    )
    track_length: int = flag(TRACK_LENGTH, "new: snippet length in frames (Monodepth2: 5)", ge=2)


def _check_split_config(cfg: SplitConfig, splits: tuple[str, ...]) -> None:
    check_ranges(cfg, EvalError)
    if cfg.eval_split not in splits:
        raise EvalError(f"--eval_split {cfg.eval_split!r} is not one of {', '.join(splits)}")
    if not 0 < cfg.min_depth < cfg.max_depth:
        raise EvalError(
            f"--min_depth {cfg.min_depth} / --max_depth {cfg.max_depth}: need 0 < min < max"
        )


def check_eval_config(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` checked; ``--eval_stereo`` turns into no scaling and a factor of 5.4."""
    if cfg.eval_mono and cfg.eval_stereo:
        raise EvalError("--eval_mono and --eval_stereo are exclusive: choose one")
    _check_split_config(cfg, SPLITS)
    if cfg.scale_scope not in SCALE_SCOPES:
        raise EvalError(
            f"--scale_scope {cfg.scale_scope!r} is not one of {', '.join(SCALE_SCOPES)}"
        )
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
    check_ranges(cfg, EvalError)
    if not cfg.load_weights_folder:
        raise EvalError("give --load_weights_folder (a checkpoint with a pose network)")
    _check_split_config(cfg, POSE_SPLITS)


def run_command(prog: str, run: Callable[[Any], Any], cfg: SplitConfig) -> int:
    """``run(cfg)``: exit status 0, or 2 with a bad input (ValueError, OSError: EvalError and the
    data modules' one-line errors) said in one line ``<prog>: error: …`` on stderr."""

    def status() -> int:
        run(cfg)  # its result (the metrics) is not an exit status
        return 0

    return run_or_exit_2(status, prog=prog)
