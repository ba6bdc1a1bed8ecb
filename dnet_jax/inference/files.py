"""Depth for an image file, a folder of images or a video file: frames in (RGB uint8), and the
per-frame depths, ``scales.csv`` and the side-by-side metric video out
(:func:`dnet_jax.inference.video.predict_sequence`), as ``python -m dnet_jax.predict`` runs it."""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

import cv2
import jax
import numpy as np
from tqdm import tqdm

from dnet_jax.camera import intrinsics
from dnet_jax.data.intrinsics_file import parse_intrinsics
from dnet_jax.data.kitti import read_image
from dnet_jax.data.pipeline import BadSampleError
from dnet_jax.image_size import check_size
from dnet_jax.inference.predictor import make_predictor
from dnet_jax.inference.video import SequenceError, predict_sequence
from dnet_jax.models import DepthNet
from dnet_jax.inference.config import PredictConfig, PredictError, check_predict_config
from dnet_jax.ops.conv import parse_backend
from dnet_jax.weights.checked import load_weights_checked

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv"}
# the flags passed on to predict_sequence under their own names
SEQUENCE_FLAGS = (
    "batch_size",
    "resize_filter",
    "cam_height",
    "dgc_method",
    "s_max_deg",
    "temporal",
)


def iter_frames(path: Path, skip_bad: bool, counter: dict):
    """Yield ``(name, rgb uint8 (H,W,3))`` for an image file, a folder of images or a video."""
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
        cap = cv2.VideoCapture(str(path))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        return n or None
    return 1


def video_fps(path: Path) -> float:
    """The input video's frame rate (10, KITTI's, for a folder or when the file has none)."""
    if path.suffix.lower() in VIDEO_EXTS:
        cap = cv2.VideoCapture(str(path))
        fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        if fps and fps > 0:
            return float(fps)
    return 10.0


def predict_path(args: PredictConfig) -> int:
    """Depth for ``args.image_path`` (an image, a folder of images or a video) into
    ``args.out_dir``: the flags of ``python -m dnet_jax.predict``, whose docstring lists the
    files written (docs/inference.md in full). Returns 0; bad input raises PredictError."""
    check_predict_config(args)
    K_user = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    # The first frame is read before the network is built: a missing or unreadable input fails
    # in one line without the wait for the weights' initialisation and compilation.
    src = Path(args.image_path).expanduser()
    counter = {"skipped": 0}
    frames = iter_frames(src, args.skip_bad, counter)
    first = next(frames, None)
    frames = itertools.chain([first], frames) if first is not None else iter(())
    if args.load_weights_folder:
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
    try:
        backend = parse_backend(args.conv_backend, os.environ)
    except ValueError as e:
        raise PredictError(f"--conv_backend {args.conv_backend}: {e}") from None
    predictor = make_predictor(
        weights,
        min_depth=args.min_depth,
        max_depth=args.max_depth,
        precision=args.precision,
        conv_backend=backend,
    )
    if args.scale_source == "learned" and predictor.metric_scale is None:
        raise PredictError(
            f"--scale_source learned: {args.load_weights_folder or 'the random network'} has no "
            "learned metric scale "
            "(train with --dgc_loss_weight, or use --scale_source dgc)"
        )

    out_dir = (
        Path(args.out_dir).expanduser() if args.out_dir else (src if src.is_dir() else src.parent)
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    sequence = src.is_dir() or src.suffix.lower() in VIDEO_EXTS
    video_path = out_dir / f"{src.stem}_metric.mp4" if sequence and not args.no_video else None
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
            frames,
            depth_fn,
            K_of,
            out_dir,
            height=height,
            width=width,
            min_ground_ratio=args.dgc_min_ground_ratio,
            window=args.temporal_window,
            **{k: getattr(args, k) for k in SEQUENCE_FLAGS},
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
