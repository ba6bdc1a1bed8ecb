"""``python -m dnet_jax.predict``: depth for an image, a folder of images or a video.

For every frame it writes, into ``--out_dir`` (default: beside the input):

* ``<name>_disp.png``: the disparity in magma, normalised to its 95th percentile (as
  Monodepth2's ``test_simple.py``), at the input's size;
* ``<name>_depth.npy``: float32 (H, W) depth at the input's size, in metres when DGC is valid,
  relative (Monodepth2's D_rel) otherwise — the summary line says which;

and prints one summary line per frame::

    frame=<name> scale=<f_t> ground_ratio=<r> valid=<True|False> units=<m|relative>

Intrinsics: ``--intrinsics fx fy cx cy`` in pixels of the input image, or by default Monodepth2's
average KITTI K scaled to the input size. DGC runs at the network resolution with K rescaled.
Frames are resized to the network input with ``--resize_filter`` (default PIL's Lanczos, as the
reference's ``test_simple.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .camera import intrinsics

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
        type=float,
        nargs=4,
        metavar=("FX", "FY", "CX", "CY"),
        default=None,
        help="pinhole intrinsics in pixels of the input image",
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
    from .data.kitti import read_image
    from .data.pipeline import BadSampleError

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


def save_disp_png(disp: np.ndarray, path: Path) -> None:
    import cv2
    from .run_log import colormap_disparity

    rgb = (colormap_disparity(disp) * 255).astype(np.uint8)
    if not cv2.imwrite(str(path), rgb[..., ::-1]):
        raise PredictError(f"cannot write {path}")


def run(args) -> int:
    import cv2
    import jax
    from tqdm import tqdm

    from .data.pipeline import resize_pyramid
    from .inference import check_size, make_predictor
    from .models import DepthNet

    if args.cam_height <= 0:
        raise PredictError(f"--cam_height {args.cam_height} must be > 0 (metres)")
    if args.load_weights_folder:
        from .checkpoint import load_weights_checked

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

    src = Path(args.image_path).expanduser()
    out_dir = (
        Path(args.out_dir).expanduser() if args.out_dir else (src if src.is_dir() else src.parent)
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    counter = {"skipped": 0, "done": 0}
    bar = tqdm(
        total=count_frames(src) if src.exists() else None,
        disable=args.no_progress,
        desc="predict",
        file=sys.stderr,
    )
    for name, rgb in iter_frames(src, args.skip_bad, counter):
        h0, w0 = rgb.shape[:2]
        if args.intrinsics:
            fx, fy, cx, cy = args.intrinsics
            K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)
        else:
            K0 = intrinsics(h0, w0)
        K = K0 * np.array([[width / w0], [height / h0], [1]], np.float32)
        x = resize_pyramid(rgb, height, width, 1, resize_filter=args.resize_filter)[0]
        out = predictor(x, K=K, cam_height=args.cam_height)
        res = out["dgc"]
        valid = bool(res.valid[0])
        depth = np.asarray(out["depth_metric"] if valid else out["depth"])[0, ..., 0]
        disp = np.asarray(out["disp"])[0, ..., 0]
        disp_full = cv2.resize(disp, (w0, h0), interpolation=cv2.INTER_LINEAR)
        depth_full = cv2.resize(depth, (w0, h0), interpolation=cv2.INTER_LINEAR)
        save_disp_png(disp_full, out_dir / f"{name}_disp.png")
        np.save(out_dir / f"{name}_depth.npy", depth_full.astype(np.float32))
        counter["done"] += 1
        bar.update(1)
        tqdm.write(
            f"frame={name} scale={float(res.scale[0]):.4f} ground_ratio={float(res.ground_ratio[0]):.4f} "
            f"valid={valid} units={'m' if valid else 'relative'}",
            file=sys.stdout,
        )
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
