"""Depth decoders: DNet's dense connected prediction (DCP) decoder and the Monodepth2 baseline.

Both on Monodepth2's U-Net trunk, features x_s (B, H/2^s, W/2^s, num_ch_dec[s]), s = 0..3:

    baseline:  disp_s = σ(conv3x3(x_s))
    DCP:       r_s = conv3x3_8(x_s),  c_3 = r_3,  c_s = concat(up2(c_{s+1}), r_s),
               disp_s = σ(conv3x3(c_s))                  ((4 − s)·8 channels, coarse → fine)

Every 3x3 conv is conv_VALID(reflect_pad1(·)) (:class:`ReflectConv3x3`; the fast forms and their
references are in ``ops/reflect_conv.py``).
Flax names ``upconv_{i}_{j}``, ``dispconv_{s}``, ``dcpconv_{s}``. See docs/models.md.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from dnet_jax.layers import upsample_nearest2x
from dnet_jax.models.torch_init import torch_conv_bias, torch_conv_kernel
from dnet_jax.ops.conv import XLA, ConvBackend
from dnet_jax.ops.reflect_conv import reflect_conv3x3, upsampled_reflect_conv3x3

__all__ = ["DepthDecoder", "ReflectConv3x3", "NUM_CH_DEC", "DCP_CHANNELS"]

NUM_CH_DEC = (16, 32, 64, 128, 256)
DCP_CHANNELS = 8
SCALES = (0, 1, 2, 3)


class ReflectConv3x3(nn.Module):
    """conv3x3(reflect_pad1(concat(up2(coarse), fine))) + bias, without forming the concatenation.

    Either input may be None. Parameters are laid out as ``nn.Conv``'s: ``kernel`` (3, 3, C_coarse +
    C_fine, features), input channels in concatenation order, and ``bias`` (features,). ``conv``:
    the library that computes the convolutions.
    """

    features: int
    conv: ConvBackend = XLA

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
            y = y + upsampled_reflect_conv3x3(coarse, kernel[:, :, :c_coarse], self.conv)
        if fine is not None:
            y = y + reflect_conv3x3(fine, kernel[:, :, c_coarse:], self.conv)
        return y


class DepthDecoder(nn.Module):
    """``__call__(features: [f0..f4]) -> (disp_0, disp_1, disp_2, disp_3)``, disp_s (B, H/2^s, W/2^s, 1).

    ``num_ch_enc``: channels of f0..f4 (see ``resnet.num_ch_enc``); ``dcp``: DCP (True) or baseline;
    ``conv``: the library that computes the convolutions.
    """

    num_ch_enc: Sequence[int]
    dcp: bool = True
    conv: ConvBackend = XLA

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
            x = nn.elu(ReflectConv3x3(NUM_CH_DEC[i], self.conv, name=f"upconv_{i}_0")(x))
            skip = features[i - 1] if i > 0 else None
            x = nn.elu(
                ReflectConv3x3(NUM_CH_DEC[i], self.conv, name=f"upconv_{i}_1")(skip, coarse=x)
            )
            trunk[i] = x
        disps = {}
        if self.dcp:
            stack = None
            for s in sorted(SCALES, reverse=True):
                r = ReflectConv3x3(DCP_CHANNELS, self.conv, name=f"dcpconv_{s}")(trunk[s])
                disps[s] = nn.sigmoid(
                    ReflectConv3x3(1, self.conv, name=f"dispconv_{s}")(r, coarse=stack)
                )
                stack = (
                    r if stack is None else jnp.concatenate([upsample_nearest2x(stack), r], axis=-1)
                )
        else:
            for s in SCALES:
                disps[s] = nn.sigmoid(ReflectConv3x3(1, self.conv, name=f"dispconv_{s}")(trunk[s]))
        return tuple(disps[s] for s in SCALES)
