"""Depth decoders: DNet's dense connected prediction (DCP) decoder and the Monodepth2 baseline.

Both share the U-Net trunk of Monodepth2 (num_ch_dec = 16, 32, 64, 128, 256). For i = 4 … 0:

    x = ConvBlock_{i,0}(x)                        # reflection-pad 3x3 conv + ELU
    x = concat(up2(x), f_{i-1})  (no skip at i=0) # nearest ×2 upsampling, encoder skip
    x_i = ConvBlock_{i,1}(x)                      # (B, H/2^i, W/2^i, num_ch_dec[i])

Baseline (Monodepth2): disp_s = σ(conv3x3(x_s)) for s = 0..3, each scale from its own features.

DCP (DNet §III-A.2): each scale first reduces its features to 8 channels, r_s = conv3x3(x_s)
(no activation), then predicts from the stack of its own and every coarser reduced map, nearest-
upsampled to its resolution:

    c_3 = r_3,    c_s = concat(r_s, up2(c_{s+1}))     ((4 − s)·8 channels)
    disp_s = σ(conv3x3(c_s))

Convs here use reflection padding of 1 and "VALID" convolution, as the reference does.
Flax names: ``upconv_{i}_{j}``, ``dispconv_{s}``, and for DCP ``dcpconv_{s}`` (the 8-channel r_s).
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

__all__ = ["DepthDecoder", "NUM_CH_DEC", "DCP_CHANNELS", "upsample_nearest2x", "reflect_pad1"]

NUM_CH_DEC = (16, 32, 64, 128, 256)
DCP_CHANNELS = 8
SCALES = (0, 1, 2, 3)


def reflect_pad1(x: jnp.ndarray) -> jnp.ndarray:
    """Reflection padding of one pixel on H and W of (B, H, W, C) (torch ``ReflectionPad2d(1)``)."""
    return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")


def upsample_nearest2x(x: jnp.ndarray) -> jnp.ndarray:
    """Nearest-neighbour ×2: y[b, 2i+a, 2j+c] = x[b, i, j] for a, c ∈ {0, 1}; (B,H,W,C) → (B,2H,2W,C)."""
    b, h, w, c = x.shape
    y = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c))
    return y.reshape(b, 2 * h, 2 * w, c)


class DepthDecoder(nn.Module):
    """``__call__(features: [f0..f4]) -> (disp_0, disp_1, disp_2, disp_3)``, disp_s (B, H/2^s, W/2^s, 1).

    ``num_ch_enc``: channels of f0..f4 (see ``resnet.num_ch_enc``); ``dcp``: DCP (True) or baseline.
    """
    num_ch_enc: Sequence[int]
    dcp: bool = True

    def _conv(self, features: int, name: str, x):
        """conv3x3(reflect_pad1(x)) with bias; params live at {name: {kernel, bias}}."""
        return nn.Conv(features, (3, 3), padding="VALID", name=name)(reflect_pad1(x))

    @nn.compact
    def __call__(self, features: Sequence[jnp.ndarray]) -> tuple[jnp.ndarray, ...]:
        if len(features) != 5 or len(self.num_ch_enc) != 5:
            raise ValueError(f"DepthDecoder expects 5 encoder features and 5 num_ch_enc, got "
                             f"{len(features)} and {len(self.num_ch_enc)}")
        for i, (f, c) in enumerate(zip(features, self.num_ch_enc)):
            if f.shape[-1] != c:
                raise ValueError(f"feature {i} has {f.shape[-1]} channels, num_ch_enc says {c}")
        x = features[-1]
        trunk = {}
        for i in range(4, -1, -1):
            x = nn.elu(self._conv(NUM_CH_DEC[i], f"upconv_{i}_0", x))
            x = upsample_nearest2x(x)
            if i > 0:
                x = jnp.concatenate([x, features[i - 1]], axis=-1)
            x = nn.elu(self._conv(NUM_CH_DEC[i], f"upconv_{i}_1", x))
            trunk[i] = x
        disps = {}
        if self.dcp:
            stack = None
            for s in sorted(SCALES, reverse=True):
                r = self._conv(DCP_CHANNELS, f"dcpconv_{s}", trunk[s])
                stack = r if stack is None else jnp.concatenate([r, upsample_nearest2x(stack)], axis=-1)
                disps[s] = nn.sigmoid(self._conv(1, f"dispconv_{s}", stack))
        else:
            for s in SCALES:
                disps[s] = nn.sigmoid(self._conv(1, f"dispconv_{s}", trunk[s]))
        return tuple(disps[s] for s in SCALES)
