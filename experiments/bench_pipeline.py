"""Input-pipeline throughput: samples/s at 192x640, frames (0, -1, 1), 4 scales, training augmentation.

    python -m experiments.bench_pipeline [--workers 2 4 8 16] [--batches 20]
        [--data_path KITTI --split eigen_zhou --splits_dir DIR] [--load_depth]

Without ``--data_path`` it generates (once, cached) a synthetic drive at KITTI's native
375x1242 so decoding and resizing cost what they cost on KITTI jpgs. The measuring functions live
in ``dnet_jax.benchmarks.input_pipeline`` (one place); this script keeps its CLI. Prints one
JSON object: samples/s per worker count (threads) and the single-thread CPU milliseconds per sample
(``1000 / cpu_ms_per_sample`` samples/s per core is the ceiling for perfect thread scaling).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from dnet_jax.benchmarks.input_pipeline import cpu_ms_per_sample, loader_samples_per_s
from dnet_jax.data.split_files import read_split
from dnet_jax.data.synthetic_kitti import ensure_dataset
from experiments.datasets import triplets


def measure(ds, batch_size: int, workers: int, batches: int, warmup: int = 2) -> float:
    """Samples per second over ``batches`` batches after ``warmup`` (epochs chained)."""
    return loader_samples_per_s(ds, batch_size, workers, batches, warmup)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[os.cpu_count() or 1])
    ap.add_argument("--batch_size", type=int, default=12)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument(
        "--data_path", default=None, help="KITTI raw root (default: a cached synthetic drive)"
    )
    ap.add_argument("--split", default="eigen_zhou")
    ap.add_argument("--splits_dir", default=None)
    ap.add_argument("--png", action="store_true")
    ap.add_argument("--load_depth", action="store_true", help="also build depth_gt per sample")
    ap.add_argument(
        "--cache",
        default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "dnet_jax_bench_synthetic"),
    )
    a = ap.parse_args(argv)
    if a.data_path is None:
        data = ensure_dataset(a.cache, drives=2, frames=20, height=375, width=1242, seed=0)
        lines, source = None, "synthetic 375x1242 jpg"  # its train split
    else:
        data = Path(a.data_path)
        lines = read_split(a.splits_dir or data / "splits", a.split, "train")
        source = f"KITTI {a.split}"
    ds = triplets(
        data,
        a.height,
        a.width,
        lines,
        is_train=True,
        img_ext=".png" if a.png else ".jpg",
        load_depth=a.load_depth,
        skip_bad=True,
    )
    cpu_ms = cpu_ms_per_sample(ds)
    results = [
        dict(num_workers=w, samples_per_s=round(measure(ds, a.batch_size, w, a.batches), 2))
        for w in a.workers
    ]
    print(
        json.dumps(
            dict(
                height=a.height,
                width=a.width,
                frames=3,
                scales=4,
                batch_size=a.batch_size,
                load_depth=a.load_depth,
                source=source,
                samples=len(ds),
                cpu_count=os.cpu_count(),
                cpu_ms_per_sample=round(cpu_ms, 2),
                results=results,
            )
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
