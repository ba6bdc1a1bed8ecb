"""PoseCNN's depth-scaled translation (Monodepth2 / DNet's ``generate_images_pred``).

Each scale s warps a temporal source with T_s = T(axisangle, t · m_s, invert), where
m_s[b] = mean_{H,W} 1/D_s[b] is sample b's mean inverse depth at the resolution scale s warps at
(its own in DNet's form, the upsampled one in Monodepth2's). Checked against numpy (own Rodrigues,
own bilinear upsampling): the poses themselves, the loss of every scale, the training objective's
wiring (posecnn scaled, separate_resnet and the stereo pose untouched), and the gradient that
reaches the depth through m_s.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _train_helpers import random_batch, scratch_config

from dnet_jax import losses as L
from dnet_jax.config import Config
from dnet_jax.geometry import disp_to_depth
from dnet_jax.models.pose import POSE_MODEL_TYPES
from dnet_jax.models.networks import Networks
from dnet_jax.training.step import loss_config, objective

pytestmark = pytest.mark.slow  # compiles the objective with each pose network

B, H, W = 2, 32, 96
SCALES = (0, 1, 2, 3)
FRAMES = (0, -1, 1, "s")
TEMPORAL = (-1, 1)
MIN_DEPTH, MAX_DEPTH = 0.1, 100.0
CFG_ON = L.LossConfig(frame_ids=FRAMES, scales=SCALES, scale_translation_by_inv_depth=True)
CFG_OFF = dataclasses.replace(CFG_ON, scale_translation_by_inv_depth=False)

_total = jax.jit(L.total_loss, static_argnames=("config",))


# ---------------------------------------------------------------------------------------------
# independent numpy references (float64)
# ---------------------------------------------------------------------------------------------
def rodrigues_np(v):
    """Axis-angle (3,) -> (3, 3): R = cos θ I + (1 − cos θ) a aᵀ + sin θ [a]×, a = v/(θ + 1e-7)."""
    v = np.asarray(v, np.float64)
    theta = np.linalg.norm(v)
    a = v / (theta + 1e-7)
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.cos(theta) * np.eye(3) + (1 - np.cos(theta)) * np.outer(a, a) + np.sin(theta) * cross


def pose_np(aa, t, invert):
    """[R | t], or its inverse [Rᵀ | −Rᵀ t]: (4, 4)."""
    R, t = rodrigues_np(aa), np.asarray(t, np.float64)
    if invert:
        R, t = R.T, -R.T @ t
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def upsample_np(x, f):
    """(B, h, w, 1) -> (B, f·h, f·w, 1): bilinear, half-pixel centres, border clamped
    (``F.interpolate(mode="bilinear", align_corners=False)``), one axis at a time."""

    def weights(n):
        src = np.clip((np.arange(n * f) + 0.5) / f - 0.5, 0, n - 1)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n - 1)
        M = np.zeros((n * f, n))
        np.add.at(M, (np.arange(n * f), i0), 1 - (src - i0))
        np.add.at(M, (np.arange(n * f), i1), src - i0)
        return M

    My, Mx = weights(x.shape[1]), weights(x.shape[2])
    return np.einsum("ph,bhwc,qw->bpqc", My, x.astype(np.float64), Mx)


def mean_inv_depth_np(disp):
    """m[b] = mean_{H,W} 1 / D[b], D = 1 / (1/max + (1/min − 1/max) σ): (B,)."""
    depth = 1.0 / (1 / MAX_DEPTH + (1 / MIN_DEPTH - 1 / MAX_DEPTH) * disp.astype(np.float64))
    return (1.0 / depth).mean(axis=(1, 2, 3))


def expected_poses_np(aa, t, disp, stereo_T):
    """(B, 3, 4, 4), sources (-1, 1, 's'): T(aa, t·m, f < 0), m from ``disp``; stereo as given."""
    m = mean_inv_depth_np(disp)
    out = np.zeros((B, 3, 4, 4))
    for b in range(B):
        for j, f in enumerate(TEMPORAL):
            out[b, j] = pose_np(aa[b, j], t[b, j] * m[b], f < 0)
        out[b, 2] = stereo_T[b]
    return out


def unscaled_poses_np(aa, t, stereo_T):
    return np.stack(
        [
            np.stack(
                [pose_np(aa[b, 0], t[b, 0], True), pose_np(aa[b, 1], t[b, 1], False), stereo_T[b]]
            )
            for b in range(B)
        ]
    ).astype(np.float32)


def stereo_T_np():
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, 0, 3] = [0.1, -0.1]  # Monodepth2's ±0.1 baseline: a scaled copy would differ
    return T


def scale_disp(disp, s, full_res):
    """The disparity scale s warps with: its own, or upsampled to full resolution."""
    return upsample_np(disp, 2**s) if full_res and s else disp


# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def data():
    """One batch at 32x96 (4 frames with 's'), per-scale disparities whose level differs by sample
    (so sample b's m_b is not the batch mean), small random posecnn parameters."""
    rng = np.random.default_rng(0)
    batch = random_batch(B, H, W, frames=4, seed=1)
    batch["stereo_T"] = stereo_T_np()
    lo = np.array([0.02, 0.15])[:, None, None, None]
    hi = np.array([0.08, 0.45])[:, None, None, None]
    disps = {
        s: (lo + (hi - lo) * rng.random((B, H >> s, W >> s, 1))).astype(np.float32) for s in SCALES
    }
    aa = rng.normal(0, 0.02, (B, 2, 3))
    t = rng.normal(0, 0.05, (B, 2, 3))
    return {
        "batch": batch,
        "disps": disps,
        "aa": aa,
        "t": t,
        "key": jax.random.key(3),
        "colors": {s: batch[f"color_{s}"] for s in SCALES},
        "Ks": {s: batch[f"K_{s}"] for s in SCALES},
    }


def test_scaled_poses_equal_numpy_transform_of_scaled_translation(data):
    """scale_pose_translations(T(aa, t, inv), D_s) == T(aa, t·mean(1/D_s), inv) per sample; the
    stereo pose is bit-for-bit the given one."""
    stereo = data["batch"]["stereo_T"]
    unscaled = unscaled_poses_np(data["aa"], data["t"], stereo)
    for s in SCALES:
        for full_res in (False, True):
            disp = scale_disp(data["disps"][s], s, full_res)
            _, depth = disp_to_depth(jnp.asarray(disp, jnp.float32), MIN_DEPTH, MAX_DEPTH)
            got = np.asarray(
                L.scale_pose_translations(jnp.asarray(unscaled), depth, (True, True, False))
            )
            want = expected_poses_np(data["aa"], data["t"], disp, stereo)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
            np.testing.assert_array_equal(got[:, 2], stereo)
    m = mean_inv_depth_np(data["disps"][0])
    assert m[1] > 3 * m[0]  # a batch-mean or swapped m would fail the comparison above
    # 1/D is affine in σ, and bilinear ×2^s upsampling (half-pixel, clamped) keeps the mean: both
    # forms scale by the same m_s
    for s in SCALES[1:]:
        np.testing.assert_allclose(
            mean_inv_depth_np(upsample_np(data["disps"][s], 2**s)),
            mean_inv_depth_np(data["disps"][s]),
            rtol=1e-12,
        )
    assert np.abs(want[:, :2, :3, 3] - unscaled[:, :2, :3, 3]).min() > 1e-4


@pytest.mark.parametrize("full_res", [False, True], ids=["dnet", "monodepth2"])
def test_each_scale_warps_with_its_own_mean_inverse_depth(data, full_res):
    """L_p,s with the scaling on equals L_p,s of the unscaled loss given numpy's T_s, for every
    scale of both forms; the unscaled poses give another L_p,s."""
    on = dataclasses.replace(CFG_ON, full_res_multiscale=full_res)
    off = dataclasses.replace(on, scale_translation_by_inv_depth=False)
    stereo = data["batch"]["stereo_T"]
    unscaled = unscaled_poses_np(data["aa"], data["t"], stereo)
    args = (data["disps"], data["colors"])
    _, aux_on = _total(*args, unscaled, data["Ks"], data["key"], config=on)
    _, aux_raw = _total(*args, unscaled, data["Ks"], data["key"], config=off)
    got, raw = np.asarray(aux_on["photometric"]), np.asarray(aux_raw["photometric"])
    for i, s in enumerate(SCALES):
        T_s = expected_poses_np(
            data["aa"], data["t"], scale_disp(data["disps"][s], s, full_res), stereo
        ).astype(np.float32)
        _, aux_s = _total(*args, T_s, data["Ks"], data["key"], config=off)
        assert float(aux_s["photometric"][i]) == pytest.approx(float(got[i]), rel=2e-6), s
        assert abs(raw[i] - got[i]) > 1e-3 * got[i], s


def test_gradient_reaches_the_depth_through_the_translation(data):
    """d L / d σ with m_s differentiated, minus the same with stop_gradient(m_s), is the term
    through the translation: uniform over each sample's pixels, as ∂m_b/∂σ_p = (1/min − 1/max)/(HW),
    equal to (∂L/∂c_b / m_b)(1/min − 1/max)/(HW) for t → c_b·stop(m_b)·t, and not negligible."""
    cfg_on = dataclasses.replace(CFG_ON, scales=(0,))
    cfg_off = dataclasses.replace(cfg_on, scale_translation_by_inv_depth=False)
    poses = jnp.asarray(unscaled_poses_np(data["aa"], data["t"], data["batch"]["stereo_T"]))
    colors, K, key = [data["colors"][0]], [data["Ks"][0]], data["key"]

    def loss_on(disp):
        return L.total_loss([disp], colors, poses, K, key, cfg_on)[0]

    def loss_stopped(disp, c):
        m = jax.lax.stop_gradient(
            jnp.mean(1.0 / disp_to_depth(disp, MIN_DEPTH, MAX_DEPTH)[1], axis=(1, 2, 3))
        )
        factor = jnp.stack([m * c, m * c, jnp.ones(B)], axis=1)  # sources (-1, 1, 's')
        scaled = poses.at[..., :3, 3].multiply(factor[..., None])
        return L.total_loss([disp], colors, scaled, K, key, cfg_off)[0]

    disp = jnp.asarray(data["disps"][0])
    v_on, g_on = jax.jit(jax.value_and_grad(loss_on))(disp)
    stopped = jax.jit(jax.value_and_grad(loss_stopped, argnums=(0, 1)))
    v_off, (g_off, g_c) = stopped(disp, jnp.ones(B))
    assert float(v_on) == pytest.approx(float(v_off), rel=1e-6)
    diff = np.asarray(g_on - g_off, np.float64)
    m = mean_inv_depth_np(data["disps"][0])
    want = np.asarray(g_c, np.float64) / m * (1 / MIN_DEPTH - 1 / MAX_DEPTH) / (H * W)
    # not negligible: the translation path's share of d L / d(uniform shift of σ_b) against the
    # direct path's gradient mass (measured 0.7 % and 1.3 %)
    assert np.all(H * W * np.abs(want) > 1e-3 * np.abs(np.asarray(g_off)).sum(axis=(1, 2, 3)))
    np.testing.assert_allclose(
        diff,
        np.broadcast_to(want[:, None, None, None], diff.shape),
        rtol=1e-3,
        atol=1e-3 * np.abs(want).max(),
    )


@pytest.mark.parametrize("pose_model_type", POSE_MODEL_TYPES)
def test_loss_config_scales_posecnn_only(pose_model_type):
    cfg = loss_config(Config(pose_model_type=pose_model_type))
    assert cfg.scale_translation_by_inv_depth == (pose_model_type == "posecnn")
    if pose_model_type != "posecnn":  # exactly the configuration from before the scaling
        assert cfg == dataclasses.replace(cfg, scale_translation_by_inv_depth=False)


@pytest.mark.parametrize("pose_model_type", ["posecnn", "separate_resnet"])
def test_objective_scales_posecnn_and_leaves_separate_resnet(data, pose_model_type):
    """The training objective's L_p,s against the unscaled loss: with numpy's T_s from the raw
    posecnn outputs (and ≠ the unscaled poses), or with forward's separate_resnet poses as they
    are (the path before the scaling)."""
    cfg = scratch_config(H, W, B, use_stereo=True, pose_model_type=pose_model_type)
    assert loss_config(cfg) == dataclasses.replace(
        CFG_OFF, scale_translation_by_inv_depth=(pose_model_type == "posecnn")
    )
    nets = Networks(cfg.model)
    variables = nets.init(jax.random.key(0))
    params, stats = variables["params"], variables["batch_stats"]
    batch = {k: jnp.asarray(v) for k, v in data["batch"].items()}

    @jax.jit
    def run(params, stats, batch, key):
        disps, poses, _ = nets.forward(params, stats, batch, False)
        _, (aux, _) = objective(cfg, nets, params, stats, batch, key, train=False)
        raw = None
        if pose_model_type == "posecnn":  # the pose net's own outputs, pairs in temporal order
            c = batch["color_aug"]
            raw = [
                nets.pose.apply(
                    {"params": params["pose"]},
                    jnp.concatenate([c[:, a], c[:, b]], axis=-1),
                    train=False,
                )
                for a, b in ((1, 0), (0, 2))
            ]  # (I_-1, I_0), (I_0, I_1)
        return disps, poses, aux["photometric"], raw

    disps, poses, photo, raw = jax.device_get(run(params, stats, batch, data["key"]))
    disps = {s: disps[s] for s in SCALES}
    args = (disps, data["colors"], data["Ks"], data["key"])
    _, aux_old = _total(disps, data["colors"], poses, data["Ks"], data["key"], config=CFG_OFF)
    old = np.asarray(aux_old["photometric"])
    if pose_model_type == "separate_resnet":
        np.testing.assert_allclose(photo, old, rtol=2e-6)
        return
    aa = np.stack([raw[0][0][:, 0], raw[1][0][:, 0]], axis=1)
    t = np.stack([raw[0][1][:, 0], raw[1][1][:, 0]], axis=1)
    stereo = data["batch"]["stereo_T"]
    np.testing.assert_allclose(poses, unscaled_poses_np(aa, t, stereo), rtol=1e-5, atol=1e-7)
    for i, s in enumerate(SCALES):
        T_s = expected_poses_np(aa, t, disps[s], stereo).astype(np.float32)
        _, aux_s = _total(args[0], args[1], T_s, args[2], args[3], config=CFG_OFF)
        assert float(aux_s["photometric"][i]) == pytest.approx(float(photo[i]), rel=2e-6), s
        assert abs(old[i] - photo[i]) > 1e-5 * photo[i], s
