"""3x3 convolutions with reflection padding, in the forms XLA:CPU runs fast, each beside its reference.

    reflect_conv3x3(x, k)            = conv3x3_VALID(reflect_pad1(x), k)
    upsampled_reflect_conv3x3(x, k)  = conv3x3_VALID(reflect_pad1(up2(x)), k)

The fast forms compute the same numbers: 1-channel outputs as a C x T matmul followed by shifted tap
sums (:func:`shifted_tap_sum`, with its backward written out), the upsampled form polyphase (four
2x2 convolutions at low resolution, 4/9 of the multiply-adds). The ``*_reference`` forms are the
obvious ``jnp``/``lax`` code; ``tests/ops/test_reflect_conv.py`` checks that the two agree in value
and gradient. The DCP decoder (``models/depth_decoder.py``) uses the fast forms.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dnet_jax.layers import reflect_pad1, upsample_nearest2x
from dnet_jax.ops.conv import XLA, ConvBackend
from dnet_jax.ops.cotangent import materialize_cotangent

__all__ = [
    "reflect_conv3x3",
    "upsampled_reflect_conv3x3",
    "reflect_conv3x3_reference",
    "upsampled_reflect_conv3x3_reference",
    "conv3x3_by_taps",
    "shifted_tap_sum",
]


def reflect_conv3x3_reference(x: jnp.ndarray, k: jnp.ndarray) -> jnp.ndarray:
    """The plain form of :func:`reflect_conv3x3`: ``lax.conv`` of the reflection-padded map;
    (B,H,W,C), (3,3,C,O) → (B,H,W,O)."""
    return jax.lax.conv_general_dilated(
        reflect_pad1(x), k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def upsampled_reflect_conv3x3_reference(x: jnp.ndarray, k: jnp.ndarray) -> jnp.ndarray:
    """The plain form of :func:`upsampled_reflect_conv3x3`: nearest ×2, then
    :func:`reflect_conv3x3_reference`; (B,H,W,C), (3,3,C,O) → (B,2H,2W,O)."""
    return reflect_conv3x3_reference(upsample_nearest2x(x), k)


def _tap_sum(x, w, taps, h: int, wd: int) -> jnp.ndarray:
    z = jnp.einsum("bhwc,ct->bhwt", x, w)
    out = {}
    for t, (g, du, dv) in enumerate(taps):
        s = z[:, du : du + h, dv : dv + wd, t]
        out[g] = s if g not in out else out[g] + s
    return jnp.stack([out[g] for g in sorted(out)])


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def shifted_tap_sum(x, w, taps, h: int, wd: int) -> jnp.ndarray:
    """Y_g[b, i, j] = Σ_{t ∈ g} z[b, i + du_t, j + dv_t, t],  z = x · w  (one dense matmul).

    x (B, Hp, Wp, C), w (C, T), ``taps`` T triples (g_t, du_t, dv_t) → Y (G, B, h, wd). A
    convolution with one output channel, as nine (or, per output phase, four) shifted taps of a
    C × T matmul: XLA:CPU runs this far faster than its convolution when the output is 1 channel.

    Backward, with Z̄_t = ȳ_{g_t} shifted to (du_t, dv_t) in an (Hp, Wp) frame of zeros, (T,B,Hp,Wp):

        w̄[c, t] = Σ_{b,p} Z̄_t[b, p] · x[b, p, c]   (one matmul, Z̄ read in its own layout)
        x̄[b, p, c] = Σ_t Z̄_t[b, p] · w[c, t]      (one elementwise pass)

    Autodiff of the forward instead transposes z̄ for the matmul, a strided copy of T·B·Hp·Wp.
    """
    return _tap_sum(x, w, taps, h, wd)


def _tap_sum_fwd(x, w, taps, h, wd):
    return _tap_sum(x, w, taps, h, wd), (x, w)


def _tap_sum_bwd(taps, h, wd, res, y_bar):
    x, w = res
    _, hp, wp, _ = x.shape
    y_bar = jax.lax.optimization_barrier(y_bar)  # read by T pads: one buffer (see cotangent.py)
    z_bar = jnp.stack(
        [jnp.pad(y_bar[g], ((0, 0), (du, hp - h - du), (dv, wp - wd - dv))) for g, du, dv in taps]
    )
    w_bar = jnp.einsum("tbhw,bhwc->ct", z_bar, x)
    x_bar = sum(z_bar[t][..., None] * w[:, t] for t in range(len(taps)))
    return x_bar.astype(x.dtype), w_bar.astype(w.dtype)


shifted_tap_sum.defvjp(_tap_sum_fwd, _tap_sum_bwd)

_TAPS_3X3 = tuple((0, u, v) for u in range(3) for v in range(3))
# (a, p, c, q) → output phase 2a + c, offset (a + p, c + q); order of _phase_kernels' flattening
_TAPS_PHASE = tuple(
    (2 * a + c, a + p, c + q)
    for a in range(2)
    for p in range(2)
    for c in range(2)
    for q in range(2)
)


def conv3x3_by_taps(x: jnp.ndarray, kernel: jnp.ndarray) -> jnp.ndarray:
    """VALID 3x3 convolution to one channel as :func:`shifted_tap_sum` over the nine taps:

    y[b, i, j] = Σ_{u,v} z[b, i+u, j+v, (u, v)],  z[b, i, j, (u, v)] = Σ_c x[b, i, j, c] k[u, v, c];
    (B, H+2, W+2, C), (3, 3, C, 1) → (B, H, W, 1). Same result as ``lax.conv``.
    """
    b, hp, wp, c = x.shape
    if kernel.shape[-1] != 1:
        raise ValueError(f"conv3x3_by_taps has one output channel, got kernel {kernel.shape}")
    w = kernel.transpose(2, 0, 1, 3).reshape(c, 9)
    return shifted_tap_sum(x, w, _TAPS_3X3, hp - 2, wp - 2)[0][..., None]


def reflect_conv3x3(x: jnp.ndarray, k: jnp.ndarray, conv: ConvBackend = XLA) -> jnp.ndarray:
    """y = conv3x3_VALID(reflect_pad1(x), k); (B,H,W,C), (3,3,C,O) → (B,H,W,O), by ``conv``.

    1-channel outputs use :func:`conv3x3_by_taps`. Otherwise, for maps of 256+ pixels, the padded
    input is convolved with a further zero padding of 1 and the border of the result dropped: the same
    numbers, but XLA:CPU's fast convolution path takes it, while a VALID convolution of the pre-padded
    copy runs several times slower there (oneDNN takes the VALID form as it is).
    """
    b, h, w, c = x.shape
    if k.shape[-1] == 1:
        return conv3x3_by_taps(reflect_pad1(x), k)
    if h * w >= 256 and not conv.onednn:
        return conv.conv2d(reflect_pad1(x), k, (1, 1), ((1, 1), (1, 1)))[:, 1:-1, 1:-1]
    return conv.conv2d(reflect_pad1(x), k, (1, 1), "VALID")


def _phase_kernels(k: jnp.ndarray) -> jnp.ndarray:
    """(3,3,C,O) → K (2,2,2,2,C,O) indexed [a, p, c, q]: the 2x2 kernel of output phase (a, c).

    Along one axis, after nearest ×2 the 3 taps (offsets −1, 0, +1) of output row 2i+a fall on
    low-res rows i−1+a+p, p ∈ {0, 1}: phase 0 gets (k0, k1+k2), phase 1 gets (k0+k1, k2).
    (Sums of slices rather than an einsum: XLA:CPU runs this mixing far faster as adds.)
    """
    r = jnp.stack(
        [jnp.stack([k[0], k[1] + k[2]]), jnp.stack([k[0] + k[1], k[2]])]
    )  # (a, p, v, C, O)
    return jnp.stack(
        [
            jnp.stack([r[:, :, 0], r[:, :, 1] + r[:, :, 2]], 2),
            jnp.stack([r[:, :, 0] + r[:, :, 1], r[:, :, 2]], 2),
        ],
        2,
    )


def upsampled_reflect_conv3x3(
    x: jnp.ndarray, k: jnp.ndarray, conv: ConvBackend = XLA
) -> jnp.ndarray:
    """y = conv3x3_VALID(reflect_pad1(up2(x)), k) without forming up2(x); (B,H,W,C) → (B,2H,2W,O),
    by ``conv``.

    Polyphase form: y[2i+a, 2j+c] = Σ_{p,q ∈ {0,1}} x_e[i+a+p, j+c+q] · K[a,p,c,q], with x_e = edge_pad1(x)
    (reflecting the upsampled map by one pixel equals repeating x's edge) and K from
    :func:`_phase_kernels`: four 2x2 convolutions at low resolution, 4/9 of the direct multiply-adds.
    """
    b, h, w, c = x.shape
    o = k.shape[-1]
    kp = _phase_kernels(k)  # (2,2,2,2,C,O)
    xe = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    if o == 1:  # taps form (see shifted_tap_sum): phases Y_{2a+c} = y[2i+a, 2j+c]
        w16 = jnp.moveaxis(kp, 4, 0).reshape(c, 16)
        y = shifted_tap_sum(xe, w16, _TAPS_PHASE, h, w)  # (4, B, H, W)
        y = y.reshape(2, 2, b, h, w).transpose(2, 3, 0, 4, 1)  # (B, H, 2, W, 2)
        return y.reshape(b, 2 * h, 2 * w, 1)
    elif h * w >= 1024:  # one convolution with the four phase kernels side by side, then slice
        k4 = jnp.concatenate(
            [kp[a, :, cc] for a in range(2) for cc in range(2)], axis=-1
        )  # (2,2,C,4O)
        z = conv.conv2d(xe, k4, (1, 1), ((0, 1), (0, 1)))  # z[i, j] = Σ xe[i:i+2, j:j+2] · k4
        rows = [
            [
                z[:, a : a + h, cc : cc + w, (2 * a + cc) * o : (2 * a + cc + 1) * o]
                for cc in range(2)
            ]
            for a in range(2)
        ]
    else:
        rows = [
            [
                conv.conv2d(xe[:, a : a + h + 1, cc : cc + w + 1], kp[a, :, cc], (1, 1), "VALID")
                for cc in range(2)
            ]
            for a in range(2)
        ]
    y = jnp.stack([jnp.stack(r, axis=3) for r in rows], axis=2)  # (B, H, 2, W, 2, O)
    return materialize_cotangent(y.reshape(b, 2 * h, 2 * w, o))
