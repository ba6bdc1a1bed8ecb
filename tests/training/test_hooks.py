"""The training loop's periodic hooks: when they run, what they see, and that they do not change
what is trained."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from _train_helpers import POSECNN_S0, TINY_TRAIN
from dnet_jax.config import Config
from dnet_jax.training.hooks import Hook, every


def test_every_is_due_at_the_multiples_and_the_last_step():
    assert [s for s in range(1, 11) if every(3, 10)(s)] == [3, 6, 9, 10]
    assert [s for s in range(1, 7) if every(2, 6)(s)] == [2, 4, 6]
    assert [s for s in range(1, 6) if every(0, 5)(s)] == [5]


@pytest.mark.slow  # two short in-process training runs
def test_a_hook_sees_each_due_step_and_leaves_training_unchanged(tmp_path):
    from dnet_jax.data import synthetic_kitti
    from dnet_jax.training import loop
    from dnet_jax.weights.store import load_weights

    root = tmp_path / "syn"
    synthetic_kitti.generate(root, drives=3, frames=6, height=96, width=320, seed=3)
    flags = {**TINY_TRAIN, **POSECNN_S0, "scales": (0,)}
    base = dict(data_path=str(root), steps=4, log_frequency=1000, save_frequency=1000, **flags)
    seen = []

    def record(ctx):
        seen.append((ctx.step, int(np.asarray(ctx.state.step)), sorted(ctx.metrics)))

    runs = {}
    for name, hooks in (("hooked", [Hook(every(3, 4), record, at_start=True)]), ("plain", [])):
        cfg = Config(log_dir=str(tmp_path), model_name=name, **base).validate()
        assert loop.run(cfg, hooks=hooks)["step"] == 4
        w = load_weights(tmp_path / name / "weights")
        runs[name] = jax.tree_util.tree_leaves({"depth": w["depth"], "pose": w["pose"]})
    assert [(s, k) for s, k, _ in seen] == [(0, 0), (3, 3), (4, 4)]
    assert seen[0][2] == [] and "loss" in seen[1][2] and "per_scale" in seen[1][2]
    for a, b in zip(runs["hooked"], runs["plain"]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
