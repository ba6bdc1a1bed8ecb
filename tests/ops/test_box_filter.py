"""SSIM's 3×3 reflection-padded mean: both forms against a numpy operator built column by column,
and the fast form's hand-written VJP against its transpose and the reference's autodiff."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.ops.box_filter import box3_reflect, box3_reflect_reference


@pytest.mark.parametrize("h,w", [(2, 3), (3, 4), (4, 5), (5, 2), (9, 13)])
def test_box3_reflect_and_its_vjp_are_the_numpy_operator_and_its_transpose(h, w):
    def box_np(img):  # (h, w) -> (h, w): 3x3 mean of the reflection-padded image
        p = np.pad(img, 1, mode="reflect")
        return sum(p[u : u + h, v : v + w] for u in range(3) for v in range(3)) / 9.0

    A = np.stack([box_np(e.reshape(h, w)).ravel() for e in np.eye(h * w)], axis=1)  # y = A x
    rng = np.random.default_rng(h * 31 + w)
    x = rng.normal(size=(1, h, w, 1)).astype(np.float32)
    g = rng.normal(size=(1, h, w, 1)).astype(np.float32)
    for fn in (box3_reflect, box3_reflect_reference):
        y, vjp = jax.vjp(fn, x)
        np.testing.assert_allclose(np.asarray(y).ravel(), A @ x.ravel(), atol=1e-6)
        np.testing.assert_allclose(np.asarray(vjp(g)[0]).ravel(), A.T @ g.ravel(), atol=1e-6)


def test_fast_and_reference_forms_agree_on_a_batch_of_channels():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 12, 20, 9)), jnp.float32)
    g = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    y, vjp = jax.vjp(jax.jit(box3_reflect), x)
    y_ref, vjp_ref = jax.vjp(box3_reflect_reference, x)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vjp(g)[0], vjp_ref(g)[0], rtol=1e-5, atol=1e-6)
