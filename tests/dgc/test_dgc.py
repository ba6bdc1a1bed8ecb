"""DGC scale recovery: reference parity, closed-form geometry properties, bad input, gradients.

Ground truth here is independent of dnet_jax.dgc: the reference fixture (TJ-IPLab/DNet's
ScaleRecovery run by PyTorch), depth maps of planes rendered in closed form (ray-plane
intersection in float64 numpy), and numpy sorts for the selection routines.
"""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from dnet_jax import dgc, geometry
from dnet_jax.data import planar_scene as ps

H, W = 48, 160  # every synthetic test uses this size, so each jitted function compiles once
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True)


# ------------------------------------------------------------------------------------------
# Closed-form scenes (float64 numpy, independent of the code under test).


def intrinsics(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def rays(K):
    return ps.pixel_rays(K, (H, W))


def ground_normal(pitch_deg, roll_deg):
    """Camera-frame unit normal of the ground for a camera pitched about X and rolled about Z."""
    return ps.camera_rotation(pitch_deg, roll_deg) @ np.array([0.0, 1.0, 0.0])


def render_ground(K, cam_h, pitch_deg, roll_deg, wall=60.0):
    """Depth of the ground plane n·P = h, closed by a fronto-parallel wall Z = ``wall``.

    A ray r = K⁻¹(u, v, 1) (r_z = 1) meets the plane at t = h / (n·r) when n·r > 0; depth = t_z = t.
    """
    n = ground_normal(pitch_deg, roll_deg)
    denom = rays(K) @ n
    with np.errstate(divide="ignore"):
        t = np.where(denom > 0, cam_h / np.where(denom > 0, denom, 1.0), np.inf)
    return np.minimum(t, wall).astype(np.float32)


def render_plane(K, n, d):
    """Depth of the plane n·P = d (every ray must hit it in front of the camera)."""
    denom = rays(K) @ n
    assert np.all(denom > 0.05)
    return (d / denom).astype(np.float32)


scene_st = st.fixed_dictionaries(
    {
        "fx": st.floats(80.0, 250.0),
        "fy_ratio": st.floats(0.9, 1.1),
        "dcx": st.floats(-5.0, 5.0),
        "dcy": st.floats(-3.0, 3.0),
        "cam_h": st.floats(0.5, 3.0),
        "pitch": st.floats(-3.0, 3.0),
        "roll": st.floats(-3.0, 3.0),
    }
)


def scene(p):
    K = intrinsics(p["fx"], p["fx"] * p["fy_ratio"], W / 2 + p["dcx"], H / 2 + p["dcy"])
    return render_ground(K, p["cam_h"], p["pitch"], p["roll"])[None], K


def sky_depth():
    """No ground: a fronto-parallel wall (normals along Z) at 10 m."""
    return np.full((1, H, W), 10.0, np.float32)


def ceiling_depth(K):
    """Horizontal plane 2 m *above* the camera: normals are vertical but every Y < 0."""
    n = np.array([0.0, -1.0, 0.0])
    denom = rays(K) @ n
    return (
        np.where(denom > 0, 2.0 / np.where(denom > 0, denom, 1.0), 30.0)
        .clip(max=30.0)
        .astype(np.float32)[None]
    )


K0 = intrinsics(120.0, 120.0, W / 2, H / 2)


@jax.jit
def normals_and_heights(depth, K):
    """The composable API on a (1, H, W) depth: (P, N, h = |N·P|), jitted once."""
    P = geometry.backproject(depth[..., None], jnp.linalg.inv(K.astype(jnp.float32)))
    N = dgc.surface_normals(P)
    return P, N, dgc.camera_heights(N, P)


# ------------------------------------------------------------------------------------------
# Parity with the reference implementation.


@pytest.fixture(scope="module")
def ref(fixtures_dir):
    path = fixtures_dir / "dnet_reference" / "expected.npz"
    with np.load(path) as z:
        return {
            k: z[k] for k in ("dgc_depth", "dgc_K", "dgc_normal", "dgc_ground_mask", "dgc_scale")
        }


def test_reference_parity_pipeline(ref):
    r = dgc.dgc_scale(ref["dgc_depth"][None], ref["dgc_K"], 1.65, return_normals=True)
    assert bool(r.valid[0]) and int(r.reason[0]) == 0
    assert np.abs(np.asarray(r.normals[0]) - ref["dgc_normal"]).max() < 1e-4
    mask = np.asarray(r.ground_mask[0])
    assert np.mean(mask == ref["dgc_ground_mask"]) >= 0.999
    border = np.ones(mask.shape, bool)
    border[1:-1, 1:-1] = False  # the reflect-padded ring is a small part of the 0.1 % budget
    assert np.mean(mask[border] == ref["dgc_ground_mask"][border]) >= 0.995
    assert abs(float(r.scale[0]) / float(ref["dgc_scale"]) - 1.0) < 1e-4
    assert float(r.ground_ratio[0]) == pytest.approx(ref["dgc_ground_mask"].mean(), rel=1e-3)


def test_reference_parity_building_blocks(ref):
    """The composable API (geometry.backproject -> surface_normals -> ground_mask ->
    camera_heights), with the lower median taken by numpy."""
    depth = ref["dgc_depth"][None, ..., None]
    inv_K = jnp.linalg.inv(jnp.asarray(ref["dgc_K"]))  # float32, as the reference's pinv
    P = geometry.backproject(depth, inv_K)
    N = dgc.surface_normals(P)
    assert np.abs(np.asarray(N[0]) - ref["dgc_normal"]).max() < 1e-4
    mask = np.asarray(dgc.ground_mask(N, P)[0])
    assert np.mean(mask == ref["dgc_ground_mask"]) >= 0.999
    h = np.asarray(dgc.camera_heights(N, P)[0])[mask]
    h_m = np.sort(h)[(h.size - 1) // 2]
    assert abs(float(dgc.scale_factor(1.65, h_m)) / float(ref["dgc_scale"]) - 1.0) < 1e-4


# ------------------------------------------------------------------------------------------
# Geometry properties.


@SETTINGS
@given(scene_st)
def test_recovers_camera_height_of_ground_plane(p):
    depth, K = scene(p)
    r = dgc.dgc_scale(depth, K, 1.65)
    assert bool(r.valid[0]), dgc.describe_reason(int(r.reason[0]))
    assert float(r.cam_height_est[0]) == pytest.approx(p["cam_h"], rel=1e-3)
    assert float(r.scale[0]) == pytest.approx(1.65 / p["cam_h"], rel=1e-3)
    assert float(r.ground_ratio[0]) > 0.2  # roughly the lower half of the image


@SETTINGS
@given(scene_st, st.floats(0.01, 100.0))
def test_scale_of_scaled_depth_is_inverse(p, c):
    depth, K = scene(p)
    s1 = float(dgc.dgc_scale(depth, K, 1.65).scale[0])
    sc = float(dgc.dgc_scale(depth * np.float32(c), K, 1.65).scale[0])
    assert sc * c == pytest.approx(s1, rel=1e-5)


@SETTINGS
@given(scene_st, st.integers(-6, 6), st.integers(0, 2**31 - 1))
def test_scale_equivariance_on_noisy_depth(p, k, seed):
    """Noise makes the median a genuine order statistic; with c = 2^k the scaled map is exact."""
    depth, K = scene(p)
    noise = np.random.default_rng(seed).normal(1.0, 0.002, depth.shape).astype(np.float32)
    depth = depth * noise
    c = np.float32(2.0**k)
    r1 = dgc.dgc_scale(depth, K, 1.65, min_ground_ratio=0.0)
    rc = dgc.dgc_scale(depth * c, K, 1.65, min_ground_ratio=0.0)
    assert np.array_equal(np.asarray(r1.ground_mask), np.asarray(rc.ground_mask))
    assert float(rc.scale[0]) * float(c) == pytest.approx(float(r1.scale[0]), rel=1e-6)


@SETTINGS
@given(
    st.floats(0.0, 30.0),  # tilt of the plane's normal from the optical axis (degrees)
    st.floats(0.0, 360.0),  # its azimuth
    st.floats(1.0, 20.0),  # distance d of the plane n·P = d
    st.floats(120.0, 250.0),
)
def test_normals_of_a_plane_equal_its_normal(tilt, azim, d, f):
    t, a = math.radians(tilt), math.radians(azim)
    n = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])
    K = intrinsics(f, f, W / 2 + 1.3, H / 2 - 0.7)
    depth = render_plane(K, n, d)[None]
    _, N, h = normals_and_heights(depth, K)
    assert np.abs(np.asarray(N)[0] - n).max() < 1e-4  # every pixel: interior and reflected border
    assert np.allclose(np.asarray(h)[0], d, rtol=1e-4)
    N2 = np.asarray(dgc.dgc_scale(depth, K, 1.65, return_normals=True).normals)[0]
    assert np.abs(N2 - n).max() < 1e-4


def test_ground_normal_sign_and_mask_rules():
    """Ground normals point down (+Y, away from the camera); the mask needs Y > 0 and the angle."""
    depth = render_ground(K0, 1.5, 0.0, 0.0)[None]
    P, N, _ = normals_and_heights(depth, K0)
    N = np.asarray(N)
    low = N[0, H // 2 + 5 :, 5:-5]
    assert np.allclose(low, [0.0, 1.0, 0.0], atol=1e-4)
    mask = np.asarray(dgc.ground_mask(N, P))[0]
    assert mask[H // 2 + 5 :].all() and not mask[: H // 2].any()
    # A plane tilted 10° is not ground at S_max = 5°, but is at S_max = 12°.
    P10, N10, _ = normals_and_heights(render_ground(K0, 1.5, 10.0, 0.0)[None], K0)
    assert not np.asarray(dgc.ground_mask(N10, P10, 5.0)).any()
    assert np.asarray(dgc.ground_mask(N10, P10, 12.0))[0, -10:].all()


# ------------------------------------------------------------------------------------------
# Selection routines against numpy.

NSEL = 257


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    st.lists(
        st.one_of(
            st.sampled_from([0.0, -0.0, 1.0, 1.0, -2.5, 7.0]),  # ties and signed zeros
            st.floats(-(2.0**100), 2.0**100, width=32, allow_subnormal=False),
        ),
        min_size=NSEL,
        max_size=NSEL,
    ),
    st.lists(st.booleans(), min_size=NSEL, max_size=NSEL),
)
def test_masked_lower_median_matches_numpy(values, mask):
    x = np.asarray(values, np.float32)
    m = np.asarray(mask)
    med, n = jax.jit(dgc.masked_lower_median)(x, m)
    assert int(n) == m.sum()
    if m.sum() == 0:
        assert float(med) == 0.0
    else:
        assert float(med) == np.sort(x[m])[(m.sum() - 1) // 2]


def test_masked_lower_median_even_count_is_lower():
    med, n = jax.jit(dgc.masked_lower_median)(
        jnp.array([4.0, 1.0, 3.0, 2.0]), jnp.array([True] * 4)
    )
    assert int(n) == 4 and float(med) == 2.0  # torch.median convention, not 2.5


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    st.lists(st.floats(0.0, 100.0, width=32), min_size=NSEL, max_size=NSEL),
    st.lists(st.integers(0, 5), min_size=NSEL, max_size=NSEL),
    st.sampled_from([0.0, 0.1, 0.25, 0.5, 0.75, 0.9]),
)
def test_weighted_quantile_matches_numpy(values, weights, q):
    x = np.asarray(values, np.float32)
    w = np.asarray(weights, np.float32)  # integer weights: every partial sum is exact
    got = float(jax.jit(dgc.weighted_quantile)(x, w, q))
    if w.sum() == 0:
        assert got == 0.0
        return
    order = np.argsort(x, kind="stable")
    cum = np.cumsum(w[order].astype(np.float64))
    thr = q * float(w.sum())
    # A cumulative sum exactly equal to q·Σw (0.9·650 = 585) is a tie that float32 rounding
    # inside XLA's fused jit decides either way; the selection is exact everywhere else.
    assume(np.min(np.abs(cum - thr)) > 1e-3)
    assert got == x[order][np.argmax(cum > thr)]


def test_compiled_dgc_has_no_sort():
    """The median is a selection: neither the evaluation nor the loss compiles a sort."""
    depth = render_ground(K0, 1.5, 0.0, 0.0)[None]
    hlo = jax.jit(lambda d: dgc.dgc_scale(d, K0, 1.65)).lower(depth).compile().as_text()
    assert "scatter" in hlo and not re.search(r"\bsort\(", hlo)
    loss = jax.jit(lambda d: dgc.dgc_scale_loss(d, K0, 1.65)[0]).lower(depth).compile().as_text()
    assert not re.search(r"\bsort\(", loss)


# ------------------------------------------------------------------------------------------
# Batching, jit, K forms, apply_scale.


def test_batch_flags_are_per_frame_and_k_forms_agree():
    g = render_ground(K0, 1.2, 1.0, -1.0)
    bad = g.copy()
    bad[3, 7] = np.nan
    depth = np.stack([g, sky_depth()[0], bad])
    r = dgc.dgc_scale(depth, K0, [1.65, 1.65, 1.65])
    assert r.valid.tolist() == [True, False, False]
    assert int(r.reason[1]) == dgc.REASON_FEW_GROUND and float(r.ground_ratio[1]) == 0.0
    assert int(r.reason[2]) & dgc.REASON_BAD_DEPTH
    single = dgc.dgc_scale(g[None], K0, 1.65)
    assert float(r.scale[0]) == float(single.scale[0])
    K4 = np.asarray(geometry.as_4x4(K0))
    for K in (K4, np.stack([K0] * 3), np.stack([K4] * 3)):
        assert np.array_equal(np.asarray(dgc.dgc_scale(depth, K, 1.65).scale), np.asarray(r.scale))
    r4 = dgc.dgc_scale(depth[..., None], K0, 1.65)  # (B, H, W, 1) depth
    assert np.array_equal(np.asarray(r4.scale), np.asarray(r.scale))


def test_runs_under_outer_jit_with_traced_camera_height():
    depth = render_ground(K0, 1.2, 0.0, 0.0)[None]
    f = jax.jit(lambda d, k, h: dgc.dgc_scale(d, k, h))
    r = f(depth, K0, jnp.float32(1.65))
    assert bool(r.valid[0]) and float(r.scale[0]) == pytest.approx(1.65 / 1.2, rel=1e-4)
    for h in (0.0, -1.0, np.nan):
        rb = f(depth, K0, jnp.float32(h))
        assert not bool(rb.valid[0]) and int(rb.reason[0]) & dgc.REASON_BAD_CAM_HEIGHT
        assert float(rb.scale[0]) == dgc.INVALID_SCALE
    # A user's vmap over single frames composes too (the internal conditional becomes a select).
    frames = np.stack([depth, sky_depth()])  # (2, 1, H, W)
    s = jax.vmap(lambda d: dgc.dgc_scale(d, K0, 1.65).scale[0])(frames)
    assert float(s[0]) == pytest.approx(1.65 / 1.2, rel=1e-4) and float(s[1]) == dgc.INVALID_SCALE


def test_apply_scale():
    depth = np.ones((2, H, W, 1), np.float32)
    out = np.asarray(dgc.apply_scale(depth, jnp.array([2.0, 3.0])))
    assert np.all(out[0] == 2.0) and np.all(out[1] == 3.0)
    assert np.all(np.asarray(dgc.apply_scale(depth[..., 0], 0.5)) == 0.5)
    with pytest.raises(ValueError, match="apply_scale"):
        dgc.apply_scale(depth, jnp.ones(3))


def test_metric_depth_round_trip():
    """D_abs = f_t · D_rel turns a relative map of a 1.2 m-high camera into one of 1.65 m."""
    rel = render_ground(K0, 1.2, 0.5, 0.5)[None]
    r = dgc.dgc_scale(rel, K0, 1.65)
    metric = dgc.apply_scale(rel, r.scale)
    assert float(dgc.dgc_scale(metric, K0, 1.65).cam_height_est[0]) == pytest.approx(1.65, rel=1e-4)


# ------------------------------------------------------------------------------------------
# Bad input.


def _finite_result(r):
    for x in (r.scale, r.cam_height_est, r.ground_ratio):
        assert np.all(np.isfinite(np.asarray(x)))


@pytest.mark.parametrize("which", ["wall", "ceiling"])
def test_all_sky_is_invalid_not_nan(which):
    depth = sky_depth() if which == "wall" else ceiling_depth(K0)
    r = dgc.dgc_scale(depth, K0, 1.65)
    assert not bool(r.valid[0]) and int(r.reason[0]) == dgc.REASON_FEW_GROUND
    assert float(r.ground_ratio[0]) == 0.0 and not np.asarray(r.ground_mask).any()
    assert float(r.scale[0]) == dgc.INVALID_SCALE and float(r.cam_height_est[0]) == 0.0
    _finite_result(r)
    loss, aux = dgc.dgc_scale_loss(depth, K0, 1.65)
    g = jax.grad(lambda d: dgc.dgc_scale_loss(d, K0, 1.65)[0])(jnp.asarray(depth))
    assert float(loss) == 0.0 and not bool(aux.valid[0])
    assert np.all(np.isfinite(np.asarray(g)))


def test_few_ground_points_is_invalid():
    depth = render_ground(K0, 1.5, 0.0, 0.0)[None]
    r = dgc.dgc_scale(depth, K0, 1.65, min_ground_ratio=0.9)
    assert not bool(r.valid[0]) and int(r.reason[0]) == dgc.REASON_FEW_GROUND
    assert float(r.scale[0]) == dgc.INVALID_SCALE
    assert float(r.cam_height_est[0]) == pytest.approx(1.5, rel=1e-3)  # still reported


@pytest.mark.parametrize("value", [np.nan, np.inf, -1.0, 0.0])
def test_bad_depth_is_flagged(value):
    depth = render_ground(K0, 1.5, 0.0, 0.0)[None]
    depth[0, 30, 40] = value
    r = dgc.dgc_scale(depth, K0, 1.65)
    assert not bool(r.valid[0]) and int(r.reason[0]) & dgc.REASON_BAD_DEPTH
    assert dgc.REASONS[dgc.REASON_BAD_DEPTH] in dgc.describe_reason(int(r.reason[0]))
    _finite_result(r)
    g = jax.grad(lambda d: dgc.dgc_scale_loss(d, K0, 1.65)[0])(jnp.asarray(depth))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize(
    "K", [np.zeros((3, 3)), np.diag([100.0, 0.0, 1.0]), np.full((3, 3), np.inf)]
)
def test_singular_k_is_flagged(K):
    depth = render_ground(K0, 1.5, 0.0, 0.0)[None]
    r = dgc.dgc_scale(depth, K, 1.65)
    assert not bool(r.valid[0]) and int(r.reason[0]) & dgc.REASON_BAD_K
    _finite_result(r)


@pytest.mark.parametrize("h", [0.0, -1.65, np.nan, np.inf, [1.65, -1.0]])
def test_bad_camera_height_raises(h):
    depth = np.ones((2, H, W), np.float32)
    with pytest.raises(ValueError, match="camera height"):
        dgc.dgc_scale(depth, K0, h)
    with pytest.raises(ValueError, match="camera height"):
        dgc.dgc_scale_loss(depth, K0, h)


@pytest.mark.parametrize(
    "depth_shape, K_shape, match",
    [
        ((H, W), (3, 3), "depth must be"),
        ((1, H, W, 2), (3, 3), "depth must be"),
        ((1, 3, W), (3, 3), "H, W >= 4"),
        ((1, H, W), (2, 2), "K must be"),
        ((2, H, W), (3, 3, 3), "K must be"),
        ((1, H, W), (3, 4), "K must be"),
    ],
)
def test_bad_shapes_raise(depth_shape, K_shape, match):
    with pytest.raises(ValueError, match=match):
        dgc.dgc_scale(np.ones(depth_shape, np.float32), np.ones(K_shape), 1.65)
    with pytest.raises(ValueError, match=match):
        dgc.dgc_scale_loss(np.ones(depth_shape, np.float32), np.ones(K_shape), 1.65)


def test_bad_options_raise():
    depth = np.ones((1, H, W), np.float32)
    with pytest.raises(ValueError, match="camera height must be a scalar"):
        dgc.dgc_scale(depth, K0, np.ones(3))
    with pytest.raises(ValueError, match="s_max_deg"):
        dgc.dgc_scale(depth, K0, 1.65, s_max_deg=95.0)
    with pytest.raises(ValueError, match="kind"):
        dgc.dgc_scale_loss(depth, K0, 1.65, kind="l3")
    with pytest.raises(ValueError, match="trim"):
        dgc.dgc_scale_loss(depth, K0, 1.65, trim=(0.8, 0.2))
    with pytest.raises(ValueError, match="temperatures"):
        dgc.dgc_scale_loss(depth, K0, 1.65, temperature=0.0)
    with pytest.raises(ValueError, match="points"):
        dgc.surface_normals(np.ones((H, W, 3)))


# ------------------------------------------------------------------------------------------
# Differentiable form.


@pytest.mark.parametrize(
    "kind, normal_grad", [("log_l1", False), ("log_l1", True), ("rel_l2", False)]
)
def test_loss_value_and_scale_gradient(kind, normal_grad):
    cam_h = 1.2
    rel = jnp.asarray(render_ground(K0, cam_h, 1.0, 0.5)[None])

    def loss_of(c):
        return dgc.dgc_scale_loss(rel * c, K0, 1.65, kind=kind, normal_grad=normal_grad)[0]

    loss, aux = dgc.dgc_scale_loss(rel, K0, 1.65, kind=kind)
    assert bool(aux.valid[0]) and float(aux.cam_height_est[0]) == pytest.approx(cam_h, rel=1e-3)
    if kind == "log_l1":
        assert float(loss) == pytest.approx(abs(math.log(cam_h / 1.65)), abs=1e-3)
        # h_est(c·D) = c·h_est(D): dL/dc = −1/c below the metric scale and +1/c above it.
        assert float(jax.grad(loss_of)(1.0)) == pytest.approx(-1.0, rel=1e-2)
        assert float(jax.grad(loss_of)(2.0)) == pytest.approx(0.5, rel=1e-2)
    else:
        assert float(loss) == pytest.approx((cam_h - 1.65) ** 2 / 1.65**2, rel=1e-2)
    assert float(loss_of(1.65 / cam_h)) == pytest.approx(0.0, abs=2e-3)


@pytest.mark.parametrize("weight_grad, normal_grad", [(False, False), (True, True)])
def test_loss_gradients_finite_on_random_input(weight_grad, normal_grad):
    rng = np.random.default_rng(0)
    ground = render_ground(K0, 1.5, 0.0, 0.0)
    depth = np.stack(
        [rng.uniform(0.5, 20.0, (H, W)), ground * rng.normal(1.0, 0.01, (H, W))]
    ).astype(np.float32)

    def f(d):
        return dgc.dgc_scale_loss(d, K0, 1.65, weight_grad=weight_grad, normal_grad=normal_grad)[0]

    loss, g = jax.jit(jax.value_and_grad(f))(jnp.asarray(depth))
    assert np.isfinite(float(loss))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) > 0


def test_scale_only_loss_gradient_is_a_uniform_relative_rescaling():
    """scale_only: same loss; ∂L/∂D = (dL/dlog c)/(H·W·D) with dL/dlog c from central differences
    of the loss under uniform scaling; the default gradient is concentrated on ground pixels."""
    rng = np.random.default_rng(4)
    rel = render_ground(K0, 1.2, 1.0, 0.5)
    rel = jnp.asarray((rel * np.exp(rng.normal(0, 0.01, rel.shape)))[None].astype(np.float32))

    def loss(d, so):
        return dgc.dgc_scale_loss(d, K0, 1.65, scale_only=so)[0]

    assert float(loss(rel, True)) == pytest.approx(float(loss(rel, False)), rel=1e-6)
    eps = 1e-3
    dl_dlogc = (
        float(loss(rel * math.exp(eps), False)) - float(loss(rel * math.exp(-eps), False))
    ) / (2 * eps)
    g = np.asarray(jax.grad(loss)(rel, True))
    want = dl_dlogc / (rel.size * np.asarray(rel))
    np.testing.assert_allclose(g, want, rtol=2e-2, atol=1e-12)
    g_default = np.asarray(jax.grad(loss)(rel, False))
    assert np.mean(g_default == 0) > 0.2  # the default gradient misses many pixels; scale_only none
    assert np.all(g != 0)
