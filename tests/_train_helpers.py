"""Helpers shared by the training tests (not a test module)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def random_batch(batch: int, height: int, width: int, frames: int = 3, seed: int = 0) -> dict:
    """A batch with the pipeline's keys: smooth random images, average-KITTI K per scale."""
    import cv2

    rng = np.random.default_rng(seed)
    base = rng.random((batch, frames, height // 8, width // 8, 3)).astype(np.float32)
    full = np.stack(
        [
            np.stack(
                [
                    cv2.resize(base[b, f], (width, height), interpolation=cv2.INTER_LINEAR)
                    for f in range(frames)
                ]
            )
            for b in range(batch)
        ]
    )
    out = {"color_aug": full}
    for s in range(4):
        h, w = height // 2**s, width // 2**s
        out[f"color_{s}"] = np.stack(
            [
                np.stack(
                    [
                        cv2.resize(full[b, f], (w, h), interpolation=cv2.INTER_AREA)
                        for f in range(frames)
                    ]
                )
                for b in range(batch)
            ]
        )
        K = np.array(
            [[0.58 * w, 0, 0.5 * w, 0], [0, 1.92 * h, 0.5 * h, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
            np.float32,
        )
        out[f"K_{s}"] = np.broadcast_to(K, (batch, 4, 4)).copy()
    out["stereo_T"] = np.broadcast_to(np.eye(4, dtype=np.float32), (batch, 4, 4)).copy()
    return out


def grad_capturing(tx):
    """``tx`` whose state also holds the gradients of its last update: ``opt_state[0]``. A test
    reads the gradients the production train step computed, without compiling a second
    (value_and_grad) program for them."""
    import jax
    import jax.numpy as jnp
    import optax

    def init(params):
        return jax.tree_util.tree_map(jnp.zeros_like, params), tx.init(params)

    def update(grads, state, params=None):
        updates, inner = tx.update(grads, state[1], params)
        return updates, (grads, inner)

    return optax.GradientTransformation(init, update)


def env_with_cache(tmp: Path, **extra) -> dict:
    """Subprocess environment with a persistent XLA compilation cache shared between runs."""
    env = dict(os.environ)
    env.update(
        {
            "JAX_COMPILATION_CACHE_DIR": str(tmp),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
            "JAX_PLATFORMS": "cpu",
            "PYTHONPATH": str(REPO) + os.pathsep + env.get("PYTHONPATH", ""),
        }
    )
    env.update(extra)
    return env


def run_module(
    args: list[str], env: dict, timeout: float = 900, cwd=None
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd or REPO,
    )
