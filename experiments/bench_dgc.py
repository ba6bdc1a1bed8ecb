"""Latency of DGC scale recovery (``dnet_jax.dgc.dgc_scale``) on the default JAX device (CPU).

    python -m experiments.bench_dgc [--runs 30] [--sizes 375x1242,192x640] [--batch 1]

Prints one JSON object: per size, the median / min / p90 wall time of ``dgc_scale`` over
``--runs`` calls after compilation (inputs already on the device, result blocked on), the time
of the median selection alone, the compile time, and whether the compiled program contains a
sort. The input is a synthetic road scene (ground plane 1.65 m below a KITTI-like camera, a
wall at 40 m, 0.5 % multiplicative depth noise), so the script needs no data.
For scale: the reference PyTorch ScaleRecovery takes about 685 ms at 375x1242 on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time


from dnet_jax.benchmarks.dgc_latency import road_depth
from dnet_jax.benchmarks.timing import timed


def parse_sizes(text: str) -> list[tuple[int, int]]:
    sizes = []
    for item in text.split(","):
        m = re.fullmatch(r"\s*(\d+)x(\d+)\s*", item)
        if not m or int(m.group(1)) < 4 or int(m.group(2)) < 4:
            raise ValueError(
                f"--sizes: expected HxW items (H, W >= 4) separated by commas, got {item!r}"
            )
        sizes.append((int(m.group(1)), int(m.group(2))))
    return sizes


def bench_size(height: int, width: int, batch: int, runs: int) -> dict:
    import jax
    import jax.numpy as jnp

    from dnet_jax import dgc

    depth_np, K = road_depth(height, width, batch=batch)
    depth = jax.device_put(depth_np)
    t0 = time.perf_counter()
    result = jax.block_until_ready(dgc.dgc_scale(depth, K, 1.65))
    compile_s = time.perf_counter() - t0
    hlo = jax.jit(lambda d: dgc.dgc_scale(d, K, 1.65)).lower(depth).compile().as_text()

    # The selection alone (masked_lower_median over the last axis), on frame 0's heights and mask.
    @jax.jit
    def heights_and_mask(d):
        d = d[:1]
        P = jnp.stack(dgc.backproject_planes(d, jnp.linalg.inv(jnp.asarray(K))[None]), -1)
        N = dgc.surface_normals(P)
        return dgc.camera_heights(N, P).reshape(1, -1), dgc.ground_mask(N, P).reshape(1, -1)

    hs, ms = heights_and_mask(depth)
    median = jax.jit(dgc.masked_lower_median)
    jax.block_until_ready(median(hs, ms))

    out = {
        "size": f"{height}x{width}",
        "batch": batch,
        "runs": runs,
        "compile_s": round(compile_s, 2),
    }
    out["dgc_scale"] = timed(lambda: dgc.dgc_scale(depth, K, 1.65), runs, warmup=0)
    out["median_selection_only"] = timed(lambda: median(hs, ms), runs, warmup=0)
    out["hlo_has_sort"] = bool(re.search(r"\bsort\(", hlo))
    out["scale"] = round(float(result.scale[0]), 5)
    out["ground_ratio"] = round(float(result.ground_ratio[0]), 4)
    out["valid"] = bool(result.valid[0])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--runs", type=int, default=30, help="timed calls per size after compiling (>= 1)"
    )
    ap.add_argument("--sizes", default="375x1242,192x640", help="comma-separated HxW list")
    ap.add_argument("--batch", type=int, default=1, help="frames per call (>= 1)")
    args = ap.parse_args(argv)
    try:
        if args.runs < 1:
            raise ValueError(f"--runs must be >= 1, got {args.runs}")
        if args.batch < 1:
            raise ValueError(f"--batch must be >= 1, got {args.batch}")
        sizes = parse_sizes(args.sizes)
    except ValueError as e:
        print(f"bench_dgc: {e}", file=sys.stderr)
        return 2

    import jax

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    results = [bench_size(h, w, args.batch, args.runs) for h, w in sizes]
    report = {
        "benchmark": "dgc_scale latency",
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "load_avg_1min_before": load,
        "load_avg_1min_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "reference_pytorch_ms_375x1242": 685,
        "target_ms": 10,
        "results": results,
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
