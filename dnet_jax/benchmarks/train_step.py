"""``train_step``: samples/s of one jitted optimisation step (forward, loss, backward, Adam) on a
cached batch, with and without the DGC loss, and the compiled memory analysis of each."""

from __future__ import annotations

import statistics

import cv2
import jax
import numpy as np

from dnet_jax.ops.conv import XLA, ConvBackend
from dnet_jax.benchmarks.depth_inference import scratch_config
from dnet_jax.benchmarks.timing import compile_timed, timed
from dnet_jax.benchmarks.xla_analysis import hlo_census, memory_of
from dnet_jax.camera import intrinsics
from dnet_jax.models.networks import Networks
from dnet_jax.training.state import create_state, make_optimizer
from dnet_jax.training.step import compile_train_step, make_mesh, replicate, shard_batch


def synthetic_batch(batch: int, height: int, width: int, frames: int = 3, seed: int = 0) -> dict:
    """A pipeline-shaped batch: smooth random frames, 4-scale pyramids, average KITTI K per scale."""
    rng = np.random.default_rng(seed)
    out = {}
    full = np.empty((batch, frames, height, width, 3), np.float32)
    for b in range(batch):
        for f in range(frames):
            full[b, f] = cv2.resize(
                rng.random((height // 8, width // 8, 3), np.float32), (width, height)
            )
    out["color_aug"] = full
    for s in range(4):
        h, w = height // 2**s, width // 2**s
        out[f"color_{s}"] = np.stack(
            [
                [
                    cv2.resize(full[b, f], (w, h), interpolation=cv2.INTER_AREA)
                    for f in range(frames)
                ]
                for b in range(batch)
            ]
        )
        K = intrinsics(h, w, homogeneous=True)
        out[f"K_{s}"] = np.broadcast_to(K, (batch, 4, 4)).copy()
    out["stereo_T"] = np.broadcast_to(np.eye(4, dtype=np.float32), (batch, 4, 4)).copy()
    return out


class TrainBench:
    """A compiled train step of a scratch config at (height, width, batch) and its state."""

    def __init__(
        self,
        height: int,
        width: int,
        batch: int,
        dgc_loss_weight: float = 0.0,
        precision: str = "f32",
        conv: ConvBackend = XLA,
    ):
        self.cfg = scratch_config(
            height=height,
            width=width,
            batch_size=batch,
            dgc_loss_weight=dgc_loss_weight,
            precision=precision,
        )
        self.nets = Networks(self.cfg.model, conv)
        self.tx = make_optimizer(self.cfg, 1000)
        devices = jax.devices()
        n = max(d for d in range(1, len(devices) + 1) if batch % d == 0)
        self.mesh = make_mesh(devices[:n])
        variables = jax.tree_util.tree_map(np.asarray, self.nets.init(jax.random.PRNGKey(0)))
        self.state = replicate(create_state(variables, self.tx, 0), self.mesh)
        self.fn = compile_train_step(self.cfg, self.nets, self.tx, self.mesh)
        self.key = jax.random.PRNGKey(1)
        self.compiled = None

    def shard(self, batch: dict) -> dict:
        return shard_batch(batch, self.mesh)

    def compile(self, gb: dict) -> float:
        """Compiles the step for the global batch ``gb``; returns the compile time in seconds."""
        self.compiled, seconds = compile_timed(self.fn, self.state, gb, self.key)
        return seconds

    def step(self, gb: dict):
        self.state, self.metrics = self.compiled(self.state, gb, self.key)
        return self.metrics["loss"]


def train_step_bench(
    height: int,
    width: int,
    batch: int,
    repeats: int,
    dgc_weights=(0.0, 0.1),
    precision: str = "f32",
    conv: ConvBackend = XLA,
) -> tuple[dict, TrainBench]:
    """samples/s of the train step on a cached batch, per DGC loss weight, with memory analysis.

    Returns the result and the compiled bench of the first weight (reused by the pipeline section).
    """
    host = synthetic_batch(batch, height, width)
    out = {"height": height, "width": width, "batch": batch, "precision": precision,
           "conv_backend": conv.name, "runs": {}}  # fmt: skip
    first = None
    for w in dgc_weights:
        tb = TrainBench(height, width, batch, w, precision, conv)
        gb = tb.shard(host)
        compile_s = tb.compile(gb)
        t = timed(lambda: tb.step(gb), repeats, warmup=2)
        rec = {
            **t,
            "compile_s": round(compile_s, 2),
            "samples_per_s": round(batch * 1e3 / t["median_ms"], 3),
            "memory": memory_of(tb.compiled),
            "loss": float(tb.step(gb)),
        }
        if "dgc_loss" in tb.metrics:  # 0 while the network sees no ground (e.g. at random init)
            rec["dgc_loss"] = float(tb.metrics["dgc_loss"])
        out["runs"][f"dgc_loss_weight={w:g}"] = rec
        if first is None:
            out["hlo_train_step"] = hlo_census(tb.compiled.as_text())
            first = tb
    return out, first


def alternated_with_peer(bench: TrainBench, gb: dict, peer_step, rounds: int, repeats: int) -> dict:
    """dnet_jax's compiled step and the peer's, alternated round by round on the same load.

    Each round times ``peer_step()`` (the peer's median ms over its own repeats, in its own
    process) and then ``repeats`` steps of ``bench`` on ``gb``. Per round the speedup is the
    peer's median over ours (> 1: dnet_jax faster); ``speedup_median`` is their median. On a
    shared machine the load drifts over minutes, so figures taken at different times can differ
    by more than the effect measured; alternating puts both sides in every stretch of it.
    """
    out = []
    for _ in range(rounds):
        theirs = float(peer_step())
        ours = timed(lambda: bench.step(gb), repeats, warmup=1)
        out.append(
            {
                "peer_median_ms": round(theirs, 3),
                "median_ms": ours["median_ms"],
                "cpu_ms": ours["cpu_ms"],
                "speedup": round(theirs / ours["median_ms"], 3),
            }
        )
    return {
        "rounds": out,
        "repeats": repeats,
        "speedup_median": round(statistics.median(r["speedup"] for r in out), 3),
    }
