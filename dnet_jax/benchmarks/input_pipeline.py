"""``input_pipeline``: samples/s of ``data.pipeline.Loader`` over KITTI-layout jpgs at KITTI's
native 375×1242 (a cached synthetic drive), and the train step fed by that loader against the
same step on a cached batch (``loaded_over_cached``)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from dnet_jax.benchmarks.timing import timed
from dnet_jax.benchmarks.train_step import TrainBench
from dnet_jax.data.kitti import KITTIRAWDataset
from dnet_jax.data.pipeline import Loader
from dnet_jax.data.split_files import read_split
from dnet_jax.data.synthetic_kitti import ensure_dataset

NATIVE_HW = (375, 1242)
# The samples a train step consumes: frames t, t−1, t+1, 4 scales, training augmentation.
TRAIN_SAMPLES = {"frame_ids": (0, -1, 1), "num_scales": 4, "is_train": True, "load_depth": False}


def pipeline_dataset(height: int, width: int, cache: str, native=NATIVE_HW, frames: int = 8):
    """KITTIRAWDataset (training augmentation, frames 0 −1 1, 4 scales) over a cached synthetic drive
    rendered at KITTI's native ``native`` size as jpgs (so decoding and resizing cost what KITTI's do)."""
    root = ensure_dataset(cache, drives=2, frames=frames, height=native[0], width=native[1], seed=0)
    lines = read_split(Path(root) / "splits", "synthetic", "train")
    return KITTIRAWDataset(
        root, lines, height, width, img_ext=".jpg", skip_bad=True, **TRAIN_SAMPLES
    )


def loader_batches(ds, batch: int, workers: int):
    """Endless batches of a shuffled ``Loader`` over ``ds`` (epochs chained)."""
    loader = Loader(
        ds, batch, shuffle=True, seed=0, num_workers=workers, prefetch=max(2, workers // 2)
    )
    epoch = 0
    while True:
        loader.set_epoch(epoch)
        yield from loader
        epoch += 1


def loader_samples_per_s(ds, batch: int, workers: int, batches: int, warmup: int = 2) -> float:
    """Samples per second of the loader over ``batches`` batches after ``warmup`` batches."""
    it = loader_batches(ds, batch, workers)
    for _ in range(warmup):
        next(it)
    t = time.perf_counter()
    n = sum(len(next(it)["index"]) for _ in range(batches))
    return n / (time.perf_counter() - t)


def cpu_ms_per_sample(ds, n: int = 24) -> float:
    """Single-thread CPU milliseconds per sample (robust to other load on the machine)."""
    t = time.process_time()
    for i in range(n):
        ds.__getitem__(i % len(ds), np.random.default_rng(i))
    return 1000 * (time.process_time() - t) / n


def input_pipeline(
    ds, batch: int, workers: int, batches: int, train: TrainBench | None, steps: int
) -> dict:
    """Loader samples/s alone, and train-step time fed by the loader vs on a cached batch."""
    out = {
        "num_workers": workers,
        "batch": batch,
        "samples": len(ds),
        "batches": batches,
        "source": f"synthetic KITTI-layout jpg {NATIVE_HW[0]}x{NATIVE_HW[1]}",
        "samples_per_s": round(loader_samples_per_s(ds, batch, workers, batches), 2),
        "cpu_ms_per_sample": round(cpu_ms_per_sample(ds, 8), 2),
    }
    if train is None:
        return out
    it = loader_batches(ds, batch, workers)
    cached = train.shard(next(it))
    if train.compiled is None:
        train.compile(cached)
    t_cached = timed(lambda: train.step(cached), steps, warmup=1)

    def loaded():
        return train.step(train.shard(next(it)))

    t_loaded = timed(loaded, steps, warmup=1)
    out.update(
        {
            "train_step_cached_ms": t_cached["median_ms"],
            "train_step_loaded_ms": t_loaded["median_ms"],
            "loaded_over_cached": round(t_loaded["median_ms"] / t_cached["median_ms"], 3),
            "train_steps": steps,
        }
    )
    return out
