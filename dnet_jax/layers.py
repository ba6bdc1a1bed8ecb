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
