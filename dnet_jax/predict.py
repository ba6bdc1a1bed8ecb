"""``python -m dnet_jax.predict``: metric depth for an image, a folder of images or a video.

Writes per frame ``<name>_disp.png`` and ``<name>_depth.npy`` (metres; ``_depth_rel.npy`` for a
frame with no scale), plus ``scales.csv`` and, for a sequence, ``<input>_metric.mp4``. The files,
the intrinsics and the scale over time are described in docs/inference.md.
"""

from __future__ import annotations

import argparse
import sys

from dnet_jax.cli import run_or_exit_2
from dnet_jax.inference.files import PredictError, predict_path
from dnet_jax.camera import KITTI_CAMERA_HEIGHT
from dnet_jax.dgc.validity import DEFAULT_MIN_GROUND_RATIO

FLAGS = [  # (flag, default, help); a bool default is a store_true switch, a tuple its choices
    ("--image_path", None, "image file, folder of images, or video file"),
    (
        "--load_weights_folder",
        "",
        "DNet checkpoint (dnet_jax.convert / training 'weights') or "
        "folder of .pth files; without it the network has random weights (a warning says so)",
    ),
    ("--out_dir", "", "output folder (default: beside the input)"),
    ("--height", 0, "network input height (default: the weights')"),
    ("--width", 0, "network input width (default: the weights')"),
    ("--num_layers", 18, "ResNet depth of the random network without --load_weights_folder"),
    ("--cam_height", KITTI_CAMERA_HEIGHT, "camera height h_R in metres"),
    (
        "--dgc_method",
        ("paper", "robust"),
        "DGC's ground: the paper's normals within "
        "--s_max_deg, or a fitted ground plane (robust to camera pitch and roll, noisy depth and "
        "walls; reports pitch and roll)",
    ),
    ("--s_max_deg", 5.0, "the paper method's S_max"),
    (
        "--dgc_min_ground_ratio",
        DEFAULT_MIN_GROUND_RATIO,
        "frames with fewer ground points (fraction of the image) have no DGC scale",
    ),
    (
        "--temporal",
        ("median", "none"),
        "scale over time: a causal running median of log f_t "
        "with outlier rejection (frames without a scale carry the filtered one, flagged in "
        "scales.csv), or none",
    ),
    ("--temporal_window", 9, "frames in the running median (its delay: about half of this)"),
    (
        "--scale_source",
        ("dgc", "learned"),
        "each frame's metric scale: DGC's (with "
        "--temporal), or the model's learned metric scale (a model trained with "
        "--dgc_loss_weight; its dnet_weights.json metric_scale)",
    ),
    ("--batch_size", 8, "frames per network batch"),
    ("--precision", ("f32", "bf16"), "the network's compute precision (bf16: bf16 compute)"),
    (
        "--conv_backend",
        ("xla", "onednn"),
        "convolutions by XLA or by oneDNN (CPU; pip install "
        "'dnet_jax[onednn]'; its bf16 convolutions use AVX-512 BF16 / AMX)",
    ),
    ("--no_video", False, "no side-by-side video for a video or a folder"),
    ("--min_depth", 0.1, "the depth at disparity 1 (Monodepth2's disp_to_depth)"),
    ("--max_depth", 100.0, "the depth at disparity 0"),
    (
        "--resize_filter",
        ("lanczos", "area"),
        "how a frame is resized to the network input: "
        "lanczos (PIL's, as the reference's test_simple.py) or area (cv2 INTER_AREA)",
    ),
    ("--skip_bad", False, "skip unreadable images (counted) instead of failing"),
    ("--no_progress", False, "no progress bar"),
]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m dnet_jax.predict", description=__doc__.split("\n")[0]
    )
    for flag, default, text in FLAGS:
        if isinstance(default, bool):
            p.add_argument(flag, action="store_true", help=text)
        elif isinstance(default, tuple):
            p.add_argument(flag, default=default[0], choices=default, help=text)
        elif default is None:
            p.add_argument(flag, required=True, help=text)
        else:
            p.add_argument(flag, type=type(default), default=default, help=text)
    p.add_argument(
        "--intrinsics",
        nargs="+",
        default=None,
        help="K in pixels of the input image: FX FY CX CY, fx,fy,cx,cy, a KITTI calibration "
        "file (P_rect_02 / P2), a 3x3 text file or a JSON file (3x3 list or fx, fy, cx, cy); "
        "default Monodepth2's average KITTI K at the input's size",
    )
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return run_or_exit_2(lambda: predict_path(args), (PredictError, ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
