"""SSIM's 3×3 local mean of a reflection-padded map, in the form XLA:CPU runs fast, beside its
reference.

    μ[b, i, j, c] = (1/9) Σ_{u, v ∈ {−1, 0, 1}} reflect_pad1(x)[b, i + 1 + u, j + 1 + v, c]

:func:`box3_reflect` is separable sums with a written-out backward; :func:`box3_reflect_reference`
is ``lax.reduce_window``'s average of the padded map. ``tests/ops/test_box_filter.py`` checks
that the two agree in value and gradient. The SSIM term (``losses.py``) uses the fast form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dnet_jax.layers import reflect_pad1

__all__ = ["box3_reflect", "box3_reflect_reference"]


def box3_reflect_reference(x: jnp.ndarray) -> jnp.ndarray:
    """The plain form of :func:`box3_reflect`: a 3×3 average window, stride 1, over
    ``reflect_pad1(x)``; (B, H, W, C) -> (B, H, W, C)."""
    s = jax.lax.reduce_window(
        reflect_pad1(x), 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), "VALID"
    )
    return s / 9.0


def _mean_pool3(xp):
    """3×3 mean pooling, stride 1, of an already 1-padded (B, H+2, W+2, C) array -> (B, H, W, C).

    Separable: a 3-row sum, then a 3-column sum, divided by 9.
    """
    h, w = xp.shape[1] - 2, xp.shape[2] - 2
    rows = xp[:, 0:h] + xp[:, 1 : h + 1] + xp[:, 2 : h + 2]
    return (rows[:, :, 0:w] + rows[:, :, 1 : w + 1] + rows[:, :, 2 : w + 2]) / 9.0


def _fold_reflection(t, axis: int):
    """Adjoint of reflect-padding by one along ``axis``: (.., n+2, ..) -> (.., n, ..).

    Padded index i holds x[i−1] for 1 ≤ i ≤ n, x[1] at i = 0 and x[n−2] at i = n+1, so the adjoint adds
    t[0] onto x[1] and t[n+1] onto x[n−2].
    """
    n = t.shape[axis] - 2

    def take(a, b):
        return jax.lax.slice_in_dim(t, a, b, axis=axis)

    if n < 4:  # the two folded rows meet or touch the ends: add them onto a zero-padded copy

        def pad(a, i):
            return jnp.pad(a, [(i, n - 1 - i) if d == axis else (0, 0) for d in range(t.ndim)])

        return take(1, n + 1) + pad(take(0, 1), 1) + pad(take(n + 1, n + 2), n - 2)
    return jnp.concatenate(
        [
            take(1, 2),
            take(2, 3) + take(0, 1),
            take(3, n - 1),
            take(n - 1, n) + take(n + 1, n + 2),
            take(n, n + 1),
        ],
        axis=axis,
    )


@jax.custom_vjp
def box3_reflect(x):
    """μ = mean_pool3(reflect_pad1(x)): the 3×3 local mean of SSIM; (B, H, W, C) -> (B, H, W, C), H, W ≥ 2.

    Its VJP is written out (zero-pad the cotangent, the same separable 3×3 sum, then fold the
    reflected border back, :func:`_fold_reflection`) and reads the cotangent from memory once:
    differentiating the pad/slice form lets XLA:CPU recompute the whole SSIM derivative inside
    each of the nine shifted terms.
    """
    return _mean_pool3(reflect_pad1(x))


def _box3_reflect_fwd(x):
    return box3_reflect(x), None


def _box3_reflect_bwd(_, g):
    g = jax.lax.optimization_barrier(g)
    t = _mean_pool3(jnp.pad(g, ((0, 0), (2, 2), (2, 2), (0, 0))))  # (B, H+2, W+2, C)
    return (_fold_reflection(_fold_reflection(t, 1), 2),)


box3_reflect.defvjp(_box3_reflect_fwd, _box3_reflect_bwd)
