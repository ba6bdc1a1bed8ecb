"""Builds and loads the oneDNN convolution handlers (``onednn_conv.cc``) as XLA FFI targets.

The extension is compiled on first use with the host's C++ compiler against the oneDNN that
``pip install "dnet_jax[onednn]"`` puts under ``sys.prefix`` (``include/oneapi/dnnl``,
``lib/libdnnl.so``) and jaxlib's FFI headers, into ``$DNET_JAX_CACHE`` (default
``~/.cache/dnet_jax``), keyed by the source's hash. :func:`unavailable` says why it cannot be
used, in one line, or returns None.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax

SOURCE = Path(__file__).with_name("onednn_conv.cc")
TARGETS = {
    "dnet_onednn_conv_forward": "DnetConvForward",
    "dnet_onednn_conv_backward_data": "DnetConvBackwardData",
    "dnet_onednn_conv_backward_weights": "DnetConvBackwardWeights",
}


def _prefix() -> Path:
    return Path(sys.prefix)


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def _missing() -> str | None:
    if not (_prefix() / "include" / "oneapi" / "dnnl" / "dnnl.hpp").exists():
        return f"no oneDNN headers under {_prefix() / 'include'}: pip install 'dnet_jax[onednn]'"
    if not (_prefix() / "lib" / "libdnnl.so").exists():
        return f"no libdnnl.so under {_prefix() / 'lib'}: pip install 'dnet_jax[onednn]'"
    if _compiler() is None:
        return "no C++ compiler (g++ or $CXX) to build the oneDNN convolutions"
    return None


def _build() -> Path:
    digest = hashlib.sha256(SOURCE.read_bytes() + str(_prefix()).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("DNET_JAX_CACHE", Path.home() / ".cache" / "dnet_jax"))
    lib = cache / f"onednn_conv-{digest}.so"
    if lib.exists():
        return lib
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
    os.close(fd)
    libdir = _prefix() / "lib"
    cmd = [
        _compiler(), "-O2", "-std=c++17", "-fopenmp", "-shared", "-fPIC", str(SOURCE),
        f"-I{_prefix() / 'include'}", f"-I{jax.ffi.include_dir()}", f"-L{libdir}", "-ldnnl",
        f"-Wl,-rpath,{libdir}", "-o", tmp,
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        os.unlink(tmp)
        lines = done.stderr.strip().splitlines() or ["(no output)"]
        first = next((ln for ln in lines if "error" in ln), lines[0])
        raise RuntimeError(f"building {SOURCE.name} failed: {first}")
    os.replace(tmp, lib)  # atomic: concurrent builders leave one complete file
    return lib


@functools.cache
def _load() -> tuple[str | None, bool]:
    """(why the handlers are not registered or None, whether oneDNN makes bf16 convolutions)."""
    reason = _missing()
    if reason is not None:
        return reason, False
    try:
        lib = ctypes.cdll.LoadLibrary(str(_build()))
    except (RuntimeError, OSError) as e:
        return str(e), False
    for target, symbol in TARGETS.items():
        capsule = jax.ffi.pycapsule(getattr(lib, symbol))
        jax.ffi.register_ffi_target(target, capsule, platform="cpu")
    return None, bool(lib.DnetBf16Supported())


def unavailable() -> str | None:
    """None when the oneDNN convolutions are registered, else why not (one line)."""
    return _load()[0]


def bf16_supported() -> bool:
    """Whether the registered handlers take bfloat16 on this CPU (oneDNN builds a bf16 kernel
    where the ISA has one: AVX-512 BF16 natively, AVX-512 by emulation, AMX)."""
    return _load()[1]
