"""``--pose_translation_gain``: the pose network's translation times the gain, rotation as is."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from dnet_jax.config import Config, ConfigError
from dnet_jax.models.networks import Networks


@pytest.mark.slow  # compiles the objective twice
def test_gain_scales_the_translation_only():
    cfg = Config(height=64, width=64, batch_size=2, weights_init="scratch")
    base = Networks(cfg.model)
    variables = base.init(jax.random.key(0))
    params, stats = variables["params"], variables["batch_stats"]
    rng = np.random.default_rng(0)
    batch = {"color_aug": rng.random((2, 3, 64, 64, 3)).astype(np.float32)}
    _, poses1, _ = base.forward(params, stats, batch, False)
    gained = Networks(dataclasses.replace(cfg, pose_translation_gain=3.0).model)
    _, poses3, _ = gained.forward(params, stats, batch, False)
    poses1, poses3 = np.asarray(poses1), np.asarray(poses3)
    assert np.abs(poses1[..., :3, 3]).max() > 0
    # T = [R | t] (pose j >= 0) or its inverse [Rᵀ | −Rᵀ t] (j < 0): R stays, t scales either way
    np.testing.assert_allclose(poses3[..., :3, :3], poses1[..., :3, :3], atol=1e-6)
    np.testing.assert_allclose(poses3[..., :3, 3], 3.0 * poses1[..., :3, 3], rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("gain", [0.0, -1.0])
def test_gain_must_be_positive(gain):
    with pytest.raises(ConfigError, match="--pose_translation_gain"):
        Config(pose_translation_gain=gain).validate()
