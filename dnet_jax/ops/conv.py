"""The networks' 2-D convolution, by XLA (default) or by oneDNN through FFI custom calls.

    y[n, i, j, o] = Σ_{p,q,c} x[n, s_h·i + p − pt, s_w·j + q − pl, c] · w[p, q, c, o]

x (N, H, W, C) NHWC, w (KH, KW, C, O) HWIO, y (N, Ho, Wo, O), zero padding (pt, pb), (pl, pr).
Which library computes it is a :class:`ConvBackend`, an explicit, hashable setting that the
networks take as a module field (``ResnetEncoder(conv=ConvBackend("onednn"))``, as flax's ResNet
takes ``conv: ModuleDef``); nothing is process-wide. With the ``onednn`` backend a float32 or
bfloat16 (x and w of one dtype; bf16 where :func:`onednn.bf16_supported`) convolution without
dilation or groups is three custom calls, whose VJP is the pair of oneDNN backward primitives:

    x̄ = conv_backward_data(ȳ, w),   w̄[p, q, c, o] = Σ_{n,i,j} x[n, s_h·i + p − pt, …, c] · ȳ[n, i, j, o]

Anything else (mixed or other dtypes, dilation, groups) stays on ``lax.conv_general_dilated``.
The commands turn ``--conv_backend`` into a backend with :func:`parse_backend`, reading the
environment (``$DNET_ONEDNN_THREADS``, ``$DNET_ONEDNN_WEIGHT_GRAD``) once, there.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dnet_jax.ops import onednn

__all__ = ["BACKENDS", "WEIGHT_GRAD_FORMS", "ConvBackend", "XLA", "parse_backend",
           "inference_threads", "onednn_conv2d"]  # fmt: skip

BACKENDS = ("xla", "onednn")
WEIGHT_GRAD_FORMS = ("tuned", "nhwc", "blocked", "plain")
_DN = ("NHWC", "HWIO", "NHWC")


def inference_threads() -> int:
    """The cores this process may run on: the threads of one oneDNN call unless set otherwise."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


@dataclasses.dataclass(frozen=True)
class ConvBackend:
    """Which library computes the networks' convolutions (frozen, so a module field and a jit
    static argument).

    ``name``: ``xla`` or ``onednn``. ``threads``: OpenMP threads per oneDNN call; None gives
    :func:`inference_threads`. XLA runs independent ops of a train step on its own threads, one
    per core, but most of the step is a chain, so one thread per call leaves the other cores idle
    (``docs/experiments.md`` measures 1 against 2). ``weight_grad``: how oneDNN computes w̄:
    ``nhwc``, its kernel on the NHWC x and ȳ themselves; ``blocked``, on x and ȳ reordered to
    its blocked layout; ``plain``, with the HWIO w̄ as the kernel's own output (a GEMM kernel);
    ``tuned``, the first call of each shape times the three and keeps the fastest for the process
    (each shape then sums in one order on every thread). Which wins depends on the CPU and the
    shape (``docs/experiments.md``). A bad field is a ValueError naming it.
    """

    name: str = "xla"
    threads: int | None = None
    weight_grad: str = "tuned"

    def __post_init__(self):
        if self.name not in BACKENDS:
            raise ValueError(f"conv backend must be one of {BACKENDS}, got {self.name!r}")
        if self.threads is not None and (
            isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 1
        ):
            raise ValueError(
                f"oneDNN threads per call must be an integer >= 1, got {self.threads!r}"
            )
        if self.weight_grad not in WEIGHT_GRAD_FORMS:
            raise ValueError(
                f"oneDNN weight-gradient form must be one of {WEIGHT_GRAD_FORMS}, "
                f"got {self.weight_grad!r}"
            )

    @property
    def onednn(self) -> bool:
        return self.name == "onednn"

    def unavailable(self) -> str | None:
        """Why this backend cannot run here (one line), or None."""
        if not self.onednn:
            return None
        reason = onednn.unavailable()
        if reason is not None:
            return f"conv backend onednn is unavailable: {reason}"
        if jax.default_backend() != "cpu":
            return (
                f"conv backend onednn runs on the CPU only; the default backend is "
                f"{jax.default_backend()}"
            )
        return None

    def conv2d(self, x, w, strides: Sequence[int], padding) -> jnp.ndarray:
        """NHWC × HWIO → NHWC convolution by this backend; ``padding`` as for lax."""
        strides = tuple(int(s) for s in strides)
        if self.onednn and _onednn_dtype(x.dtype, w.dtype):
            pads = _explicit_pads(x, w, strides, padding)
            threads = inference_threads() if self.threads is None else self.threads
            form = WEIGHT_GRAD_FORMS.index(self.weight_grad)
            return onednn_conv2d(x, w, strides, pads, threads, form)
        return lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=_DN)

    def conv_general_dilated(
        self,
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
        """``lax.conv_general_dilated``'s signature (``nn.Conv(conv_general_dilated=...)``): the
        2-D NHWC/HWIO cases without dilation or groups go to :meth:`conv2d`, the rest to lax."""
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
        if plain and self.onednn:
            return self.conv2d(lhs, rhs, window_strides, padding)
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


XLA = ConvBackend()


def parse_backend(
    value: str | ConvBackend, environ: Mapping[str, str] | None = None
) -> ConvBackend:
    """``--conv_backend`` (a name) or an API's ``conv_backend=`` (a name or a backend) as a
    :class:`ConvBackend` that runs here; ValueError (one line) saying why not. The commands pass
    ``environ=os.environ`` when they parse their flags: ``$DNET_ONEDNN_THREADS`` and
    ``$DNET_ONEDNN_WEIGHT_GRAD`` then set ``threads`` and ``weight_grad`` of a oneDNN backend."""
    if isinstance(value, ConvBackend):
        backend = value
    else:
        fields = {}
        if environ is not None and value == "onednn":
            threads = environ.get("DNET_ONEDNN_THREADS")
            if threads is not None:
                try:
                    fields["threads"] = int(threads)
                except ValueError:
                    raise ValueError(
                        f"$DNET_ONEDNN_THREADS must be an integer >= 1, got {threads!r}"
                    ) from None
            form = environ.get("DNET_ONEDNN_WEIGHT_GRAD")
            if form is not None:
                if form not in WEIGHT_GRAD_FORMS:
                    raise ValueError(
                        f"$DNET_ONEDNN_WEIGHT_GRAD must be one of {WEIGHT_GRAD_FORMS}, got {form!r}"
                    )
                fields["weight_grad"] = form
        if not isinstance(value, str):
            raise ValueError(f"conv backend must be one of {BACKENDS}, got {value!r}")
        backend = ConvBackend(value, **fields)
    reason = backend.unavailable()
    if reason is not None:
        raise ValueError(reason)
    return backend


def _attrs(strides, pads, threads) -> dict:
    (pt, pb), (pl, pr) = pads
    vals = dict(sh=strides[0], sw=strides[1], pt=pt, pb=pb, pl=pl, pr=pr, threads=threads)
    return {k: np.int64(v) for k, v in vals.items()}


def _out_hw(h: int, w: int, k: tuple, strides, pads) -> tuple[int, int]:
    (pt, pb), (pl, pr) = pads
    return (h + pt + pb - k[0]) // strides[0] + 1, (w + pl + pr - k[1]) // strides[1] + 1


def _call(target: str, shape, *args, strides, pads, threads, **extra):
    out = jax.ShapeDtypeStruct(tuple(shape), args[0].dtype)
    fn = jax.ffi.ffi_call(target, out, vmap_method="sequential")
    attrs = _attrs(strides, pads, threads)
    return fn(*args, **attrs, **{k: np.int64(v) for k, v in extra.items()})


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def onednn_conv2d(x, w, strides: tuple, pads: tuple, threads: int, weight_grad: int):
    """oneDNN's y = conv(x, w); (N,H,W,C), (KH,KW,C,O) → (N,Ho,Wo,O), all f32 or all bf16.
    ``threads`` per call; ``weight_grad`` the index of the w̄ form in :data:`WEIGHT_GRAD_FORMS`."""
    ho, wo = _out_hw(x.shape[1], x.shape[2], w.shape[:2], strides, pads)
    shape = (x.shape[0], ho, wo, w.shape[3])
    return _call("dnet_onednn_conv_forward", shape, x, w, strides=strides, pads=pads,
                 threads=threads)  # fmt: skip


def _onednn_fwd(x, w, strides, pads, threads, weight_grad):
    return onednn_conv2d(x, w, strides, pads, threads, weight_grad), (x, w)


def _onednn_bwd(strides, pads, threads, weight_grad, res, y_bar):
    x, w = res
    kw = dict(strides=strides, pads=pads, threads=threads)
    x_bar = _call("dnet_onednn_conv_backward_data", x.shape, y_bar, w, **kw)
    w_bar = _call("dnet_onednn_conv_backward_weights", w.shape, x, y_bar, **kw,
                  weight_grad=weight_grad)  # fmt: skip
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
