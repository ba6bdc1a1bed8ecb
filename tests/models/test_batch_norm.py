"""BatchNorm with the written-out backward pass: flax ``nn.BatchNorm``'s variables, outputs and
running statistics bit for bit, and gradients against float64 central differences of a numpy
BatchNorm (with cotangents on the batch statistics too) and against autodiff of flax's."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.models.batch_norm import BatchNorm, batch_norm_train

EPS = 1e-5


def _flax(train: bool) -> nn.BatchNorm:
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=EPS)


def _variables(c: int, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "params": {
            "scale": jnp.asarray(rng.normal(1.0, 0.5, c), jnp.float32),
            "bias": jnp.asarray(rng.normal(0.0, 0.5, c), jnp.float32),
        },
        "batch_stats": {
            "mean": jnp.asarray(rng.normal(0.0, 1.0, c), jnp.float32),
            "var": jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32),
        },
    }


@pytest.fixture(scope="module")
def x():
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.normal(1.0, 3.0, (2, 6, 10, 8)), jnp.float32)


def test_variables_are_flax_batch_norms(x):
    ours = BatchNorm(use_running_average=False).init(jax.random.PRNGKey(0), x)
    theirs = _flax(True).init(jax.random.PRNGKey(0), x)
    assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(theirs)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("train", [True, False])
def test_outputs_and_running_statistics_equal_flax_bit_for_bit(x, train):
    v = _variables(x.shape[-1])
    ours, upd = BatchNorm(use_running_average=not train).apply(v, x, mutable=["batch_stats"])
    theirs, upd_ref = _flax(train).apply(v, x, mutable=["batch_stats"])
    np.testing.assert_array_equal(ours, theirs)
    for k in ("mean", "var"):
        np.testing.assert_array_equal(upd["batch_stats"][k], upd_ref["batch_stats"][k])
    if train:  # the statistics moved: the test would see a missing update
        assert not np.allclose(upd["batch_stats"]["mean"], v["batch_stats"]["mean"])


def _np_batch_norm(x, scale, bias):
    """float64 numpy: (y, μ, σ²) with σ² = E[(x − μ)²] over N, H, W."""
    mu = x.mean(axis=(0, 1, 2))
    var = ((x - mu) ** 2).mean(axis=(0, 1, 2))
    return scale * (x - mu) / np.sqrt(var + EPS) + bias, mu, var


def test_gradients_match_central_differences_with_cotangents_on_the_statistics():
    rng = np.random.default_rng(1)
    x = rng.normal(0.5, 2.0, (2, 3, 4, 3))
    scale, bias = rng.normal(1.0, 0.5, 3), rng.normal(0.0, 0.5, 3)
    w_y, w_mu, w_var = rng.normal(size=x.shape), rng.normal(size=3), rng.normal(size=3)

    def np_loss(x, scale, bias):
        y, mu, var = _np_batch_norm(x, scale, bias)
        return np.sum(np.sin(y) * w_y) + np.sum(w_mu * mu) + np.sum(w_var * var)

    def loss(x, scale, bias):
        y, mu, var = batch_norm_train(x, scale, bias, EPS)
        return jnp.sum(jnp.sin(y) * w_y) + jnp.sum(w_mu * mu) + jnp.sum(w_var * var)

    f32 = [jnp.asarray(a, jnp.float32) for a in (x, scale, bias)]
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*f32)
    args, h = [x, scale, bias], 1e-6
    for i, g in enumerate(grads):
        numeric = np.empty(args[i].shape)
        for idx in np.ndindex(args[i].shape):
            up, down = [a.copy() for a in args], [a.copy() for a in args]
            up[i][idx] += h
            down[i][idx] -= h
            numeric[idx] = (np_loss(*up) - np_loss(*down)) / (2 * h)
        np.testing.assert_allclose(g, numeric, rtol=2e-4, atol=2e-5 * np.abs(numeric).max())


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_gradients_equal_autodiff_of_flax_batch_norm(x, dtype):
    v = _variables(x.shape[-1])
    v["params"] = jax.tree_util.tree_map(lambda a: a.astype(dtype), v["params"])
    w = jax.random.normal(jax.random.PRNGKey(2), x.shape)

    def loss(module, params, x):
        y, upd = module.apply(
            {"params": params, "batch_stats": v["batch_stats"]}, x, mutable=["batch_stats"]
        )
        return jnp.sum(jnp.tanh(y.astype(jnp.float32)) * w), (y, upd)

    def grads(module):
        fn = jax.value_and_grad(lambda p, x: loss(module, p, x), argnums=(0, 1), has_aux=True)
        return jax.jit(fn)(v["params"], x.astype(dtype))

    (_, (y, upd)), (gp, gx) = grads(BatchNorm(use_running_average=False))
    (_, (y_ref, upd_ref)), (gp_ref, gx_ref) = grads(_flax(True))
    assert y.dtype == y_ref.dtype == dtype and gx.dtype == dtype
    np.testing.assert_array_equal(y, y_ref)
    np.testing.assert_array_equal(upd["batch_stats"]["var"], upd_ref["batch_stats"]["var"])
    tol = 1e-5 if dtype == jnp.float32 else 2e-2
    for ours, theirs in [
        (gx, gx_ref),
        (gp["scale"], gp_ref["scale"]),
        (gp["bias"], gp_ref["bias"]),
    ]:
        ours, theirs = np.asarray(ours, np.float32), np.asarray(theirs, np.float32)
        np.testing.assert_allclose(ours, theirs, rtol=tol, atol=tol * np.abs(theirs).max())


def test_clamped_variance_has_flax_gradient():
    """σ² = max(0, E[x²] − μ²): far from 0 with a small spread, E[x²] − μ² rounds below zero, σ²
    clamps to 0 and its derivative vanishes, while x − μ (and so x̂) does not."""
    # Channel 0 spreads by 1 (σ² far above float32 rounding at 1e6), channel 1 by 1e-3: its
    # E[x²] − μ² is rounding noise, whose sign depends on the CPU's summation order, so take the
    # first seed where it rounds below zero here.
    for seed in range(100):
        rng = np.random.default_rng(seed)
        x = 1000 + np.stack([rng.normal(size=(2, 4, 4)), 1e-3 * rng.normal(size=(2, 4, 4))], -1)
        x = jnp.asarray(x, jnp.float32)
        mu2_minus_mu_sq = jnp.square(x).mean((0, 1, 2)) - jnp.square(x.mean((0, 1, 2)))
        if mu2_minus_mu_sq[1] < 0:
            break
    assert mu2_minus_mu_sq[1] < 0 < mu2_minus_mu_sq[0]  # one clamped channel, one not
    v = _variables(2)
    g = jax.random.normal(jax.random.PRNGKey(4), x.shape)

    def x_bar(module):
        fn = lambda a: module.apply(v, a, mutable=["batch_stats"])[0]  # noqa: E731
        return jax.vjp(fn, x)[1](g)[0]

    ours, theirs = x_bar(BatchNorm(use_running_average=False)), x_bar(_flax(True))
    np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-4 * np.abs(theirs).max())


def test_input_that_is_not_nhwc_is_refused():
    with pytest.raises(ValueError, match=r"BatchNorm expects \(B, H, W, C\) input, got shape"):
        BatchNorm(use_running_average=False).init(jax.random.PRNGKey(0), jnp.zeros((4, 3)))
