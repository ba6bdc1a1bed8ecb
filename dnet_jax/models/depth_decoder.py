"""Depth decoders: DNet's dense connected prediction (DCP) decoder and the Monodepth2 baseline.

Both on Monodepth2's U-Net trunk, features x_s (B, H/2^s, W/2^s, num_ch_dec[s]), s = 0..3:

    baseline:  disp_s = σ(conv3x3(x_s))
    DCP:       r_s = conv3x3_8(x_s),  c_3 = r_3,  c_s = concat(up2(c_{s+1}), r_s),
               disp_s = σ(conv3x3(c_s))                  ((4 − s)·8 channels, coarse → fine)

Every 3x3 conv is conv_VALID(reflect_pad1(·)) (:func:`reflect_conv3x3`, :class:`ReflectConv3x3`).
Flax names ``upconv_{i}_{j}``, ``dispconv_{s}``, ``dcpconv_{s}``. See docs/models.md.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp
from jax import lax

from dnet_jax.cotangent import materialize_cotangent
from dnet_jax.layers import reflect_pad1
from dnet_jax.models.torch_init import torch_conv_bias, torch_conv_kernel

__all__ = [
    "DepthDecoder",
    "ReflectConv3x3",
    "NUM_CH_DEC",
    "DCP_CHANNELS",
    "upsample_nearest2x",
    "reflect_conv3x3",
    "upsampled_reflect_conv3x3",
    "conv3x3_by_taps",
]

NUM_CH_DEC = (16, 32, 64, 128, 256)
DCP_CHANNELS = 8
SCALES = (0, 1, 2, 3)


def upsample_nearest2x(x: jnp.ndarray) -> jnp.ndarray:
    """Nearest-neighbour ×2: y[b, 2i+a, 2j+c] = x[b, i, j] for a, c ∈ {0, 1}; (B,H,W,C) → (B,2H,2W,C)."""
    b, h, w, c = x.shape
    y = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c))
    return y.reshape(b, 2 * h, 2 * w, c)


def _conv(x, k, padding):
    return lax.conv_general_dilated(
        x, k, (1, 1), padding, dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def conv3x3_by_taps(x: jnp.ndarray, kernel: jnp.ndarray) -> jnp.ndarray:
    """VALID 3x3 convolution as one matmul then nine shifted sums.

    z[b, i, j, (u, v, o)] = Σ_c x[b, i, j, c] k[u, v, c, o]  and  y[b, i, j, o] = Σ_{u,v} z[b, i+u, j+v, (u, v, o)];
    (B, H+2, W+2, C) → (B, H, W, O). Same result as ``lax.conv`` but one dense (C × 9·O) matmul, which
    XLA:CPU runs far faster than its convolution when O is tiny (the 1-channel disparity heads).
    """
    b, hp, wp, c = x.shape
    o = kernel.shape[-1]
    z = jnp.einsum("bhwc,cn->bhwn", x, kernel.transpose(2, 0, 1, 3).reshape(c, 9 * o))
    z = z.reshape(b, hp, wp, 3, 3, o)
    h, w = hp - 2, wp - 2
    # the cotangent feeds nine shifted pads in the backward pass: read it once (see cotangent.py)
    return materialize_cotangent(
        sum(z[:, u : u + h, v : v + w, u, v, :] for u in range(3) for v in range(3))
    )


def reflect_conv3x3(x: jnp.ndarray, k: jnp.ndarray) -> jnp.ndarray:
    """y = conv3x3_VALID(reflect_pad1(x), k); (B,H,W,C), (3,3,C,O) → (B,H,W,O).

    1-channel outputs use :func:`conv3x3_by_taps`. Otherwise, for maps of 256+ pixels, the padded
    input is convolved with a further zero padding of 1 and the border of the result dropped: the same
    numbers, but XLA:CPU's fast convolution path takes it, while a VALID convolution of the pre-padded
    copy runs several times slower there.
    """
    b, h, w, c = x.shape
    if k.shape[-1] == 1:
        return conv3x3_by_taps(reflect_pad1(x), k)
    if h * w >= 256:
        return _conv(reflect_pad1(x), k, ((1, 1), (1, 1)))[:, 1:-1, 1:-1]
    return _conv(reflect_pad1(x), k, "VALID")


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


def upsampled_reflect_conv3x3(x: jnp.ndarray, k: jnp.ndarray) -> jnp.ndarray:
    """y = conv3x3_VALID(reflect_pad1(up2(x)), k) without forming up2(x); (B,H,W,C) → (B,2H,2W,O).

    Polyphase form: y[2i+a, 2j+c] = Σ_{p,q ∈ {0,1}} x_e[i+a+p, j+c+q] · K[a,p,c,q], with x_e = edge_pad1(x)
    (reflecting the upsampled map by one pixel equals repeating x's edge) and K from
    :func:`_phase_kernels`: four 2x2 convolutions at low resolution, 4/9 of the direct multiply-adds.
    """
    b, h, w, c = x.shape
    o = k.shape[-1]
    kp = _phase_kernels(k)  # (2,2,2,2,C,O)
    xe = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    if o == 1:  # taps form (see conv3x3_by_taps)
        zt = jnp.einsum("bhwi,in->bhwn", xe, jnp.moveaxis(kp, 4, 0).reshape(c, 16 * o))
        zt = zt.reshape(b, h + 2, w + 2, 2, 2, 2, 2, o)
        rows = [
            [
                sum(
                    zt[:, a + p : a + p + h, cc + q : cc + q + w, a, p, cc, q]
                    for p in range(2)
                    for q in range(2)
                )
                for cc in range(2)
            ]
            for a in range(2)
        ]
    elif h * w >= 1024:  # one convolution with the four phase kernels side by side, then slice
        k4 = jnp.concatenate(
            [kp[a, :, cc] for a in range(2) for cc in range(2)], axis=-1
        )  # (2,2,C,4O)
        z = _conv(xe, k4, ((0, 1), (0, 1)))  # z[i, j] = Σ xe[i:i+2, j:j+2] · k4
        rows = [
            [
                z[:, a : a + h, cc : cc + w, (2 * a + cc) * o : (2 * a + cc + 1) * o]
                for cc in range(2)
            ]
            for a in range(2)
        ]
    else:
        rows = [
            [_conv(xe[:, a : a + h + 1, cc : cc + w + 1], kp[a, :, cc], "VALID") for cc in range(2)]
            for a in range(2)
        ]
    y = jnp.stack([jnp.stack(r, axis=3) for r in rows], axis=2)  # (B, H, 2, W, 2, O)
    return materialize_cotangent(y.reshape(b, 2 * h, 2 * w, o))


class ReflectConv3x3(nn.Module):
    """conv3x3(reflect_pad1(concat(up2(coarse), fine))) + bias, without forming the concatenation.

    Either input may be None. Parameters are laid out as ``nn.Conv``'s: ``kernel`` (3, 3, C_coarse +
    C_fine, features), input channels in concatenation order, and ``bias`` (features,).
    """

    features: int

    @nn.compact
    def __call__(self, fine=None, coarse=None):
        c_coarse = 0 if coarse is None else coarse.shape[-1]
        c_fine = 0 if fine is None else fine.shape[-1]
        c_in = c_coarse + c_fine
        kernel = self.param("kernel", torch_conv_kernel, (3, 3, c_in, self.features))
        bias = self.param("bias", torch_conv_bias(9 * c_in), (self.features,))
        dtype = (fine if fine is not None else coarse).dtype
        kernel, bias = kernel.astype(dtype), bias.astype(dtype)
        y = bias
        if coarse is not None:
            y = y + upsampled_reflect_conv3x3(coarse, kernel[:, :, :c_coarse])
        if fine is not None:
            y = y + reflect_conv3x3(fine, kernel[:, :, c_coarse:])
        return y


class DepthDecoder(nn.Module):
    """``__call__(features: [f0..f4]) -> (disp_0, disp_1, disp_2, disp_3)``, disp_s (B, H/2^s, W/2^s, 1).

    ``num_ch_enc``: channels of f0..f4 (see ``resnet.num_ch_enc``); ``dcp``: DCP (True) or baseline.
    """

    num_ch_enc: Sequence[int]
    dcp: bool = True

    @nn.compact
    def __call__(self, features: Sequence[jnp.ndarray]) -> tuple[jnp.ndarray, ...]:
        if len(features) != 5 or len(self.num_ch_enc) != 5:
            raise ValueError(
                f"DepthDecoder expects 5 encoder features and 5 num_ch_enc, got "
                f"{len(features)} and {len(self.num_ch_enc)}"
            )
        for i, (f, c) in enumerate(zip(features, self.num_ch_enc)):
            if f.shape[-1] != c:
                raise ValueError(f"feature {i} has {f.shape[-1]} channels, num_ch_enc says {c}")
        x = features[-1]
        trunk = {}
        for i in range(4, -1, -1):
            x = nn.elu(ReflectConv3x3(NUM_CH_DEC[i], name=f"upconv_{i}_0")(x))
            skip = features[i - 1] if i > 0 else None
            x = nn.elu(ReflectConv3x3(NUM_CH_DEC[i], name=f"upconv_{i}_1")(skip, coarse=x))
            trunk[i] = x
        disps = {}
        if self.dcp:
            stack = None
            for s in sorted(SCALES, reverse=True):
                r = ReflectConv3x3(DCP_CHANNELS, name=f"dcpconv_{s}")(trunk[s])
                disps[s] = nn.sigmoid(ReflectConv3x3(1, name=f"dispconv_{s}")(r, coarse=stack))
                stack = (
                    r if stack is None else jnp.concatenate([upsample_nearest2x(stack), r], axis=-1)
                )
        else:
            for s in SCALES:
                disps[s] = nn.sigmoid(ReflectConv3x3(1, name=f"dispconv_{s}")(trunk[s]))
        return tuple(disps[s] for s in SCALES)
