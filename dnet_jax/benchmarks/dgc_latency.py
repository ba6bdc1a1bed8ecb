"""``dgc`` / ``dgc_robust``: latency of ``dgc.dgc_scale`` (batch 1) on a closed-form road scene,
and the scale each method recovers on a pitched, rolled, walled and noisy one."""

from __future__ import annotations

import time

import jax
import numpy as np

from dnet_jax import dgc
from dnet_jax.benchmarks.timing import timed
from dnet_jax.camera import intrinsics
from dnet_jax.data import planar_scene
from dnet_jax.camera import KITTI_CAMERA_HEIGHT


def road_depth(height: int, width: int, seed: int = 0, batch: int = 1):
    """KITTI-like K at (height, width) and ``batch`` noisy depth maps (B, H, W): ground 1.65 m
    below the camera, a wall at 40 m, multiplicative noise N(1, 0.005)."""
    K = intrinsics(height, width)
    v = np.arange(height, dtype=np.float64)[:, None] * np.ones((1, width))
    ray = (v - K[1, 2]) / K[1, 1]
    depth = np.minimum(np.where(ray > 0, KITTI_CAMERA_HEIGHT / np.maximum(ray, 1e-9), np.inf), 40.0)
    noise = np.random.default_rng(seed).normal(1.0, 0.005, (batch, height, width))
    return (depth[None] * noise).astype(np.float32), K


def dgc_latency(sizes, repeats: int, method: str = "paper") -> dict:
    """``dgc.dgc_scale(method=…)`` latency (batch 1) per size on ``road_depth`` (the recovered
    scale should be ≈ 1), and the scale each method recovers on a harder closed-form scene
    (``data.planar_scene``: pitch 2°, roll 1.5°, walls 3 m either side, 1 % depth noise)."""
    out = {}
    for h, w in sizes:
        d, K = road_depth(h, w)
        d = jax.device_put(d)
        t0 = time.perf_counter()
        r = jax.block_until_ready(dgc.dgc_scale(d, K, KITTI_CAMERA_HEIGHT, method=method))
        compile_s = time.perf_counter() - t0
        hard = planar_scene.render(
            K.astype(np.float64), (h, w), KITTI_CAMERA_HEIGHT, 2.0, 1.5, (3.0, 3.0)
        )
        hard_d = planar_scene.noisy(hard.depth, 0.01, 0).astype(np.float32)[None]
        rh = dgc.dgc_scale(hard_d, K, KITTI_CAMERA_HEIGHT, method=method)
        rec = {
            "compile_s": round(compile_s, 2),
            **timed(lambda: dgc.dgc_scale(d, K, KITTI_CAMERA_HEIGHT, method=method), repeats),
            "scale": round(float(r.scale[0]), 5),
            "ground_ratio": round(float(r.ground_ratio[0]), 4),
            "tilted_walls_noise": {
                "scale": round(float(rh.scale[0]), 5),
                "valid": bool(rh.valid[0]),
                "true_ground_ratio": round(hard.ground_ratio, 4),
            },
        }
        out[f"{h}x{w}"] = rec
    return out
