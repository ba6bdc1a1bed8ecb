"""BatchNorm over NHWC with its backward pass written out (torch's BatchNorm2d semantics, flax's
variables and numerics).

Training mode, per channel c over the N = B·H·W positions i of x (B, H, W, C):

    μ = E[x],   σ² = max(0, E[x²] − μ²),   x̂ = (x − μ) / √(σ² + ε),   y = γ·x̂ + β
    running:  μ_r ← m·μ_r + (1 − m)·μ,   σ²_r ← m·σ²_r + (1 − m)·σ²      (m = momentum, biased σ²)

Eval mode: y = γ·(x − μ_r) / √(σ²_r + ε) + β.

The variables are flax ``nn.BatchNorm``'s: params ``scale`` (γ, C) and ``bias`` (β, C), batch_stats
``mean`` (μ_r, C) and ``var`` (σ²_r, C), all float32; the forward pass evaluates the same
expressions in the same order, so outputs and running statistics are flax's bit for bit.

Why written out: autodiff of the forward expressions differentiates E[x²] and E[x] separately and
XLA:CPU evaluates the chain as several passes over x. The closed form needs one pass for the two
sums and one for x̄ (inv = 1/√(σ² + ε), 1[σ² > 0] the clamp's derivative):

    x̄ = γ·inv/N · (N·ȳ − Σȳ − 1[σ²>0]·x̂·Σ(ȳ·x̂))  + μ̄/N + σ̄²·1[σ²>0]·2(x − μ)/N
    γ̄ = Σ ȳ·x̂,   β̄ = Σ ȳ

where μ̄, σ̄² are the cotangents of the batch statistics (zero in training, where they only feed
the running averages; they are skipped when symbolically zero).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

__all__ = ["BatchNorm", "batch_norm_train"]

_AXES = (0, 1, 2)


def _statistics(x: jnp.ndarray):
    """(μ, σ², σ²_raw) of x (B,H,W,C) over B, H, W in float32, flax's fast variance."""
    xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    mu, mu2 = xf.mean(_AXES), jnp.square(xf).mean(_AXES)
    raw = mu2 - jnp.square(mu)
    return mu, jnp.maximum(0.0, raw), raw


def _normalise(x, mean, var, scale, bias, epsilon: float) -> jnp.ndarray:
    """y = (x − mean)·(rsqrt(var + ε)·γ) + β, in flax's order; dtype that of (x, γ, β)."""
    mul = jax.lax.rsqrt(var + epsilon) * scale
    y = (x - mean) * mul + bias
    return y.astype(jnp.result_type(x, scale, bias))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def batch_norm_train(x, scale, bias, epsilon: float):
    """Training-mode BatchNorm: x (B,H,W,C), γ, β (C,) → (y (B,H,W,C), μ (C,), σ² (C,))."""
    mean, var, _ = _statistics(x)
    return _normalise(x, mean, var, scale, bias, epsilon), mean, var


def _bn_fwd(x, scale, bias, epsilon):
    x, scale, bias = x.value, scale.value, bias.value
    mean, var, raw = _statistics(x)
    inv = jax.lax.rsqrt(var + epsilon)
    y = _normalise(x, mean, var, scale, bias, epsilon)
    return (y, mean, var), (x, mean, inv, raw > 0, scale, bias)


def _bn_bwd(epsilon, res, cotangents):
    x, mean, inv, unclamped, scale, bias = res
    y_bar, mean_bar, var_bar = cotangents
    n = x.size // x.shape[-1]
    xc = x.astype(mean.dtype) - mean
    x_hat = xc * inv
    if isinstance(y_bar, SymbolicZero):
        g = jnp.zeros_like(xc)
        sum_g = sum_g_xhat = jnp.zeros_like(mean)
    else:
        g = y_bar.astype(mean.dtype)
        sum_g, sum_g_xhat = g.sum(_AXES), (g * x_hat).sum(_AXES)
    x_bar = (scale * inv / n) * (n * g - sum_g - jnp.where(unclamped, sum_g_xhat, 0.0) * x_hat)
    if not isinstance(mean_bar, SymbolicZero):
        x_bar = x_bar + mean_bar / n
    if not isinstance(var_bar, SymbolicZero):
        x_bar = x_bar + jnp.where(unclamped, var_bar, 0.0) * (2.0 / n) * xc
    return (
        x_bar.astype(x.dtype),
        sum_g_xhat.astype(scale.dtype),
        sum_g.astype(bias.dtype),
    )


batch_norm_train.defvjp(_bn_fwd, _bn_bwd, symbolic_zeros=True)


class BatchNorm(nn.Module):
    """torch ``BatchNorm2d(C, eps=ε, momentum=1 − m)`` over NHWC (see the module docstring);
    ``__call__(x: (B,H,W,C)) -> (B,H,W,C)``. Drop-in for ``nn.BatchNorm(axis=-1)``."""

    use_running_average: bool
    momentum: float = 0.9
    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        if x.ndim != 4:
            raise ValueError(f"BatchNorm expects (B, H, W, C) input, got shape {x.shape}")
        c = (x.shape[-1],)
        ra_mean = self.variable("batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), c)
        ra_var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), c)
        scale = self.param("scale", nn.initializers.ones, c, jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, c, jnp.float32)
        if self.use_running_average:
            return _normalise(x, ra_mean.value, ra_var.value, scale, bias, self.epsilon)
        y, mean, var = batch_norm_train(x, scale, bias, self.epsilon)
        if not self.is_initializing():
            m = self.momentum
            ra_mean.value = m * ra_mean.value + (1 - m) * mean
            ra_var.value = m * ra_var.value + (1 - m) * var
        return y
