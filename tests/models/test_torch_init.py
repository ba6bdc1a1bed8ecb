"""A from-scratch network starts from PyTorch's distributions (torch.nn.Conv2d defaults for the
decoders, torchvision's kaiming_normal(fan_out) for the ResNet convs), checked against those
formulas on the initialised variables."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.models import DepthNet, PoseNet


@pytest.fixture(scope="module")
def depth_vars():
    return jax.jit(DepthNet(18, True).init)(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3)))


def _leaves(tree):
    return {
        jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(tree)
    }


def test_encoder_convs_are_kaiming_normal_fan_out(depth_vars):
    enc = _leaves(depth_vars["params"]["encoder"])
    kernels = {k: v for k, v in enc.items() if k.endswith("['kernel']") and v.size > 5000}
    assert len(kernels) >= 15
    for k, w in kernels.items():
        kh, kw, _, c_out = w.shape
        want = np.sqrt(2.0 / (kh * kw * c_out))
        assert abs(w.std() / want - 1) < 0.08, (k, w.std(), want)
        assert abs(w.mean()) < 0.1 * want, k


def test_decoder_convs_are_torch_defaults(depth_vars):
    dec = _leaves(depth_vars["params"]["decoder"])
    n = 0
    for k, w in dec.items():
        if not k.endswith("['kernel']"):
            continue
        fan_in = int(np.prod(w.shape[:-1]))
        bound = 1 / np.sqrt(fan_in)
        b = dec[k.replace("kernel", "bias")]
        assert np.abs(w).max() <= bound * (1 + 1e-6) and np.abs(b).max() <= bound * (1 + 1e-6), k
        if w.size > 5000:  # uniform: std = bound / sqrt(3)
            assert abs(w.std() / (bound / np.sqrt(3)) - 1) < 0.08, (k, w.std())
            n += 1
        if b.size >= 16:
            assert b.std() > 0.3 * bound, k  # not zeros (flax's default)
    assert n >= 5


def test_pose_decoder_convs_are_torch_defaults():
    v = jax.jit(PoseNet("separate_resnet", 18, 2, 1).init)(
        jax.random.PRNGKey(1), jnp.zeros((1, 64, 64, 6))
    )
    dec = _leaves(v["params"])
    heads = {k: w for k, w in dec.items() if "pose_" in k or "squeeze" in k}
    assert any("squeeze" in k for k in heads)
    for k, w in heads.items():
        if k.endswith("['kernel']"):
            fan_in = int(np.prod(w.shape[:-1]))
            assert np.abs(w).max() <= (1 + 1e-6) / np.sqrt(fan_in), k
            assert np.abs(w).max() > 0.9 / np.sqrt(fan_in), k
