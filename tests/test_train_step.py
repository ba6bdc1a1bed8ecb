"""The pure train step: data parallelism over 2 CPU devices, the NaN guard, loss sanity."""
from __future__ import annotations

import json
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _train_helpers import env_with_cache, random_batch, run_module
from dnet_jax.config import Config
from dnet_jax.networks import Networks
from dnet_jax.train_state import create_state, make_optimizer
from dnet_jax.train_step import compile_train_step, make_mesh, objective, replicate, shard_batch

H, W, B = 64, 192, 2

TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, "tests")
    from _train_helpers import random_batch
    from dnet_jax.config import Config
    from dnet_jax.networks import Networks
    from dnet_jax.train_state import create_state, make_optimizer
    from dnet_jax.train_step import compile_train_step, make_mesh, replicate, shard_batch
    assert jax.device_count() == 2, jax.devices()
    cfg = Config(height=64, width=192, batch_size=4, weights_init="scratch")
    nets = Networks(cfg)
    tx = make_optimizer(cfg, 10)
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))
    batch = random_batch(4, 64, 192, seed=1)
    out = {}
    for n in (1, 2):
        mesh = make_mesh(jax.devices()[:n])
        state = replicate(create_state(variables, tx, 0), mesh)
        step = compile_train_step(nets, tx, mesh)
        state, m = step(state, shard_batch(batch, mesh), jax.random.PRNGKey(3))
        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
        stats = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.batch_stats)]
        out[n] = (float(m["loss"]), leaves, stats)
    l1, p1, s1 = out[1]
    l2, p2, s2 = out[2]
    dp = max(float(np.max(np.abs(a - b))) for a, b in zip(p1, p2))
    ds = max(float(np.max(np.abs(a - b))) for a, b in zip(s1, s2))
    print(json.dumps({"loss1": l1, "loss2": l2, "max_param_diff": dp, "max_stat_diff": ds}))
    """
)


def test_two_devices_equal_one_device(tmp_path):
    """One step on 2 CPU devices == the same global batch on 1 device (loss, params, BN stats)."""
    env = env_with_cache(tmp_path / "xla", XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = run_module(["-c", TWO_DEVICE_SCRIPT], env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert np.isfinite(res["loss1"])
    assert abs(res["loss1"] - res["loss2"]) <= 1e-5 * max(1.0, abs(res["loss1"]))
    assert res["max_param_diff"] <= 1e-5
    assert res["max_stat_diff"] <= 1e-5


@pytest.fixture(scope="module")
def setup():
    cfg = Config(height=H, width=W, batch_size=B, weights_init="scratch")
    nets = Networks(cfg)
    tx = make_optimizer(cfg, 10)
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))
    mesh = make_mesh(jax.devices()[:1])
    step = compile_train_step(nets, tx, mesh)
    return cfg, nets, tx, variables, mesh, step


def test_step_finite_and_updates(setup):
    cfg, nets, tx, variables, mesh, step = setup
    state = replicate(create_state(variables, tx, 0), mesh)
    before = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
    state, m = step(state, shard_batch(random_batch(B, H, W), mesh), jax.random.PRNGKey(1))
    assert bool(m["finite"]) and np.isfinite(float(m["loss"]))
    after = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
    assert int(state.step) == 1
    assert any(np.max(np.abs(a - b)) > 0 for a, b in zip(before, after))


def test_nan_pixel_triggers_guard_and_keeps_state(setup):
    cfg, nets, tx, variables, mesh, step = setup
    state = replicate(create_state(variables, tx, 0), mesh)
    before = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
    batch = random_batch(B, H, W)
    for k in ("color_aug", "color_0"):
        batch[k][0, 0, 5, 7, 1] = np.nan
    state, m = step(state, shard_batch(batch, mesh), jax.random.PRNGKey(1))
    assert not bool(m["finite"])
    after = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
    assert all(np.array_equal(a, b) for a, b in zip(before, after))


def test_identity_sources_give_zero_photometric(setup):
    """Sources equal to the target: the auto-masked minimum (identity candidate) is ~0."""
    cfg, nets, tx, variables, mesh, step = setup
    batch = random_batch(B, H, W)
    for k in ["color_aug"] + [f"color_{s}" for s in range(4)]:
        batch[k][:, 1:] = batch[k][:, :1]
    dev = {k: jnp.asarray(v) for k, v in batch.items()}
    loss, (aux, _) = objective(nets, variables["params"], variables["batch_stats"], dev,
                               jax.random.PRNGKey(0), train=False)
    assert float(jnp.max(aux["photometric"])) < 1e-4
    assert np.isfinite(float(loss))
