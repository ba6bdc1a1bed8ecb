"""The learned metric scale s (``--dgc_loss_target scale``): the DGC loss trains s alone.

Truths used: a monocular objective is invariant to a joint rescaling of depth and translation, so
the networks' updates must be bit-for-bit those of the run without the DGC loss; Adam's first
update is −lr · sign(g); and ``min_s mean_i |log(s · h_i / h_R)|`` is the median of h_R / h_i
(closed-form road scenes, each frame's depth divided by its own c_i).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from _train_helpers import random_batch
from dnet_jax import camera, dgc
from dnet_jax.config import Config
from dnet_jax.data import planar_scene
from dnet_jax.geometry import disp_to_depth
from dnet_jax.inference.predictor import Predictor, make_predictor
from dnet_jax.models.networks import Networks
from dnet_jax.training.state import create_state, make_optimizer
from dnet_jax.training.step import (
    compile_train_step,
    device_batch,
    dgc_loss_term,
    make_mesh,
    replicate,
    shard_batch,
)

pytestmark = pytest.mark.slow  # compiles train steps with the metric-scale loss

H, W, B = 64, 192, 2
MIN_D, MAX_D = 0.1, 100.0


def _cfg(weight: float, **kw) -> Config:
    return Config(
        height=H,
        width=W,
        batch_size=B,
        weights_init="scratch",
        dgc_loss_weight=weight,
        dgc_loss_min_ground_ratio=0.0,
        **kw,
    ).validate()


@pytest.fixture(scope="module")
def two_steps():
    """One production step each, from the same weights and batch: without and with the loss."""
    batch = random_batch(B, H, W, seed=1)
    key = jax.random.PRNGKey(3)
    mesh = make_mesh(jax.devices()[:1])
    variables = jax.tree_util.tree_map(
        np.asarray, Networks(_cfg(0.0).model).init(jax.random.PRNGKey(0))
    )
    out = {}
    for w in (0.0, 1.0):
        cfg = _cfg(w, dgc_loss_method="paper")  # a random net's depth has no ground plane to fit
        nets = Networks(cfg.model)
        v = variables
        if cfg.learns_metric_scale:
            v = {**variables, "params": {**variables["params"], "metric": {"log_s": np.float32(0)}}}
        tx = make_optimizer(cfg, 10)
        state = replicate(create_state(v, tx, 0), mesh)  # donated to the step
        new, metrics = compile_train_step(cfg, nets, tx, mesh)(state, shard_batch(batch, mesh), key)
        out[w] = (cfg, nets, v, new, metrics)
    return batch, out


def test_networks_train_exactly_as_without_the_loss(two_steps):
    _, out = two_steps
    plain, with_loss = out[0.0][3].params, out[1.0][3].params
    assert set(with_loss) == {"depth", "pose", "metric"} and "metric" not in plain
    for a, b in zip(
        jax.tree_util.tree_leaves({k: plain[k] for k in ("depth", "pose")}),
        jax.tree_util.tree_leaves({k: with_loss[k] for k in ("depth", "pose")}),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(out[1.0][4]["dgc_loss"]) > 0


def test_first_step_moves_log_s_by_the_metric_lr_towards_h_R(two_steps):
    """log s after Adam's first step = −metric_scale_lr · sign(mean_i sign(log(h_i / h_R))), h_i
    from the DGC loss on the same forward pass's depth."""
    batch, out = two_steps
    cfg, nets, v, new, _ = out[1.0]
    dev = {k: jnp.asarray(a) for k, a in device_batch(batch).items()}
    disps, _, _ = nets.forward(v["params"], v["batch_stats"], dev, True)
    depth = disp_to_depth(disps[0], cfg.min_depth, cfg.max_depth)[1]
    _, aux = dgc.dgc_scale_loss(
        depth, batch["K_0"], cfg.cam_height, min_ground_ratio=0.0, method=cfg.dgc_loss_method
    )
    valid = np.asarray(aux.valid)
    assert valid.all()
    g = np.mean(np.sign(np.log(np.asarray(aux.cam_height_est)[valid] / cfg.cam_height)))
    assert g != 0
    log_s = float(new.params["metric"]["log_s"])
    np.testing.assert_allclose(log_s, -cfg.metric_scale_lr * np.sign(g), rtol=1e-4)


def test_exported_weights_carry_the_learned_scale(two_steps, tmp_path):
    from dnet_jax.training.weights_folder import write_weights_folder

    _, out = two_steps
    cfg, _, _, new, _ = out[1.0]
    write_weights_folder(cfg, new, tmp_path / "weights")
    pred = make_predictor(tmp_path / "weights")
    np.testing.assert_allclose(pred.metric_scale, np.exp(float(new.params["metric"]["log_s"])))
    cfg0, _, _, new0, _ = out[0.0]
    write_weights_folder(cfg0, new0, tmp_path / "plain")
    assert make_predictor(tmp_path / "plain").metric_scale is None


def _road_disparity(c: float) -> np.ndarray:
    """(H, W, 1) sigmoid disparity of an exact level road 1.65 m below the camera (backdrop at
    20 m), its depth divided by c."""
    K = camera.intrinsics(H, W)
    depth = planar_scene.render(K, (H, W), 1.65, far=20.0).depth / c
    return ((1.0 / depth - 1.0 / MAX_D) / (1.0 / MIN_D - 1.0 / MAX_D))[..., None]


def test_learned_scale_converges_to_the_median_of_the_frames_scales():
    """Three frames scaled down by c = 2, 3 and 12: s → the median 3, not the geometric mean 4.16
    or the mean 5.67. Optimised with the production optimiser's metric-scale path."""
    cs = (2.0, 3.0, 12.0)
    cfg = _cfg(1.0, metric_scale_lr=0.02)
    disp0 = jnp.asarray(np.stack([_road_disparity(c) for c in cs]), jnp.float32)
    K4 = jnp.asarray(np.broadcast_to(camera.intrinsics(H, W, homogeneous=True), (3, 4, 4)))
    tx = make_optimizer(cfg, 10**6)
    params = {"metric": {"log_s": jnp.zeros((), jnp.float32)}}

    @jax.jit
    def step(carry, _):
        p, opt = carry
        g = jax.grad(lambda q: dgc_loss_term(cfg, disp0, K4, q["metric"]["log_s"]))(p)
        upd, opt = tx.update(g, opt, p)
        return (optax.apply_updates(p, upd), opt), p["metric"]["log_s"]

    (_, _), trace = jax.lax.scan(step, (params, tx.init(params)), None, length=300)
    s_final = float(np.exp(np.mean(np.asarray(trace)[-50:])))
    assert abs(s_final / 3.0 - 1) < 0.03, s_final


def test_predictor_reports_the_learned_metric_depth():
    cfg = _cfg(0.0)
    v = Networks(cfg.model).init(jax.random.PRNGKey(0), H, W)
    depth_vars = {"params": v["params"]["depth"], "batch_stats": v["batch_stats"]["depth"]}
    img = np.random.default_rng(0).random((1, H, W, 3)).astype(np.float32)
    weights = {"depth": depth_vars, "meta": {"num_layers": 18, "dcp": True, "metric_scale": 2.5}}
    out = make_predictor(weights)(img)
    np.testing.assert_allclose(out["depth_learned_metric"], 2.5 * np.asarray(out["depth"]))
    assert "depth_learned_metric" not in Predictor(depth_vars)(img)
    with pytest.raises(ValueError, match="metric_scale"):
        Predictor(depth_vars, metric_scale=-1.0)
