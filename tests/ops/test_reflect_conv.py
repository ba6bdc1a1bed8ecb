"""The decoder's 3x3 reflection-padded convolutions: the reference forms against numpy, and the
fast forms (taps, polyphase, the padded-output trick) against the reference forms in value and
gradient."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.ops.reflect_conv import (
    reflect_conv3x3,
    reflect_conv3x3_reference,
    upsampled_reflect_conv3x3,
    upsampled_reflect_conv3x3_reference,
)


def _np_reflect_conv(x, k):
    """torch ReflectionPad2d(1) + Conv2d(3x3, no bias), written with numpy's windows."""
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    win = np.lib.stride_tricks.sliding_window_view(xp, (3, 3), axis=(1, 2))  # B,H,W,C,3,3
    return np.einsum("bhwcuv,uvco->bhwo", win, k)


def _inputs(shape, out, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=shape).astype(np.float32)
    k = rng.normal(size=(3, 3, shape[-1], out)).astype(np.float32)
    return x, k


def test_reference_forms_match_numpy():
    x, k = _inputs((2, 6, 9, 3), 4, 0)
    np.testing.assert_allclose(
        reflect_conv3x3_reference(jnp.asarray(x), jnp.asarray(k)),
        _np_reflect_conv(x, k),
        rtol=1e-4,
        atol=1e-4,
    )
    np.testing.assert_allclose(
        upsampled_reflect_conv3x3_reference(jnp.asarray(x), jnp.asarray(k)),
        _np_reflect_conv(x.repeat(2, axis=1).repeat(2, axis=2), k),
        rtol=1e-4,
        atol=1e-4,
    )


# shapes that take each branch: 1 channel (taps), a map of < 256 / ≥ 256 pixels (VALID / padded
# output), and for the upsampled form < 1024 / ≥ 1024 pixels (four convolutions / one of 4O)
CASES = [
    (False, (2, 20, 16, 5), 2),
    (False, (1, 5, 7, 3), 4),
    (False, (2, 5, 7, 3), 1),
    (False, (1, 20, 16, 5), 1),
    (True, (2, 6, 9, 3), 4),
    (True, (1, 5, 4, 2), 1),
    (True, (1, 32, 40, 3), 2),
    (True, (2, 5, 7, 3), 1),
]


@pytest.mark.parametrize("upsampled,shape,out", CASES)
def test_fast_forms_agree_with_the_reference_in_value_and_gradient(upsampled, shape, out):
    x, k = (jnp.asarray(a) for a in _inputs(shape, out, sum(shape) + out + upsampled))
    fast = upsampled_reflect_conv3x3 if upsampled else reflect_conv3x3
    ref = upsampled_reflect_conv3x3_reference if upsampled else reflect_conv3x3_reference
    y, vjp = jax.vjp(jax.jit(fast), x, k)
    y_ref, vjp_ref = jax.vjp(ref, x, k)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-4)
    g = jnp.asarray(np.random.default_rng(5).normal(size=y_ref.shape), jnp.float32)
    for got, want in zip(vjp(g), vjp_ref(g)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * float(jnp.abs(want).max()))
