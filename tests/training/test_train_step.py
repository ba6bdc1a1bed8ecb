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
from dnet_jax.models.networks import Networks
from dnet_jax.training.state import create_state, make_optimizer
from dnet_jax.training.step import compile_train_step, make_mesh, objective, replicate, shard_batch

H, W, B = 64, 192, 2

TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, "tests")
    from _train_helpers import grad_capturing, random_batch
    from dnet_jax.config import Config
    from dnet_jax.models.networks import Networks
    from dnet_jax.training.state import create_state, make_optimizer
    from dnet_jax.training.step import compile_train_step, make_mesh, replicate, shard_batch
    assert jax.device_count() == 2, jax.devices()
    cfg = Config(height=64, width=192, batch_size=4, weights_init="scratch", disable_automasking=True)
    nets = Networks(cfg.model)
    tx = grad_capturing(make_optimizer(cfg, 10))  # the step's own gradients: opt_state[0]
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))
    batch = random_batch(4, 64, 192, seed=1)
    key = jax.random.PRNGKey(3)
    flat = lambda t: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree_util.tree_leaves(t)])
    out = {}
    for n in (1, 2):
        mesh = make_mesh(jax.devices()[:n])
        state = replicate(create_state(variables, tx, 0), mesh)
        state, m = compile_train_step(cfg, nets, tx, mesh)(state, shard_batch(batch, mesh), key)
        out[n] = dict(loss=float(m["loss"]), grads=flat(state.opt_state[0]), params=flat(state.params),
                      stats=flat(state.batch_stats))
    a, b = out[1], out[2]
    g_scale = float(np.max(np.abs(a["grads"])))
    # Adam's first step is lr·g/|g|: compare params only where g stands well above the measured
    # float32 disagreement between the two reductions (grad_rel_diff, asserted <= 5e-4 below)
    signal = np.abs(a["grads"]) > 1e-3 * g_scale
    print(json.dumps({
        "loss1": a["loss"], "loss2": b["loss"],
        "grad_rel_diff": float(np.max(np.abs(a["grads"] - b["grads"]))) / g_scale,
        "param_diff": float(np.max(np.abs(a["params"] - b["params"])[signal])),
        "signal_fraction": float(signal.mean()), "signal_count": int(signal.sum()),
        "stat_diff": float(np.max(np.abs(a["stats"] - b["stats"]))),
    }))
    """
)


@pytest.mark.slow  # two devices in a child process
def test_two_devices_equal_one_device(tmp_path):
    """One step on 2 CPU devices == the same global batch on 1 device.

    Loss, gradients and BatchNorm statistics are compared directly. Auto-masking is off here: at
    initialisation the predicted poses are ~0, so every warped image ties with its identity
    candidate to within the 1e-5 auto-mask noise, and float summation order alone decides the
    per-pixel minimum (a discontinuous gradient), on one device as on two. Updated parameters are
    compared where |g| > 1e-3·max|g|, well above float32 reduction noise: Adam's first update is
    lr·g/|g|, so a gradient that is zero in exact arithmetic (a bias before BatchNorm) takes a
    random sign ±lr from summation order alone, on one device as on two.
    """
    env = env_with_cache(tmp_path / "xla", XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = run_module(["-c", TWO_DEVICE_SCRIPT], env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert np.isfinite(res["loss1"])
    assert abs(res["loss1"] - res["loss2"]) <= 1e-5 * max(1.0, abs(res["loss1"]))
    # measured: below 1e-4 on an AVX-512 CPU, 2.5e-4 on an AVX2-only one
    assert res["grad_rel_diff"] <= 5e-4, res
    assert res["signal_count"] > 100_000, res  # the parameter comparison is not vacuous
    assert res["param_diff"] <= 1e-5, res
    assert res["stat_diff"] <= 1e-5, res


@pytest.fixture(scope="module")
def setup():
    cfg = Config(height=H, width=W, batch_size=B, weights_init="scratch")
    nets = Networks(cfg.model)
    tx = make_optimizer(cfg, 10)
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))
    mesh = make_mesh(jax.devices()[:1])
    step = compile_train_step(cfg, nets, tx, mesh)
    return cfg, nets, tx, variables, mesh, step


@pytest.fixture(scope="module")
def loss_of(setup):
    """``(loss, aux)`` of the objective (BatchNorm in training mode), jit-compiled once with the
    batch and key as arguments, for the tests that evaluate the loss outside the step."""
    cfg, nets = setup[0], setup[1]

    @jax.jit
    def fn(params, stats, batch, key):
        loss, (aux, _) = objective(cfg, nets, params, stats, batch, key)
        return loss, aux

    return fn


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


def test_identity_sources_give_zero_photometric(setup, loss_of):
    """Sources equal to the target: the auto-masked minimum (identity candidate) is ~0."""
    cfg, nets, tx, variables, mesh, step = setup
    batch = random_batch(B, H, W)
    for k in ["color_aug"] + [f"color_{s}" for s in range(4)]:
        batch[k][:, 1:] = batch[k][:, :1]
    dev = {k: jnp.asarray(v) for k, v in batch.items()}
    loss, aux = loss_of(variables["params"], variables["batch_stats"], dev, jax.random.PRNGKey(0))
    assert float(jnp.max(aux["photometric"])) < 1e-4
    assert np.isfinite(float(loss))


def test_automask_warmup_trains_without_identity_candidates_then_with_them(setup, loss_of):
    """The default config's first ``automask_warmup_steps`` steps minimise the loss without
    auto-masking's identity candidates, the later ones DNet's auto-masked loss: the production
    step's loss at step 0 and at step N equals the objective recomputed outside the step without
    and with auto-masking (a config with --disable_automasking gives the former independently)."""
    cfg, nets, tx, variables, mesh, step = setup
    n = cfg.resolved_automask_warmup_steps
    assert n > 0 and cfg.replace(use_stereo=True).resolved_automask_warmup_steps == 0
    batch = random_batch(B, H, W)
    for k in ["color_aug"] + [f"color_{s}" for s in range(4)]:  # a static top half
        rows = batch[k].shape[2] // 2
        batch[k][:, 1:, :rows] = batch[k][:, :1, :rows]
    dev = {k: jnp.asarray(v) for k, v in batch.items()}
    key = jax.random.PRNGKey(4)
    # a pose net that moves the camera ~0.2 m (its initial poses are ~0, and warping then changes
    # nothing, so both losses would agree): translation = 0.01 · the last 1x1 conv's bias
    variables = jax.tree_util.tree_map(np.array, variables)
    variables["params"]["pose"]["decoder"]["pose_2"]["bias"][3:6] = (10.0, 5.0, -20.0)
    masked = float(loss_of(variables["params"], variables["batch_stats"], dev, key)[0])
    plain_cfg = cfg.replace(disable_automasking=True)
    plain_nets = Networks(plain_cfg.model)
    plain = float(
        jax.jit(lambda p, s: objective(plain_cfg, plain_nets, p, s, dev, key)[0])(
            variables["params"], variables["batch_stats"]
        )
    )
    assert plain > masked * 1.05  # the static half's identity candidates win there
    for at, expected in ((0, plain), (n, masked)):
        state = create_state(variables, tx, 0).replace(step=jnp.asarray(at, jnp.int32))
        _, m = step(replicate(state, mesh), shard_batch(batch, mesh), key)
        assert float(m["loss"]) == pytest.approx(expected, rel=1e-5), at


@pytest.mark.slow  # compiles a second train step
def test_pose_warmup_freezes_depth_then_releases_it():
    """--pose_warmup_steps 1: step 0 moves only the pose net (depth params and BN stats bit-equal),
    step 1 moves the depth net too, by a fresh Adam's first update: m̂ = g, v̂ = g², so
    Δ = −lr·g/(|g| + ε), |Δ| = lr wherever |g| ≫ ε (a count shared with the pose net's would give
    bias-corrected moments of step 2 from one gradient: |Δ| ≈ 0.74·lr)."""
    cfg = Config(
        height=H,
        width=W,
        batch_size=B,
        weights_init="scratch",
        pose_warmup_steps=1,
        automask_warmup_steps=0,
    )
    nets = Networks(cfg.model)
    tx = make_optimizer(cfg, 10)
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))
    mesh = make_mesh(jax.devices()[:1])
    step = compile_train_step(cfg, nets, tx, mesh)
    state = replicate(create_state(variables, tx, 0), mesh)

    def leaves(t):
        return [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]

    batch = shard_batch(random_batch(B, H, W), mesh)
    history = [
        (
            leaves(state.params["depth"]),
            leaves(state.batch_stats["depth"]),
            leaves(state.params["pose"]),
        )
    ]
    for i in range(2):
        state, m = step(state, batch, jax.random.PRNGKey(i))
        assert bool(m["finite"])
        history.append(
            (
                leaves(state.params["depth"]),
                leaves(state.batch_stats["depth"]),
                leaves(state.params["pose"]),
            )
        )

    def changed(a, b):
        return sum(int(not np.array_equal(x, y)) for x, y in zip(a, b))

    (d0, s0, p0), (d1, s1, p1), (d2, s2, p2) = history
    assert changed(d0, d1) == 0 and changed(s0, s1) == 0  # frozen during the warm-up
    assert changed(p0, p1) > len(p0) // 2  # the pose net learns
    assert changed(d1, d2) > len(d1) // 2 and changed(s1, s2) > 0  # released afterwards
    # the depth gradient g of step 1, read from the depth's Adam moments after their one update
    # (m = (1 − β₁)·g, v = (1 − β₂)·g², both 0 before it), and a fresh Adam's first update
    adam = state.opt_state[0].inner_states["depth"].inner_state
    g = [np.asarray(m, np.float64) / 0.1 for m in leaves(adam.mu["depth"])]
    for gi, v in zip(g, leaves(adam.nu["depth"])):  # one gradient gave both moments
        np.testing.assert_allclose(v, 1e-3 * gi**2, rtol=1e-4, atol=1e-30)
    actual = np.concatenate([(b - a).ravel() for a, b in zip(d1, d2)])
    expected = np.concatenate([(-cfg.learning_rate * gi / (np.abs(gi) + 1e-8)).ravel() for gi in g])
    sel = np.abs(expected) > 0.1 * cfg.learning_rate
    ratio = actual[sel] / expected[sel]
    assert abs(np.median(ratio) - 1) < 1e-2 and np.mean(np.abs(ratio - 1) < 0.05) > 0.9, (
        np.percentile(ratio, [5, 50, 95])
    )


@pytest.mark.parametrize(
    "flag,value",
    [
        ("pose_warmup_steps", -1),
        ("automask_warmup_steps", -2),
        ("dgc_loss_s_max_deg", 0.0),
        ("dgc_loss_s_max_deg", 90.0),
        ("dgc_loss_min_ground_ratio", -0.1),
        ("dgc_loss_min_ground_ratio", 1.0),
        ("metric_scale_lr", 0.0),
    ],
)
def test_new_step_flags_reject_bad_values_naming_the_flag(flag, value):
    from dnet_jax.config import ConfigError

    with pytest.raises(ConfigError, match=f"^--{flag} {value}"):
        Config(**{flag: value}).validate()


def test_dgc_loss_min_ground_ratio_gates_the_frames_entering_the_loss():
    """A closed-form scene with little road: a wall at 20 m, and the road 1.65 m below the camera
    in the bottom rows of 6 columns only, the depth divided by c = 4. Its soft ground ratio is
    under the paper's 1.03 %: with that gate no frame enters the DGC loss (0); with
    --dgc_loss_min_ground_ratio 0 the loss is |log(h_est / h_R)| = log c."""
    from dnet_jax import camera, dgc
    from dnet_jax.training.step import dgc_loss_term

    assert Config().dgc_loss_min_ground_ratio == dgc.DEFAULT_MIN_GROUND_RATIO
    K = camera.intrinsics(H, W)
    v = np.arange(H, dtype=np.float64)[:, None] * np.ones((1, W))
    below = (v - K[1, 2]) / K[1, 1]  # tan of the ray's angle below the optical axis
    road = np.where(below > 0, 1.65 / np.maximum(below, 1e-9), np.inf)
    depth = np.full((H, W), 20.0)
    cols = slice(93, 99)
    depth[:, cols] = np.minimum(road[:, cols], 20.0)
    c = 4.0
    min_d, max_d = 0.1, 100.0
    disp = (c / depth - 1 / max_d) / (1 / min_d - 1 / max_d)  # disp_to_depth's inverse
    disp0 = jnp.asarray(disp[None, :, :, None], jnp.float32)
    K4 = jnp.asarray(camera.intrinsics(H, W, homogeneous=True)[None])
    _, aux = dgc.dgc_scale_loss(
        jnp.asarray(depth[None] / c, jnp.float32), K4, 1.65, min_ground_ratio=0.0, scale_only=True
    )
    assert 0.001 < float(aux.ground_ratio[0]) < dgc.DEFAULT_MIN_GROUND_RATIO
    out = {}
    for ratio in (dgc.DEFAULT_MIN_GROUND_RATIO, 0.0):
        cfg = Config(
            height=H,
            width=W,
            dgc_loss_weight=1.0,
            dgc_loss_min_ground_ratio=ratio,
            dgc_loss_scale_only=True,
            dgc_loss_method="paper",
            min_depth=min_d,
            max_depth=max_d,
        ).validate()
        out[ratio] = float(dgc_loss_term(cfg, disp0, K4))
    assert out[dgc.DEFAULT_MIN_GROUND_RATIO] == 0.0
    np.testing.assert_allclose(out[0.0], np.log(c), rtol=0.02)
