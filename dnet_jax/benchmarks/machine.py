"""The machine a run measures (``machine``) and its f32 matmul rate (``matmul_peak``)."""

from __future__ import annotations

import os
import platform

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.benchmarks.timing import compile_timed, timed


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


SIMD_FLAGS = ("fma", "avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")


def cpu_simd(cpuinfo: str = "/proc/cpuinfo") -> list[str]:
    """Which of :data:`SIMD_FLAGS` the CPU reports (its first ``flags`` line), in that order.
    oneDNN's kernels, and so ``--conv_backend onednn``'s speed and bf16, depend on them; the
    same model name can come with or without AVX-512 under a hypervisor. [] where unknown."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return [flag for flag in SIMD_FLAGS if flag in have]
    except OSError:
        pass
    return []


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages, to 2 decimals."""
    return [round(v, 2) for v in os.getloadavg()]


def allocator_env() -> dict:
    """The environment variables that change the host allocator (glibc's ``MALLOC_*``,
    ``GLIBC_TUNABLES``, ``LD_PRELOAD``) as set. They move the train step's time on CPU (see the
    README's speed section), and the peer's subprocess inherits them."""
    return {
        k: v
        for k, v in sorted(os.environ.items())
        if k.startswith("MALLOC_") or k in ("GLIBC_TUNABLES", "LD_PRELOAD")
    }


def machine_info() -> dict:
    """Backend, device kind and count, jax version, CPU model and SIMD flags (``cpu_simd``),
    cores, XLA_FLAGS, the host allocator's variables as set (``allocator_env``), load average."""
    d = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device_kind": d.device_kind,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "cpu": cpu_model(),
        "cpu_simd": cpu_simd(),
        "cores": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "allocator_env": allocator_env(),
        "load_average_before": load_average(),
    }


def matmul_peak(n: int = 2048, repeats: int = 10) -> dict:
    """f32 (n×n)@(n×n) GFLOP/s = 2n³ / t; ``peak_gflops`` from the fastest call."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((n, n)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((n, n)), jnp.float32)
    f, _ = compile_timed(jax.jit(jnp.matmul), a, b)
    t = timed(lambda: f(a, b), repeats)
    flops = 2.0 * n**3
    return {
        "n": n,
        "peak_gflops": round(flops / t["min_ms"] / 1e6, 1),
        "median_gflops": round(flops / t["median_ms"] / 1e6, 1),
        **t,
    }
