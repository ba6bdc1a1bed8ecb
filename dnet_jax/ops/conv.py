"""The networks' 2-D convolution, by XLA (default) or by oneDNN through FFI custom calls.

    y[n, i, j, o] = Σ_{p,q,c} x[n, s_h·i + p − pt, s_w·j + q − pl, c] · w[p, q, c, o]

x (N, H, W, C) NHWC, w (KH, KW, C, O) HWIO, y (N, Ho, Wo, O), zero padding (pt, pb), (pl, pr).
With the ``onednn`` backend a float32 or bfloat16 (x and w of one dtype; bf16 where
:func:`onednn.bf16_supported`) convolution without dilation or groups is three custom calls, whose
VJP is the pair of oneDNN backward primitives:

    x̄ = conv_backward_data(ȳ, w),   w̄[p, q, c, o] = Σ_{n,i,j} x[n, s_h·i + p − pt, …, c] · ȳ[n, i, j, o]

Anything else (mixed or other dtypes, dilation, groups) stays on ``lax.conv_general_dilated``.
The backend is read when a function is traced, so set it (:func:`set_backend`, :func:`backend`)
before the first call of a jitted function that contains convolutions.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dnet_jax.ops import onednn

BACKENDS = ("xla", "onednn")
_DN = ("NHWC", "HWIO", "NHWC")
_state = {"backend": "xla", "threads": None}


def onednn_threads() -> int:
    """OpenMP threads per oneDNN call: ``$DNET_ONEDNN_THREADS`` if set, else the backend's
    setting, else :func:`inference_threads` (the process's cores). XLA runs independent ops of a
    train step on its own threads, one per core, but most of the step is a chain, so a call with
    one thread leaves the other cores idle: on the 2-core AVX2 machine, 2 threads per call made
    the step 1.18× faster than 1 in one process, with less CPU time (``docs/experiments.md``)."""
    threads = os.environ.get("DNET_ONEDNN_THREADS", _state["threads"])
    return inference_threads() if threads is None else int(threads)


WEIGHT_GRAD_FORMS = ("tuned", "nhwc", "blocked", "plain")


def weight_grad_form() -> str:
    """How oneDNN computes w̄: ``$DNET_ONEDNN_WEIGHT_GRAD`` if set, else ``tuned``.

    ``nhwc``: oneDNN's kernel on the NHWC x and ȳ themselves; ``blocked``: on x and ȳ reordered
    to oneDNN's blocked layout; ``plain``: with the HWIO w̄ as the kernel's own output (a GEMM
    kernel); ``tuned``: the first call of each shape times the three and keeps the fastest for
    the process (each shape then sums in one order on every thread). Which wins depends on the
    CPU and the shape: on an AVX2 CPU, ``blocked`` for the large maps, ``plain`` for 6×20 and the
    7×7 stems, and ``nhwc`` for neither (``docs/experiments.md``)."""
    name = os.environ.get("DNET_ONEDNN_WEIGHT_GRAD", "tuned")
    if name not in WEIGHT_GRAD_FORMS:
        raise ValueError(
            f"$DNET_ONEDNN_WEIGHT_GRAD must be one of {WEIGHT_GRAD_FORMS}, got {name!r}"
        )
    return name


def inference_threads() -> int:
    """The cores this process may run on: the threads of one oneDNN call unless set otherwise."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def backend_error(name: str) -> str | None:
    """Why the backend ``name`` cannot be used here (one line), or None."""
    if name not in BACKENDS:
        return f"conv backend must be one of {BACKENDS}, got {name!r}"
    if name == "onednn":
        reason = onednn.unavailable()
        if reason is not None:
            return f"conv backend onednn is unavailable: {reason}"
        try:
            weight_grad_form()
        except ValueError as e:
            return str(e)
        if jax.default_backend() != "cpu":
            return (
                f"conv backend onednn runs on the CPU only; the default backend is "
                f"{jax.default_backend()}"
            )
    return None


def set_backend(name: str, threads: int | None = None) -> None:
    """Selects the convolution backend for functions traced from now on; ``onednn`` must load
    (else ValueError for an unknown name, RuntimeError saying why). ``threads``: OpenMP threads
    per oneDNN call (unchanged when None)."""
    reason = backend_error(name)
    if reason is not None:
        raise (ValueError if name not in BACKENDS else RuntimeError)(reason)
    _state["backend"] = name
    if threads is not None:
        if threads < 1:
            raise ValueError(f"oneDNN threads per call must be >= 1, got {threads}")
        _state["threads"] = int(threads)


def get_backend() -> str:
    return _state["backend"]


@contextlib.contextmanager
def backend(name: str, threads: int | None = None):
    """``with backend("onednn"): ...`` traces convolutions with that backend, then restores."""
    old = dict(_state)
    set_backend(name, threads)
    try:
        yield
    finally:
        _state.update(old)


def _attrs(strides, pads) -> dict:
    (pt, pb), (pl, pr) = pads
    vals = dict(sh=strides[0], sw=strides[1], pt=pt, pb=pb, pl=pl, pr=pr)
    vals["threads"] = onednn_threads()
    return {k: np.int64(v) for k, v in vals.items()}


def _out_hw(h: int, w: int, k: tuple, strides, pads) -> tuple[int, int]:
    (pt, pb), (pl, pr) = pads
    return (h + pt + pb - k[0]) // strides[0] + 1, (w + pl + pr - k[1]) // strides[1] + 1


def _call(target: str, shape, *args, strides, pads, **extra):
    out = jax.ShapeDtypeStruct(tuple(shape), args[0].dtype)
    fn = jax.ffi.ffi_call(target, out, vmap_method="sequential")
    return fn(*args, **_attrs(strides, pads), **{k: np.int64(v) for k, v in extra.items()})


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def onednn_conv2d(x, w, strides: tuple, pads: tuple):
    """oneDNN's y = conv(x, w); (N,H,W,C), (KH,KW,C,O) → (N,Ho,Wo,O), all f32 or all bf16."""
    ho, wo = _out_hw(x.shape[1], x.shape[2], w.shape[:2], strides, pads)
    shape = (x.shape[0], ho, wo, w.shape[3])
    return _call("dnet_onednn_conv_forward", shape, x, w, strides=strides, pads=pads)


def _onednn_fwd(x, w, strides, pads):
    return onednn_conv2d(x, w, strides, pads), (x, w)


def _onednn_bwd(strides, pads, res, y_bar):
    x, w = res
    kw = dict(strides=strides, pads=pads)
    x_bar = _call("dnet_onednn_conv_backward_data", x.shape, y_bar, w, **kw)
    form = WEIGHT_GRAD_FORMS.index(weight_grad_form())
    w_bar = _call("dnet_onednn_conv_backward_weights", w.shape, x, y_bar, **kw, weight_grad=form)
    return x_bar, w_bar


onednn_conv2d.defvjp(_onednn_fwd, _onednn_bwd)


def _explicit_pads(x, w, strides, padding) -> tuple:
    if isinstance(padding, str):
        padding = lax.padtype_to_pads(x.shape[1:3], w.shape[:2], strides, padding)
    return tuple((int(lo), int(hi)) for lo, hi in padding)


def _onednn_dtype(x_dtype, w_dtype) -> bool:
    if x_dtype != w_dtype:
        return False
    return x_dtype == jnp.float32 or (x_dtype == jnp.bfloat16 and onednn.bf16_supported())


def conv2d(x, w, strides: Sequence[int], padding) -> jnp.ndarray:
    """NHWC × HWIO → NHWC convolution by the current backend; ``padding`` as for lax."""
    strides = tuple(int(s) for s in strides)
    if get_backend() == "onednn" and _onednn_dtype(x.dtype, w.dtype):
        return onednn_conv2d(x, w, strides, _explicit_pads(x, w, strides, padding))
    return lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=_DN)


def conv_general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count: int = 1,
    batch_group_count: int = 1,
    precision=None,
    preferred_element_type=None,
):
    """``lax.conv_general_dilated``'s signature (``nn.Conv(conv_general_dilated=...)``): the 2-D
    NHWC/HWIO cases without dilation or groups go to :func:`conv2d`, the rest to lax."""
    plain = (
        lhs.ndim == 4
        and all(d == 1 for d in (lhs_dilation or (1, 1)))
        and all(d == 1 for d in (rhs_dilation or (1, 1)))
        and feature_group_count == 1
        and batch_group_count == 1
        and preferred_element_type is None
        and lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
        == lax.conv_dimension_numbers(lhs.shape, rhs.shape, _DN)
    )
    if plain and get_backend() == "onednn":
        return conv2d(lhs, rhs, window_strides, padding)
    return lax.conv_general_dilated(
        lhs,
        rhs,
        window_strides,
        padding,
        lhs_dilation,
        rhs_dilation,
        dimension_numbers,
        feature_group_count,
        batch_group_count,
        precision,
        preferred_element_type,
    )
