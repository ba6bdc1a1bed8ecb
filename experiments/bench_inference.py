"""Depth-network inference benchmark on the current JAX backend (CPU by default).

Prints one JSON object:

* ``latency_ms[B]``: median (and min) wall time of the compiled DepthNet forward pass (all four
  disparities) at ``--height``x``--width`` for each batch size B, after compilation and warm-up;
* ``flops_per_image``: XLA's cost analysis of the compiled batch-1 executable
  (``jax.jit(f).lower(...).compile().cost_analysis()['flops']``);
* ``achieved_gflops[B]``: flops_per_image · B / median latency;
* ``matmul_peak_gflops``: a measured f32 ``(n×n)@(n×n)`` matmul rate in the same process (the better
  of a run before and one after the network), and
  ``fraction_of_peak``, the batch-1 rate divided by it;
* ``cpu_ms[B]``: median process CPU time per call (all threads). On a machine shared with other
  jobs wall time inflates; cpu_ms / cores is then the better estimate of the unloaded latency;
* the machine (CPU model, cores, load average) and ``XLA_FLAGS``, so numbers can be compared.

Usage: ``python -m experiments.bench_inference [--load_weights_folder DIR] [--batches 1 8]``.
Random weights are used when no folder is given (latency does not depend on the values).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.benchmarks.machine import cpu_model, matmul_peak
from dnet_jax.benchmarks.timing import timed
from dnet_jax.benchmarks.xla_analysis import flops_of

REFERENCE_PYTORCH_MS = (
    224.0  # reference PyTorch DNet, batch 1, 192x640, this 2-core CPU (measured 2026-12-13)
)
TARGET_MS = 93.0


def matmul_peak_gflops(n: int = 2048, repeats: int = 10) -> float:
    """Best f32 (n×n)@(n×n) rate over ``repeats`` runs, GFLOP/s (``machine.matmul_peak``)."""
    return matmul_peak(n, repeats)["peak_gflops"]


def depth_variables(args):
    from dnet_jax.models import DepthNet

    if args.load_weights_folder:
        from dnet_jax.weights.store import load_weights

        w = load_weights(args.load_weights_folder)
        return w["depth"], DepthNet(w["meta"]["num_layers"], w["meta"]["dcp"])
    net = DepthNet(args.num_layers, not args.baseline)
    x = jnp.zeros((1, 64, 64, 3), jnp.float32)
    return jax.jit(lambda k: net.init(k, x, False))(jax.random.PRNGKey(0)), net


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--num_layers", type=int, default=18)
    ap.add_argument("--baseline", action="store_true", help="Monodepth2 decoder instead of DCP")
    ap.add_argument("--load_weights_folder", default="")
    args = ap.parse_args(argv)

    peak_before = matmul_peak_gflops()
    variables, net = depth_variables(args)
    forward = jax.jit(lambda v, x: net.apply(v, x, False)[0])
    result = {
        "backend": jax.default_backend(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "height": args.height,
        "width": args.width,
        "model": f"ResNet-{net.num_layers} {'DCP' if net.dcp else 'baseline'}",
        "latency_ms": {},
        "min_ms": {},
        "cpu_ms": {},
        "ms_per_image": {},
        "achieved_gflops": {},
        "compile_s": {},
    }
    rng = np.random.default_rng(0)
    for b in args.batches:
        x = jnp.asarray(rng.uniform(size=(b, args.height, args.width, 3)), jnp.float32)
        t0 = time.perf_counter()
        compiled = forward.lower(variables, x).compile()
        result["compile_s"][b] = round(time.perf_counter() - t0, 2)
        if b == args.batches[0]:
            result["flops_per_image"] = flops_of(compiled) / b
        t = timed(lambda: compiled(variables, x), repeats=max(3, args.repeats // b))
        med = t["median_ms"] / 1e3
        result["cpu_ms"][b] = round(t["cpu_ms"], 2)
        result["latency_ms"][b] = round(med * 1e3, 2)
        result["min_ms"][b] = round(t["min_ms"], 2)
        result["ms_per_image"][b] = round(med * 1e3 / b, 2)
        result["achieved_gflops"][b] = round(result["flops_per_image"] * b / med / 1e9, 1)
    peak = max(peak_before, matmul_peak_gflops())  # before and after: the less disturbed of the two
    result["matmul_peak_gflops"] = round(peak, 1)
    first = args.batches[0]
    result["fraction_of_peak"] = round(result["achieved_gflops"][first] / peak, 3)
    result["reference_pytorch_ms_b1"] = REFERENCE_PYTORCH_MS
    result["target_ms_b1"] = TARGET_MS
    result["load_average"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
