"""Array operations that several modules share (the role of Monodepth2's ``layers.py``)."""

from __future__ import annotations

import jax.numpy as jnp


def reflect_pad1(x: jnp.ndarray, axes: tuple[int, int] = (1, 2)) -> jnp.ndarray:
    """torch's ReflectionPad2d(1): one mirrored pixel (edge not repeated) on each side of the
    two spatial ``axes``; (B, H, W, C) → (B, H+2, W+2, C) for the default NHWC axes, and
    ``axes=(-2, -1)`` for (…, H, W)."""
    pad = [(0, 0)] * x.ndim
    for a in axes:
        pad[a] = (1, 1)
    return jnp.pad(x, pad, mode="reflect")


def upsample_nearest2x(x: jnp.ndarray) -> jnp.ndarray:
    """Nearest-neighbour ×2: y[b, 2i+a, 2j+c] = x[b, i, j] for a, c ∈ {0, 1}; (B,H,W,C) → (B,2H,2W,C)."""
    b, h, w, c = x.shape
    y = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c))
    return y.reshape(b, 2 * h, 2 * w, c)
