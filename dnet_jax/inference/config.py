"""The flags of ``python -m dnet_jax.predict``: one frozen dataclass, a field a flag
(:func:`dnet_jax.cli.flag`), checked by :func:`check_predict_config`."""

from __future__ import annotations

import dataclasses

from dnet_jax.camera import KITTI_CAMERA_HEIGHT
from dnet_jax.cli import check_ranges, flag
from dnet_jax.dgc.validity import DEFAULT_MIN_GROUND_RATIO
from dnet_jax.models import PRECISIONS
from dnet_jax.ops.conv import BACKENDS


class PredictError(RuntimeError):
    """Bad input to the predict command, said in one line naming the file, flag or value."""


@dataclasses.dataclass(frozen=True)
class PredictConfig:
    """``python -m dnet_jax.predict``'s flags (the reference's ``test_simple.py`` names)."""

    image_path: str | None = flag(
        None, "image file, folder of images, or video file", required=True
    )
    load_weights_folder: str | None = flag(
        None,
        "DNet checkpoint (dnet_jax.convert / training 'weights') or folder of .pth files; "
        "without it the network has random weights (a warning says so)",
    )
    out_dir: str | None = flag(None, "output folder (default: beside the input)")
    height: int | None = flag(None, "network input height (default: the weights')", type=int, ge=32)
    width: int | None = flag(None, "network input width (default: the weights')", type=int, ge=32)
    num_layers: int = flag(
        18,
        "ResNet depth of the random network without --load_weights_folder",
        choices=(18, 34, 50, 101, 152),
    )
    cam_height: float = flag(KITTI_CAMERA_HEIGHT, "camera height h_R in metres", gt=0)
    dgc_method: str = flag(
        "paper",
        "DGC's ground: the paper's normals within --s_max_deg, or a fitted ground plane (robust "
        "to camera pitch and roll, noisy depth and walls; reports pitch and roll)",
        choices=("paper", "robust"),
    )
    s_max_deg: float = flag(5.0, "the paper method's S_max (degrees)", gt=0, lt=90)
    dgc_min_ground_ratio: float = flag(
        DEFAULT_MIN_GROUND_RATIO,
        "frames with fewer ground points (fraction of the image) have no DGC scale",
        ge=0,
        lt=1,
    )
    temporal: str = flag(
        "median",
        "scale over time: a causal running median of log f_t with outlier rejection (frames "
        "without a scale carry the filtered one, flagged in scales.csv), or none",
        choices=("median", "none"),
    )
    temporal_window: int = flag(
        9, "frames in the running median (its delay: about half of this)", ge=1
    )
    scale_source: str = flag(
        "dgc",
        "each frame's metric scale: DGC's (with --temporal), or the model's learned metric "
        "scale (a model trained with --dgc_loss_weight; its dnet_weights.json metric_scale)",
        choices=("dgc", "learned"),
    )
    batch_size: int = flag(8, "frames per network batch", ge=1)
    precision: str = flag(
        "f32", "the network's compute precision (bf16: bf16 compute)", choices=tuple(PRECISIONS)
    )
    conv_backend: str = flag(
        "xla",
        "convolutions by XLA or by oneDNN (CPU; pip install 'dnet_jax[onednn]'; its bf16 "
        "convolutions use AVX-512 BF16 / AMX)",
        choices=BACKENDS,
    )
    no_video: bool = flag(False, "no side-by-side video for a video or a folder")
    min_depth: float = flag(0.1, "the depth at disparity 1 (Monodepth2's disp_to_depth)", gt=0)
    max_depth: float = flag(100.0, "the depth at disparity 0", gt=0)
    resize_filter: str = flag(
        "lanczos",
        "how a frame is resized to the network input: lanczos (PIL's, as the reference's "
        "test_simple.py) or area (cv2 INTER_AREA)",
        choices=("lanczos", "area"),
    )
    skip_bad: bool = flag(False, "skip unreadable images (counted) instead of failing")
    no_progress: bool = flag(False, "no progress bar")
    intrinsics: tuple | None = flag(
        None,
        "K in pixels of the input image: FX FY CX CY, fx,fy,cx,cy, a KITTI calibration file "
        "(P_rect_02 / P2), a 3x3 text file or a JSON file (3x3 list or fx, fy, cx, cy); default "
        "Monodepth2's average KITTI K at the input's size",
        nargs="+",
    )


def check_predict_config(cfg: PredictConfig) -> PredictConfig:
    """``cfg`` with every declared range checked and 0 < min_depth < max_depth, else a
    :class:`PredictError` naming the flag."""
    check_ranges(cfg, PredictError)
    if not cfg.min_depth < cfg.max_depth:
        raise PredictError(
            f"--min_depth {cfg.min_depth} / --max_depth {cfg.max_depth}: need min < max"
        )
    return cfg
