"""``materialize_cotangent``: identity forward, the backward pass reads its cotangent from memory.

    y = x,    x̄ = optimization_barrier(ȳ)

XLA:CPU fuses an elementwise producer into every consumer of it. In a backward pass the cotangent
of a shifted-sum (a 3×3 box filter, a convolution written as nine shifted taps) is consumed by
nine pads / slices, so the whole derivative chain behind it (sigmoid, SSIM quotient, the upsampled
loss gradient) is evaluated nine times per element. Placing this identity on the shifted-sum's
output makes the cotangent one buffer that each shifted term reads. Values and gradients are
unchanged; only the schedule differs. Works on any pytree of arrays.
"""

from __future__ import annotations

import jax

__all__ = ["materialize_cotangent"]


@jax.custom_vjp
def materialize_cotangent(x):
    return x


def _fwd(x):
    return x, None


def _bwd(_, g):
    return (jax.lax.optimization_barrier(g),)


materialize_cotangent.defvjp(_fwd, _bwd)
