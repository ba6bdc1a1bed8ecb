"""``predict_video``: frames/s of ``inference.video.predict_sequence`` (network, robust DGC, the
scale filter, resizing and every output written) on a synthetic 375×1242 mp4, and the per-batch
split of encoder, decoder (network − encoder) and DGC."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import jax
import numpy as np

from dnet_jax import dgc
from dnet_jax.ops.conv import XLA, ConvBackend
from dnet_jax.benchmarks.depth_inference import depth_model, depth_variables, encoder_features
from dnet_jax.benchmarks.timing import timed
from dnet_jax.camera import intrinsics
from dnet_jax.inference import video
from dnet_jax.inference.files import iter_frames
from dnet_jax.inference.predictor import make_predictor
from dnet_jax.camera import KITTI_CAMERA_HEIGHT

VIDEO_HW = (375, 1242)


def write_moving_video(path: Path, frames: int, seed: int = 0) -> None:
    """A ``frames``-frame 10 fps mp4 at ``VIDEO_HW``: smooth noise rolled 4 px right per frame."""
    h0, w0 = VIDEO_HW
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (24, 80, 3), dtype=np.uint8), (w0, h0))
    out = video.VideoOut(path, 10.0)
    for i in range(frames):
        out.write(np.roll(base, 4 * i, axis=1))
    out.close()


def predict_throughput(
    height: int, width: int, batch: int, frames: int, repeats: int, conv: ConvBackend = XLA
) -> dict:
    """``predict`` on a video: frames/s of ``video.predict_sequence`` on a ``frames``-frame
    375×1242 mp4 at network size (height, width), and the per-batch split in ms."""
    _, variables = depth_model()
    pred = make_predictor(
        {"depth": depth_variables(variables), "meta": {"num_layers": 18, "dcp": True}},
        conv_backend=conv,
    )
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in.mp4"
        write_moving_video(src, frames)
        items = list(iter_frames(src, False, {"skipped": 0}))

        def depth_fn(x):
            o = pred(x)
            return o["disp"], o["depth"]

        def run(out):
            out.mkdir()
            return video.predict_sequence(
                items,
                depth_fn,
                intrinsics,
                out,
                height=height,
                width=width,
                batch_size=batch,
                dgc_method="robust",
                video_path=out / "out.mp4",
            )

        run(Path(tmp) / "warm")  # compiles
        t0 = time.perf_counter()
        run(Path(tmp) / "timed")
        wall = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    x = jax.device_put(rng.uniform(size=(batch, height, width, 3)).astype(np.float32))
    v = pred.variables
    enc = jax.jit(lambda v, x: encoder_features(pred.net, v, x))

    def net(x):  # the predictor's own compiled program (the weights an argument, not constants)
        return pred._relative(v, x)

    K = np.stack([intrinsics(height, width)] * batch)
    depth = jax.block_until_ready(net(x)[1])
    t_enc = timed(lambda: enc(v, x), repeats)["median_ms"]
    t_net = timed(lambda: net(x), repeats)["median_ms"]
    t_dgc = timed(lambda: dgc.dgc_scale(depth, K, KITTI_CAMERA_HEIGHT, method="robust"), repeats)[
        "median_ms"
    ]
    return {
        "input": f"{len(items)} frames of {VIDEO_HW[0]}x{VIDEO_HW[1]} mp4",
        "network": f"{height}x{width}, batch {batch}",
        "dgc_method": "robust",
        "frames_per_s": round(len(items) / wall, 2),
        "per_batch_ms": {
            "encoder": t_enc,
            "decoder": round(t_net - t_enc, 3),
            "dgc": t_dgc,
            "rest (resize, scale filter, writing)": round(
                wall * 1e3 * batch / len(items) - t_net - t_dgc, 1
            ),
        },
    }
