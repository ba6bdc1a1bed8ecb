"""``python -m dnet_jax.predict``: depth for an image, a folder of images or a video.

Frames go through the network in batches of ``--batch_size``; DGC (``--dgc_method paper`` or
``robust``) gives each frame its scale f_t, and for a sequence ``--temporal median`` smooths it
over time (:mod:`dnet_jax.inference.video` has the whole pipeline). Into ``--out_dir`` (default: beside
the input) it writes, per frame:

* ``<name>_disp.png``: the disparity in magma, normalised to its 95th percentile (as
  Monodepth2's ``test_simple.py``), at the input's size;
* ``<name>_depth.npy``: float32 (H, W) depth in metres at the input's size, when the frame has a
  scale (its own, or carried over by the temporal filter); otherwise ``<name>_depth_rel.npy``,
  Monodepth2's relative depth: units never share a file name;

plus ``scales.csv`` (frame, raw_scale, smoothed_scale, valid, carried, ground_ratio,
pitch_deg, roll_deg, units) and, for a video or a folder, ``<input>_metric.mp4``: the input
beside its colour-mapped depth with a colour bar in metres. One summary line per frame::

    frame=<name> scale=<f_t> ground_ratio=<r> valid=<True|False> units=<m|relative>

Intrinsics: ``--intrinsics`` (four numbers, ``fx,fy,cx,cy``, a KITTI calibration file, a 3×3
text or JSON file) in pixels of the input image, or by default Monodepth2's average KITTI K at
the input's size. DGC runs at the network resolution with K rescaled. Frames are resized to the
network input with ``--resize_filter`` (default PIL's Lanczos, as the reference's
``test_simple.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dnet_jax.camera import intrinsics
from dnet_jax.data.intrinsics_file import parse_intrinsics

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv"}


class PredictError(RuntimeError):
    pass


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m dnet_jax.predict", description=__doc__.splitlines()[0]
    )
    p.add_argument(
        "--image_path", required=True, help="image file, folder of images, or video file"
    )
    p.add_argument(
        "--load_weights_folder",
        default="",
        help="DNet checkpoint (dnet_jax.convert / training 'weights') or folder of .pth files; "
        "without it the network has random weights (a warning says so)",
    )
    p.add_argument("--out_dir", default="", help="output folder (default: beside the input)")
    p.add_argument(
        "--height", type=int, default=0, help="network input height (default: the weights')"
    )
    p.add_argument(
        "--width", type=int, default=0, help="network input width (default: the weights')"
    )
    p.add_argument("--num_layers", type=int, default=18)
    p.add_argument("--cam_height", type=float, default=1.65, help="camera height h_R in metres")
    p.add_argument(
        "--intrinsics",
        nargs="+",
        default=None,
        help="K in pixels of the input image: FX FY CX CY, fx,fy,cx,cy, a KITTI calibration "
        "file (P_rect_02 / P2), a 3x3 text file or a JSON file (3x3 list or fx, fy, cx, cy); "
        "default Monodepth2's average KITTI K at the input's size",
    )
    p.add_argument(
        "--dgc_method",
        default="paper",
        choices=["paper", "robust"],
        help="DGC's ground: the paper's normals within --s_max_deg, or a fitted ground plane "
        "(robust to camera pitch and roll, noisy depth and walls; reports pitch and roll)",
    )
    p.add_argument("--s_max_deg", type=float, default=5.0, help="the paper method's S_max")
    p.add_argument(
        "--dgc_min_ground_ratio",
        type=float,
        default=0.0103,
        help="frames with fewer ground points (fraction of the image) have no DGC scale",
    )
    p.add_argument(
        "--temporal",
        default="median",
        choices=["median", "none"],
        help="scale over time: a causal running median of log f_t with outlier rejection "
        "(frames without a scale carry the filtered one, flagged in scales.csv), or none",
    )
    p.add_argument(
        "--temporal_window",
        type=int,
        default=9,
        help="frames in the running median (its delay: about half of this)",
    )
    p.add_argument(
        "--scale_source",
        default="dgc",
        choices=["dgc", "learned"],
        help="each frame's metric scale: DGC's (with --temporal), or the model's learned "
        "metric scale (a model trained with --dgc_loss_weight; its dnet_weights.json "
        "metric_scale)",
    )
    p.add_argument("--batch_size", type=int, default=8, help="frames per network batch")
    p.add_argument(
        "--no_video", action="store_true", help="no side-by-side video for a video or a folder"
    )
    p.add_argument("--min_depth", type=float, default=0.1)
    p.add_argument("--max_depth", type=float, default=100.0)
    p.add_argument(
        "--resize_filter",
        default="lanczos",
        choices=["area", "lanczos"],
        help="how a frame is resized to the network input: lanczos (PIL's, as the "
        "reference's test_simple.py) or area (cv2 INTER_AREA)",
    )
    p.add_argument(
        "--skip_bad",
        action="store_true",
        help="skip unreadable images (counted) instead of failing",
    )
    p.add_argument("--no_progress", action="store_true")
    return p


def iter_frames(path: Path, skip_bad: bool, counter: dict):
    """Yield ``(name, rgb uint8 (H,W,3))`` for an image file, a folder of images or a video."""
    import cv2

    if not path.exists():
        raise PredictError(f"--image_path {path} does not exist")
    if path.is_dir():
        files = sorted(
            p
            for p in path.iterdir()
            if p.suffix.lower() in IMAGE_EXTS and not p.stem.endswith("_disp")
        )
        if not files:
            raise PredictError(f"--image_path {path}: no images ({', '.join(sorted(IMAGE_EXTS))})")
    elif path.suffix.lower() in VIDEO_EXTS:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise PredictError(f"--image_path {path}: cannot open the video")
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            yield f"{path.stem}_{i:06d}", bgr[..., ::-1].copy()
            i += 1
        cap.release()
        if i == 0:
            raise PredictError(f"--image_path {path}: the video has no readable frame")
        return
    else:
        files = [path]
    from dnet_jax.data.kitti import read_image
    from dnet_jax.data.pipeline import BadSampleError

    for f in files:
        try:  # read_image also catches truncated JPEGs, which cv2.imread fills with grey silently
            rgb = read_image(f)
        except BadSampleError as e:
            if skip_bad:
                counter["skipped"] += 1
                print(f"skipped unreadable image {f} ({e})", file=sys.stderr)
                continue
            detail = str(e).split(f"{f} ", 1)[-1]  # read_image says "image <path> is empty" etc.
            raise PredictError(f"cannot read image {f}: it {detail}; --skip_bad skips it") from None
        yield f.stem, rgb


def count_frames(path: Path) -> int | None:
    if path.is_dir():
        return sum(1 for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if path.suffix.lower() in VIDEO_EXTS:
        import cv2

        cap = cv2.VideoCapture(str(path))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        return n or None
    return 1


def video_fps(path: Path) -> float:
    """The input video's frame rate (10, KITTI's, for a folder or when the file has none)."""
    if path.suffix.lower() in VIDEO_EXTS:
        import cv2

        cap = cv2.VideoCapture(str(path))
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        if fps and fps > 0:
            return float(fps)
    return 10.0


def run(args) -> int:
    import jax
    from tqdm import tqdm

    from dnet_jax.inference.predictor import check_size, make_predictor
    from dnet_jax.models import DepthNet
    from dnet_jax.inference.video import SequenceError, predict_sequence

    if args.cam_height <= 0:
        raise PredictError(f"--cam_height {args.cam_height} must be > 0 (metres)")
    if args.batch_size < 1:
        raise PredictError(f"--batch_size {args.batch_size} must be >= 1")
    if args.temporal_window < 1:
        raise PredictError(f"--temporal_window {args.temporal_window} must be >= 1")
    K_user = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    if args.load_weights_folder:
        from dnet_jax.training.checkpoint import load_weights_checked

        weights = load_weights_checked(args.load_weights_folder)
        meta = weights.get("meta", {})
    else:
        print("warning: no --load_weights_folder: the network has random weights", file=sys.stderr)
        variables = jax.jit(DepthNet(args.num_layers).init)(
            jax.random.PRNGKey(0), np.zeros((1, 64, 64, 3), np.float32)
        )
        weights, meta = (
            {"depth": variables, "meta": {"num_layers": args.num_layers, "dcp": True}},
            {},
        )
    height = args.height or meta.get("height") or 192
    width = args.width or meta.get("width") or 640
    try:
        check_size(height, width)
    except ValueError as e:
        raise PredictError(f"--height/--width: {e}") from e
    predictor = make_predictor(weights, min_depth=args.min_depth, max_depth=args.max_depth)
    if args.scale_source == "learned" and predictor.metric_scale is None:
        raise PredictError(
            f"--scale_source learned: {args.load_weights_folder or 'the random network'} has no "
            "learned metric scale "
            "(train with --dgc_loss_weight, or use --scale_source dgc)"
        )

    src = Path(args.image_path).expanduser()
    out_dir = (
        Path(args.out_dir).expanduser() if args.out_dir else (src if src.is_dir() else src.parent)
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    sequence = src.is_dir() or src.suffix.lower() in VIDEO_EXTS
    video_path = out_dir / f"{src.stem}_metric.mp4" if sequence and not args.no_video else None
    counter = {"skipped": 0}
    bar = tqdm(
        total=count_frames(src) if src.exists() else None,
        disable=args.no_progress,
        desc="predict",
        file=sys.stderr,
    )

    def depth_fn(x):
        out = predictor(x)
        return out["disp"], out["depth"]

    def K_of(h0, w0):
        return K_user if K_user is not None else intrinsics(h0, w0)

    def on_frame(row):
        bar.update(1)
        tqdm.write(
            f"frame={row['frame']} scale={row['raw_scale']:.4f} "
            f"ground_ratio={row['ground_ratio']:.4f} valid={bool(row['valid'])} "
            f"units={row['units']}",
            file=sys.stdout,
        )

    try:
        predict_sequence(
            iter_frames(src, args.skip_bad, counter),
            depth_fn,
            K_of,
            out_dir,
            height=height,
            width=width,
            batch_size=args.batch_size,
            resize_filter=args.resize_filter,
            cam_height=args.cam_height,
            dgc_method=args.dgc_method,
            s_max_deg=args.s_max_deg,
            min_ground_ratio=args.dgc_min_ground_ratio,
            temporal=args.temporal,
            window=args.temporal_window,
            video_path=video_path,
            fps=video_fps(src),
            learned_scale=predictor.metric_scale if args.scale_source == "learned" else None,
            on_frame=on_frame,
        )
    except SequenceError as e:
        raise PredictError(str(e)) from None
    bar.close()
    if counter["skipped"]:
        print(f"skipped {counter['skipped']} unreadable image(s)", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return run(args)
    except (PredictError, ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
