"""Helpers shared by the training tests (not a test module)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from dnet_jax.config import Config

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


# LLVM's optimisation level for the children's XLA programs. A child runs a few steps at test
# sizes, so compiling is most of its time: on the 2-core AVX2 CPU a cold 2-step 64x192 train run
# took 85 s at XLA's default and 58 s at -O0 (steps 1.0 -> 1.7 s). It changes codegen, not the
# HLO, and the children's checks compare runs that share it, or hold to tolerances above it
# (2e-5 of the loss). The tests in this process keep the default, as users run it.
CHILD_XLA_FLAGS = "--xla_backend_optimization_level=0"


def subprocess_env(**extra) -> dict:
    """This process's environment for a ``python -m dnet_jax.<command>`` child: CPU only, the
    checkout first on ``PYTHONPATH``, ``CHILD_XLA_FLAGS`` before any ``XLA_FLAGS`` given (in
    ``extra``, else this process's), then the rest of ``extra``."""
    pythonpath = str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")
    given = extra.pop("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    xla_flags = f"{CHILD_XLA_FLAGS} {given}".strip()
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": pythonpath, **extra}
    return {**env, "XLA_FLAGS": xla_flags}


def env_with_cache(tmp: Path, **extra) -> dict:
    """Subprocess environment with a persistent XLA compilation cache shared between runs."""
    return subprocess_env(
        JAX_COMPILATION_CACHE_DIR=str(tmp),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        **extra,
    )


def cli_args(**flags) -> list[str]:
    """A command line from keywords, in order: ``name=v`` is ``--name v``, a list or tuple gives
    ``--name v1 v2 ...``, ``True`` a bare ``--name``; ``None`` and ``False`` are left out."""
    out: list[str] = []
    for name, value in flags.items():
        if value is None or value is False:
            continue
        out.append(f"--{name}")
        if value is not True:
            out += [str(v) for v in value] if isinstance(value, (list, tuple)) else [str(value)]
    return out


# A tiny training run: 64x192, batch 2, from scratch, no progress bar.
TINY_TRAIN = {
    "height": 64,
    "width": 192,
    "batch_size": 2,
    "num_workers": 2,
    "no_progress": True,
    "weights_init": "scratch",
}
# The reduced network: posecnn pose, scale 0 only, frames 0 and 1.
POSECNN_S0 = {"pose_model_type": "posecnn", "scales": 0, "frame_ids": (0, 1)}


def tiny_train_args(data, log_dir, *extra: str, module: bool = True, **flags) -> list[str]:
    """``dnet_jax.train``'s command line for a ``TINY_TRAIN`` run on ``data`` logging to
    ``log_dir``; ``flags`` add or override flags (``cli_args``), ``extra`` comes last as given.
    ``module``: prefixed with ``-m dnet_jax.train`` (for ``run_module``); else for ``main(argv)``."""
    args = cli_args(data_path=data, log_dir=log_dir, **{**TINY_TRAIN, **flags}) + list(extra)
    return ["-m", "dnet_jax.train", *args] if module else args


def scratch_config(height: int, width: int, batch_size: int, **overrides) -> Config:
    """The ``Config`` of a from-scratch run (no ImageNet weights) at ``height x width``."""
    return Config(
        height=height, width=width, batch_size=batch_size, weights_init="scratch", **overrides
    )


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
