"""torch's MaxPool2d(3, stride=2, padding=1), in the form XLA:CPU runs fast, beside its reference.

    y[b, i, j, c] = max_{u, v < 3} x_pad[b, 2i + u, 2j + v, c],   x_pad = x padded by −∞ by one

:func:`max_pool_3x3_s2` is the maximum of nine strided slices with a written-out backward (the
cotangent goes to the first maximum of each window, as torch's); :func:`max_pool_3x3_s2_reference`
is ``lax.reduce_window``. ``tests/ops/test_max_pool.py`` checks that the two agree in value and
gradient. The ResNet encoder (``models/resnet.py``) uses the fast form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["max_pool_3x3_s2", "max_pool_3x3_s2_reference"]


def max_pool_3x3_s2_reference(x: jnp.ndarray) -> jnp.ndarray:
    """The plain form of :func:`max_pool_3x3_s2`: ``lax.reduce_window(max)`` over 3×3 windows,
    stride 2, padded by −∞; (B,H,W,C) → (B, ⌈H/2⌉, ⌈W/2⌉, C)."""
    return jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))
    )


# The window offsets (u, v) of MaxPool2d(3, 2, padding=1), in torch's scan order.
_POOL_TAPS = tuple((u, v) for u in range(3) for v in range(3))


def _pool_forward(x: jnp.ndarray):
    """y = max over the nine strided slices x_pad[:, u::2, v::2] of x padded by −∞, and t* = the
    first tap (index into ``_POOL_TAPS``, int8) that attains it; each (B, ⌈H/2⌉, ⌈W/2⌉, C)."""
    _, h, w, _ = x.shape
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    y = t_star = None
    for t, (u, v) in enumerate(_POOL_TAPS):
        s = xp[:, u : u + 2 * ho - 1 : 2, v : v + 2 * wo - 1 : 2, :]
        if y is None:
            y, t_star = s, jnp.zeros(s.shape, jnp.int8)
            continue
        larger = s > y
        y = jnp.where(larger, s, y)
        t_star = jnp.where(larger, jnp.int8(t), t_star)
    return y, t_star


@jax.custom_vjp
def max_pool_3x3_s2(x: jnp.ndarray) -> jnp.ndarray:
    """torch MaxPool2d(3, stride=2, padding=1): y[i,j] = max_{u,v<3} x_pad[2i+u, 2j+v], x_pad padded by −∞.

    Written as the maximum of nine strided slices, which XLA:CPU fuses into one loop (faster than
    reduce_window). (B,H,W,C) → (B, ⌈H/2⌉, ⌈W/2⌉, C).

    Backward, as torch's: the cotangent ȳ[i,j] goes to the first position of its window that holds
    the maximum, t*[i,j]:  x̄_pad[2i+u, 2j+v] = Σ_{i,j} ȳ[i,j]·[t*[i,j] = (u,v)].  Only t* (int8) is
    kept from the forward pass, so the backward pass reads ȳ and t* and never re-evaluates x (XLA
    would otherwise fuse x's producer, BatchNorm and ReLU, into each of the nine comparisons).
    """
    return _pool_forward(x)[0]


def _max_pool_fwd(x):
    y, t_star = _pool_forward(x)
    return y, (t_star, x.shape)


def _max_pool_bwd(res, y_bar):
    t_star, (_, h, w, _) = res
    _, ho, wo, _ = y_bar.shape
    zero = jnp.zeros((), y_bar.dtype)
    x_bar = None
    for t, (u, v) in enumerate(_POOL_TAPS):
        routed = jnp.where(t_star == t, y_bar, zero)
        # place ȳ[i, j] at x_pad[2i+u, 2j+v]: low pad u, interior 1, high pad to x_pad's (h+2, w+2)
        placed = jax.lax.pad(
            routed,
            zero,
            ((0, 0, 0), (u, h + 3 - u - 2 * ho, 1), (v, w + 3 - v - 2 * wo, 1), (0, 0, 0)),
        )
        x_bar = placed if x_bar is None else x_bar + placed
    return (x_bar[:, 1:-1, 1:-1, :],)


max_pool_3x3_s2.defvjp(_max_pool_fwd, _max_pool_bwd)
