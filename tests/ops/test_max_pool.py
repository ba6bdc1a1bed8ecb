"""torch's MaxPool2d(3, 2, 1): the fast form against numpy loops (value, and torch's backward: the
first maximum of each window), and against ``lax.reduce_window`` in value and gradient."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.ops.max_pool import max_pool_3x3_s2, max_pool_3x3_s2_reference


def _np_max_pool(x):
    _, h, w, _ = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    return np.stack(
        [
            np.stack(
                [xp[:, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3].max(axis=(1, 2)) for j in range(wo)], 1
            )
            for i in range(ho)
        ],
        1,
    )


@pytest.mark.parametrize("h,w", [(7, 10), (8, 9)])
def test_both_forms_match_numpy(h, w):
    x = np.random.default_rng(h).normal(size=(2, h, w, 2)).astype(np.float32)
    want = _np_max_pool(x)
    np.testing.assert_array_equal(np.asarray(max_pool_3x3_s2(jnp.asarray(x))), want)
    np.testing.assert_array_equal(np.asarray(max_pool_3x3_s2_reference(jnp.asarray(x))), want)


@pytest.mark.parametrize("h,w", [(7, 10), (8, 9)])
def test_gradient_agrees_with_reduce_window_where_windows_have_one_maximum(h, w):
    rng = np.random.default_rng(h + w)
    x = jnp.asarray(rng.normal(size=(2, h, w, 3)), jnp.float32)
    y_bar = jnp.asarray(rng.normal(size=(2, (h - 1) // 2 + 1, (w - 1) // 2 + 1, 3)), jnp.float32)
    got = jax.grad(lambda a: jnp.sum(jax.jit(max_pool_3x3_s2)(a) * y_bar))(x)
    want = jax.grad(lambda a: jnp.sum(max_pool_3x3_s2_reference(a) * y_bar))(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-6)


def test_gradient_goes_to_the_first_maximum_of_each_window():
    """torch's MaxPool2d backward, written as a loop: ȳ[i,j] goes to the first position in scan
    order of window (i, j) that holds its maximum; tied windows (a block of equal values, as ReLU
    zeros give) get it exactly once."""
    for h, w in ((7, 10), (8, 9)):
        rng = np.random.default_rng(h)
        x = rng.normal(size=(2, h, w, 3)).astype(np.float32)
        x[0, :4, :5, 0] = 0.0  # ties across whole windows
        x[1, 2:4, 3:6, 2] = 1.5
        xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
        ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
        y_bar = rng.normal(size=(2, ho, wo, 3)).astype(np.float32)
        want = np.zeros_like(xp)
        for n in range(2):
            for c in range(3):
                for i in range(ho):
                    for j in range(wo):
                        win = xp[n, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3, c]
                        u, v = np.unravel_index(np.argmax(win), win.shape)  # first maximum
                        want[n, 2 * i + u, 2 * j + v, c] += y_bar[n, i, j, c]
        got = jax.grad(lambda x: jnp.sum(max_pool_3x3_s2(x) * y_bar))(jnp.asarray(x))
        np.testing.assert_allclose(np.asarray(got), want[:, 1:-1, 1:-1], rtol=0, atol=1e-6)
