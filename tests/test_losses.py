"""Tests of dnet_jax.losses: per-pixel terms against independent numpy code, properties, and the
multi-scale total against closed forms."""

import functools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.lib.stride_tricks import sliding_window_view

from _train_helpers import REPO, subprocess_env
from dnet_jax import losses as L
from dnet_jax.geometry import transformation_from_parameters

PROP = settings(max_examples=20, deadline=None, derandomize=True)
seeds = st.integers(0, 2**31 - 1)
B, H, W, C = 2, 8, 12, 3

_ssim = jax.jit(L.ssim)
_pe = jax.jit(L.photometric_error, static_argnames=("no_ssim", "alpha"))
_smooth = jax.jit(L.smoothness)
_minrep = jax.jit(L.min_reprojection, static_argnames=("avg_reprojection",))
_total = jax.jit(L.total_loss, static_argnames=("config",))


# ---------------------------------------------------------------------------------------------
# independent numpy references (float64)
# ---------------------------------------------------------------------------------------------
def windows3_np(x):
    """(B, H, W, C) -> (B, H, W, C, 3, 3) windows of the reflection-padded image."""
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    return sliding_window_view(xp, (3, 3), axis=(1, 2))


def ssim_np(x, y):
    wx, wy = windows3_np(x.astype(np.float64)), windows3_np(y.astype(np.float64))
    mx, my = wx.mean(axis=(-1, -2)), wy.mean(axis=(-1, -2))
    vx, vy = wx.var(axis=(-1, -2)), wy.var(axis=(-1, -2))
    cxy = ((wx - mx[..., None, None]) * (wy - my[..., None, None])).mean(axis=(-1, -2))
    c1, c2 = 0.01**2, 0.03**2
    s = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return np.clip((1 - s) / 2, 0, 1)


def smoothness_np(disp, img):
    disp, img = disp.astype(np.float64), img.astype(np.float64)
    total = 0.0
    for b in range(disp.shape[0]):
        d = disp[b, ..., 0] / (disp[b, ..., 0].mean() + 1e-7)
        gray_dx = np.abs(np.diff(img[b], axis=1)).mean(-1)
        gray_dy = np.abs(np.diff(img[b], axis=0)).mean(-1)
        total += (np.abs(np.diff(d, axis=1)) * np.exp(-gray_dx)).sum() / (
            disp.shape[0] * gray_dx.size
        ) + (np.abs(np.diff(d, axis=0)) * np.exp(-gray_dy)).sum() / (disp.shape[0] * gray_dy.size)
    return total


def resize_bilinear_half_pixel_np(x, out_h, out_w):
    """torch F.interpolate(bilinear, align_corners=False), separably, on (B, h, w, C)."""

    def axis_weights(n_in, n_out):
        src = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        lam = src - i0
        M = np.zeros((n_out, n_in))
        M[np.arange(n_out), i0] += 1 - lam
        M[np.arange(n_out), i1] += lam
        return M

    My, Mx = axis_weights(x.shape[1], out_h), axis_weights(x.shape[2], out_w)
    return np.einsum("ph,bhwc,qw->bpqc", My, x.astype(np.float64), Mx)


def images(rng, shape=(B, H, W, C), lo=0.0, hi=1.0):
    return rng.uniform(lo, hi, shape).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# SSIM and photometric error
# ---------------------------------------------------------------------------------------------
@PROP
@given(seed=seeds)
def test_ssim_matches_numpy_windowed_statistics(seed):
    rng = np.random.default_rng(seed)
    x = images(rng)
    y = np.clip(x + rng.normal(0, 0.2, x.shape), 0, 1).astype(np.float32)
    np.testing.assert_allclose(np.asarray(_ssim(x, y)), ssim_np(x, y), atol=2e-5)


def test_ssim_gradient_with_shared_target_means_matches_numpy_differences():
    """∂/∂x Σ g·SSIM(x, y) with the target's local means pooled apart (and shared, as the loss
    does for every source) equals central differences of the float64 numpy SSIM."""
    rng = np.random.default_rng(5)
    x = rng.uniform(0.3, 0.7, (1, 5, 6, 2))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0.05, 0.95)
    g = rng.normal(size=x.shape)
    means = L.local_means(jnp.asarray(y, jnp.float32))
    got = jax.grad(lambda a: jnp.sum(L.ssim(a, jnp.asarray(y, jnp.float32), means) * g))(
        jnp.asarray(x, jnp.float32)
    )
    want = np.zeros_like(x)
    eps = 1e-6
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        want[i] = (np.sum(ssim_np(x + e, y) * g) - np.sum(ssim_np(x - e, y) * g)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-3 * np.abs(want).max())
    np.testing.assert_allclose(
        np.asarray(L.ssim(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), means)),
        ssim_np(x, y),
        atol=2e-5,
    )


@PROP
@given(seed=seeds, lo=st.floats(-3.0, 0.5), span=st.floats(0.01, 5.0))
def test_ssim_properties_zero_on_self_symmetric_bounded(seed, lo, span):
    rng = np.random.default_rng(seed)
    x, y = images(rng, lo=lo, hi=lo + span), images(rng, lo=lo, hi=lo + span)
    np.testing.assert_allclose(np.asarray(_ssim(x, x)), 0.0, atol=1e-5)
    sxy, syx = np.asarray(_ssim(x, y)), np.asarray(_ssim(y, x))
    np.testing.assert_allclose(sxy, syx, atol=1e-6)
    assert sxy.shape == (B, H, W, C)
    assert np.all(np.isfinite(sxy)) and sxy.min() >= 0.0 and sxy.max() <= 1.0


@PROP
@given(seed=seeds)
def test_photometric_error_formula_and_no_ssim(seed):
    rng = np.random.default_rng(seed)
    a, b = images(rng), images(rng)
    l1 = np.abs(a.astype(np.float64) - b).mean(-1, keepdims=True)
    expect = 0.85 * ssim_np(a, b).mean(-1, keepdims=True) + 0.15 * l1
    np.testing.assert_allclose(np.asarray(_pe(a, b)), expect, atol=2e-5)
    np.testing.assert_allclose(np.asarray(_pe(a, b, no_ssim=True)), l1, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(_pe(a, b, alpha=0.5)),
        0.5 * ssim_np(a, b).mean(-1, keepdims=True) + 0.5 * l1,
        atol=2e-5,
    )
    np.testing.assert_allclose(np.asarray(_pe(a, a)), 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# smoothness
# ---------------------------------------------------------------------------------------------
@PROP
@given(seed=seeds, c=st.floats(1e-3, 10.0))
def test_smoothness_zero_for_constant_disparity(seed, c):
    img = images(np.random.default_rng(seed))
    assert float(_smooth(np.full((B, H, W, 1), c, np.float32), img)) == pytest.approx(0.0, abs=1e-6)


@PROP
@given(seed=seeds, c=st.floats(0.01, 100.0))
def test_smoothness_matches_numpy_and_is_scale_invariant(seed, c):
    rng = np.random.default_rng(seed)
    disp, img = images(rng, (B, H, W, 1), 0.01, 1.0), images(rng)
    got = float(_smooth(disp, img))
    assert got == pytest.approx(smoothness_np(disp, img), rel=1e-5)
    # mean-normalised disparity: scaling d by c > 0 leaves L_s unchanged
    assert float(_smooth((disp * c).astype(np.float32), img)) == pytest.approx(got, rel=1e-4)


def test_smoothness_edges_reduce_the_penalty():
    rng = np.random.default_rng(3)
    disp = images(rng, (B, H, W, 1), 0.1, 1.0)
    flat = np.full((B, H, W, C), 0.5, np.float32)
    edges = images(rng)
    d0 = disp[..., 0].astype(np.float64)
    d = d0 / (d0.mean(axis=(1, 2), keepdims=True) + 1e-7)
    flat_expect = np.abs(np.diff(d, axis=2)).mean() + np.abs(np.diff(d, axis=1)).mean()
    assert float(_smooth(disp, flat)) == pytest.approx(flat_expect, rel=1e-5)  # e^0 = 1 weights
    assert float(_smooth(disp, edges)) < float(_smooth(disp, flat))


# ---------------------------------------------------------------------------------------------
# minimum reprojection and auto-masking
# ---------------------------------------------------------------------------------------------
@PROP
@given(seed=seeds, n=st.sampled_from([1, 2]))
def test_min_reprojection_is_at_most_each_candidate(seed, n):
    rng = np.random.default_rng(seed)
    reproj, ident = images(rng, (B, H, W, n)), images(rng, (B, H, W, n))
    m, mask, idx = map(np.asarray, _minrep(reproj, ident, jax.random.key(seed)))
    assert m.shape == mask.shape == (B, H, W, 1) and idx.shape == (B, H, W)
    assert np.all(m <= reproj)
    assert np.all(m <= ident + 1e-4)  # the identity candidates carry ~1e-5 noise
    np.testing.assert_allclose(m[..., 0], np.minimum(reproj.min(-1), ident.min(-1)), atol=1e-4)
    # the index points into [identity..., reprojection...] and the mask is "a reprojection won"
    combined = np.concatenate([ident, reproj], -1)
    np.testing.assert_allclose(np.take_along_axis(combined, idx[..., None], -1), m, atol=1e-4)
    np.testing.assert_array_equal(mask[..., 0], (idx >= n).astype(np.float32))
    # without auto-masking: the plain minimum over the warped candidates, all pixels kept
    m0, mask0, idx0 = map(np.asarray, _minrep(reproj, None, None))
    np.testing.assert_array_equal(m0[..., 0], reproj.min(-1))
    np.testing.assert_array_equal(mask0, 1.0)
    np.testing.assert_array_equal(idx0, reproj.argmin(-1))


def test_min_reprojection_gradient_goes_to_the_first_minimum_alone():
    """torch.min(dim)'s backward: the whole gradient to the returned index, the first of a tie
    (PyTorch 2.x gives [0, 1, 0, 0] for [0.5, 0.2, 0.2, 0.9]). No division by the number of
    equal candidates, which is 0/0 where XLA recomputes them in another kernel and rounds
    differently."""
    reproj = jnp.asarray(
        [[[[0.5, 0.2, 0.2, 0.9], [0.3, 0.3, 0.3, 0.3], [0.7, 0.6, 0.8, 0.1]]]], jnp.float32
    )  # (1, 1, 3, 4): a tie of two, a tie of all, a unique minimum
    grad = jax.grad(lambda r: jnp.sum(L.min_reprojection(r, None)[0]))(reproj)
    expected = np.zeros((1, 1, 3, 4), np.float32)
    expected[0, 0, 0, 1] = expected[0, 0, 1, 0] = expected[0, 0, 2, 3] = 1.0
    np.testing.assert_array_equal(np.asarray(grad), expected)


MIN_AT_O0_SCRIPT = """
import jax, jax.numpy as jnp, numpy as np
from dnet_jax import losses
rng = np.random.default_rng(0)
b, h, w = 4, 8, 24
disp = jnp.asarray(rng.uniform(0.3, 0.6, (b, h, w, 1)), jnp.float32)
colors = jnp.asarray(rng.uniform(0.0, 1.0, (b, 3, h, w, 3)), jnp.float32)
K = jnp.asarray(np.broadcast_to(
    [[0.58 * w, 0, 0.5 * w, 0], [0, 1.92 * h, 0.5 * h, 0], [0, 0, 1, 0], [0, 0, 0, 1]], (b, 4, 4)),
    jnp.float32)
poses = jnp.broadcast_to(jnp.eye(4), (b, 2, 4, 4)).at[..., 0, 3].set(0.01)
cfg = losses.LossConfig(disable_automasking=True)
f = lambda d: losses._photometric_at(d, colors, poses, K, None, cfg)[0]
g = np.asarray(jax.jit(jax.grad(f))(disp))
print(int(np.sum(~np.isfinite(g))), float(np.max(np.abs(g))))
"""


def test_photometric_gradient_is_finite_when_xla_compiles_at_o0():
    """The minimum of two warped candidates at 8x24, compiled with LLVM at -O0 (in a child
    process: XLA reads its flags once). With jnp.min's gradient, 646 of the 768 entries were NaN
    on the AVX2 CPU, and the train step skipped every update as non-finite."""
    env = subprocess_env()  # the test children's flags: CHILD_XLA_FLAGS
    assert "--xla_backend_optimization_level=0" in env["XLA_FLAGS"].split()
    r = subprocess.run(
        [sys.executable, "-c", MIN_AT_O0_SCRIPT],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    nonfinite, scale = r.stdout.split()
    assert int(nonfinite) == 0 and float(scale) > 0


@PROP
@given(seed=seeds)
def test_automask_keeps_moving_pixels_and_drops_static_ones(seed):
    """Static pixels: the unwarped source already matches (identity PE 0) -> masked out.
    Elsewhere the identity error is large and the warp explains the motion -> kept."""
    rng = np.random.default_rng(seed)
    static = rng.random((B, H, W)) < 0.4
    ident = np.where(static[..., None], 0.0, rng.uniform(0.5, 1.0, (B, H, W, 2))).astype(np.float32)
    reproj = rng.uniform(0.05, 0.4, (B, H, W, 2)).astype(np.float32)
    _, mask, _ = _minrep(reproj, ident, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(mask)[..., 0], (~static).astype(np.float32))


def test_identity_candidates_switch_off_under_a_traced_flag():
    """``identity_on`` False (the auto-mask warm-up): the static pixels' identity candidates can no
    longer win, so the result is the plain minimum over the warped candidates, every pixel kept
    (numpy's min over the reprojection errors); True: the auto-masked minimum as before. One
    compiled function serves both, the flag being an argument."""
    rng = np.random.default_rng(3)
    static = rng.random((B, H, W)) < 0.4
    ident = np.where(static[..., None], 0.0, rng.uniform(0.5, 1.0, (B, H, W, 2))).astype(np.float32)
    reproj = rng.uniform(0.05, 0.4, (B, H, W, 2)).astype(np.float32)
    f = jax.jit(lambda on: L.min_reprojection(reproj, ident, jax.random.key(0), identity_on=on))
    m_off, mask_off, idx_off = map(np.asarray, f(False))
    np.testing.assert_array_equal(m_off[..., 0], reproj.min(-1))
    np.testing.assert_array_equal(mask_off, 1.0)
    np.testing.assert_array_equal(idx_off, 2 + reproj.argmin(-1))
    m_on, mask_on, _ = map(np.asarray, f(True))
    np.testing.assert_array_equal(mask_on[..., 0], (~static).astype(np.float32))
    np.testing.assert_allclose(m_on[..., 0], np.where(static, 0.0, reproj.min(-1)), atol=1e-4)


def test_automask_noise_comes_from_the_key():
    rng = np.random.default_rng(0)
    reproj = images(rng, (B, H, W, 2))
    ident = np.zeros((B, H, W, 2), np.float32)
    a = np.asarray(_minrep(reproj, ident, jax.random.key(1))[0])
    b = np.asarray(_minrep(reproj, ident, jax.random.key(1))[0])
    c = np.asarray(_minrep(reproj, ident, jax.random.key(2))[0])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # min of two N(0, 1e-5²) draws: tiny, and negative on average (E = −1e-5/√π)
    assert 1e-7 < np.abs(a).max() < 1e-4 and -1e-5 < a.mean() < -2e-6
    with pytest.raises(ValueError, match="key"):
        L.min_reprojection(reproj, ident, None)


@PROP
@given(seed=seeds)
def test_avg_reprojection_takes_means_before_the_minimum(seed):
    rng = np.random.default_rng(seed)
    reproj, ident = images(rng, (B, H, W, 2)), images(rng, (B, H, W, 2))
    m, mask, _ = map(np.asarray, _minrep(reproj, ident, jax.random.key(0), avg_reprojection=True))
    np.testing.assert_allclose(m[..., 0], np.minimum(reproj.mean(-1), ident.mean(-1)), atol=1e-4)
    clear = np.abs(reproj.mean(-1) - ident.mean(-1)) > 1e-4  # away from noise-decided ties
    np.testing.assert_array_equal(mask[..., 0][clear], (reproj.mean(-1) < ident.mean(-1))[clear])
    m0, mask0, _ = map(np.asarray, _minrep(reproj, None, None, avg_reprojection=True))
    np.testing.assert_allclose(m0[..., 0], reproj.mean(-1), atol=1e-6)
    np.testing.assert_array_equal(mask0, 1.0)


# ---------------------------------------------------------------------------------------------
# upsampling convention of Monodepth2's full-resolution form
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("factor", [2, 4, 8])
def test_upsample_bilinear_is_torch_align_corners_false(factor):
    x = images(np.random.default_rng(factor), (2, 4, 6, 1))
    got = np.asarray(jax.jit(L.upsample_bilinear, static_argnums=(1, 2))(x, 4 * factor, 6 * factor))
    np.testing.assert_allclose(
        got, resize_bilinear_half_pixel_np(x, 4 * factor, 6 * factor), atol=1e-6
    )


# ---------------------------------------------------------------------------------------------
# the multi-scale total
# ---------------------------------------------------------------------------------------------
TB, TH, TW = 2, 32, 64
FRAMES = (0, -1, 1)


def intrinsics(batch=TB, f=40.0):
    K = np.tile(np.eye(4, dtype=np.float32), (batch, 1, 1))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = f, f, TW / 2, TH / 2
    return K


def downsample_np(x, s):
    """2^s box downsampling of (..., H, W, C) (any consistent pyramid will do for these tests)."""
    if s == 0:
        return x
    k = 2**s
    sh = x.shape
    return (
        x.reshape(sh[:-3] + (sh[-3] // k, k, sh[-2] // k, k, sh[-1]))
        .mean(axis=(-4, -2))
        .astype(np.float32)
    )


def pyramid(x, scales):
    return tuple(downsample_np(x, s) for s in scales)


def static_batch(rng, scales, n_frames=3):
    """Sources identical to the target, identity poses."""
    target = images(rng, (TB, 1, TH, TW, 3))
    frames = np.repeat(target, n_frames, axis=1)
    poses = np.tile(np.eye(4, dtype=np.float32), (TB, n_frames - 1, 1, 1))
    disp = images(rng, (TB, TH, TW, 1), 0.05, 0.95)
    return pyramid(disp, scales), pyramid(frames, scales), poses


ALL = (0, 1, 2, 3)


@pytest.mark.parametrize("full_res", [False, True], ids=["dnet", "monodepth2"])
def test_total_weights_photometric_by_v_s_and_smoothness_by_lambda_w_s(full_res):
    """Sources = target + c, identity pose, L1 only, no auto-mask: L_p,s = c at every scale.
    DNet: L = Σ (v_s c + λ w_s L_s,s) / N; Monodepth2: L = Σ (c + λ L_s,s / 2^s) / N (the
    reference trainer divides both by the number of scales N)."""
    rng = np.random.default_rng(5)
    c = 0.125
    target = images(rng, (TB, 1, TH, TW, 3), 0.2, 0.7)
    frames = np.concatenate([target, target + c, target - c], axis=1)
    poses = np.tile(np.eye(4, dtype=np.float32), (TB, 2, 1, 1))
    disp = images(rng, (TB, TH, TW, 1), 0.05, 0.95)
    disps, colors = pyramid(disp, ALL), pyramid(frames, ALL)
    lam = 0.1  # large enough that the smoothness weighting shows in the total
    cfg = L.LossConfig(
        scales=ALL,
        no_ssim=True,
        disable_automasking=True,
        full_res_multiscale=full_res,
        disparity_smoothness=lam,
    )
    loss, aux = _total(disps, colors, poses, intrinsics(), None, config=cfg)
    ls = np.array([smoothness_np(disps[i], colors[i][:, 0]) for i in range(4)])
    np.testing.assert_allclose(np.asarray(aux["photometric"]), c, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(aux["smoothness"]), ls, rtol=1e-5)
    w = 0.5 ** np.arange(4)
    expect = ((c * w.sum() if not full_res else 4 * c) + lam * (w * ls).sum()) / 4
    assert float(loss) == pytest.approx(expect, rel=1e-4)
    np.testing.assert_allclose(
        np.asarray(aux["per_scale"]), (w if not full_res else 1.0) * c + lam * w * ls, rtol=1e-4
    )


def shifted_plane_batch(rng, du, disp_value):
    """Fronto-parallel textured plane at the depth of ``disp_value``; frame −1 is the target moved
    by +du pixels (content at u appears at u + du), frame +1 by −du, with the matching translations."""
    target = images(rng, (TB, TH, TW, 3))
    src_m = np.roll(target, du, axis=2)  # src_m(u) = target(u − du)
    src_p = np.roll(target, -du, axis=2)  # src_p(u) = target(u + du)
    frames = np.stack([target, src_m, src_p], axis=1)
    z = 1.0 / (1 / 100.0 + (1 / 0.1 - 1 / 100.0) * disp_value)
    f = intrinsics()[0, 0, 0]
    poses = np.tile(np.eye(4, dtype=np.float32), (TB, 2, 1, 1))
    poses[:, 0, 0, 3] = du * z / f  # warped(u) = src_m(u + du) = target(u)
    poses[:, 1, 0, 3] = -du * z / f
    return frames, poses


def test_known_translation_warps_each_source_with_its_own_pose():
    du, d = 3, 0.05
    frames, poses = shifted_plane_batch(np.random.default_rng(6), du, d)
    cfg = L.LossConfig(scales=(0,), disable_automasking=True, return_warped=True)
    disp = np.full((TB, TH, TW, 1), d, np.float32)
    loss, aux = _total((disp,), (frames,), poses, intrinsics(), None, config=cfg)
    warped = np.asarray(aux["warped"])
    interior = slice(du, TW - du)
    np.testing.assert_allclose(warped[:, 0, :, interior], frames[:, 0, :, interior], atol=1e-4)
    np.testing.assert_allclose(warped[:, 1, :, interior], frames[:, 0, :, interior], atol=1e-4)
    for wrong in (0.5 * d, 2.0 * d):
        wrong_loss, _ = _total(
            (np.full_like(disp, wrong),), (frames,), poses, intrinsics(), None, config=cfg
        )
        assert float(loss) < 0.5 * float(wrong_loss)


def test_both_forms_agree_at_a_single_scale():
    frames, poses = shifted_plane_batch(np.random.default_rng(7), 2, 0.1)
    disp = images(np.random.default_rng(8), (TB, TH, TW, 1), 0.05, 0.2)
    cfg = L.LossConfig(scales=(0,), disable_automasking=True, return_warped=True)
    a, _ = _total((disp,), (frames,), poses, intrinsics(), None, config=cfg)
    b, _ = _total(
        (disp,),
        (frames,),
        poses,
        intrinsics(),
        None,
        config=L.LossConfig(
            scales=(0,), disable_automasking=True, return_warped=True, full_res_multiscale=True
        ),
    )
    assert float(a) == pytest.approx(float(b), rel=1e-6)


def test_monodepth2_form_warps_upsampled_disparity_at_full_resolution():
    """L_p at scale 1 of the full-resolution form == scale-0 L_p of the numpy-upsampled disparity."""
    rng = np.random.default_rng(9)
    frames, poses = shifted_plane_batch(rng, 2, 0.1)
    d1 = images(rng, (TB, TH // 2, TW // 2, 1), 0.05, 0.2)
    d0 = images(rng, (TB, TH, TW, 1), 0.05, 0.2)
    cfg = L.LossConfig(scales=(0, 1), disable_automasking=True, full_res_multiscale=True)
    _, aux = _total((d0, d1), pyramid(frames, (0, 1)), poses, intrinsics(), None, config=cfg)
    up = resize_bilinear_half_pixel_np(d1, TH, TW).astype(np.float32)
    single = L.LossConfig(scales=(0,), disable_automasking=True, return_warped=True)
    _, ref = _total((up,), (frames,), poses, intrinsics(), None, config=single)
    assert float(aux["photometric"][1]) == pytest.approx(float(ref["photometric"][0]), rel=1e-4)
    assert float(aux["photometric"][1]) != pytest.approx(float(aux["photometric"][0]), rel=1e-2)


def test_dnet_form_warps_at_each_scale_with_scaled_intrinsics():
    """Scale 1 of DNet's form sees half-size images and K/2: a 4-pixel full-res shift is 2 pixels
    there, so the correct depth explains scale 1 too (interior) and per-scale K equals derived K."""
    rng = np.random.default_rng(10)
    frames, poses = shifted_plane_batch(rng, 4, 0.05)
    disp = np.full((TB, TH, TW, 1), 0.05, np.float32)
    scales = (0, 1)
    cfg = L.LossConfig(scales=scales, disable_automasking=True, return_warped=True)
    K = intrinsics()
    K_half = K.copy()
    K_half[:, :2] /= 2
    colors = pyramid(frames, scales)
    a, aux = _total(pyramid(disp, scales), colors, poses, K, None, config=cfg)
    b, _ = _total(pyramid(disp, scales), colors, poses, (K, K_half), None, config=cfg)
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    wrong, aux_w = _total(pyramid(disp * 2, scales), colors, poses, K, None, config=cfg)
    assert float(aux["photometric"][1]) < 0.5 * float(aux_w["photometric"][1])


@pytest.fixture(scope="module", params=[False, True], ids=["dnet", "monodepth2"])
def loss_and_grad(request):
    """jit(value_and_grad) of the 4-scale total (auto-masking and SSIM on), compiled once per form.
    Differentiated w.r.t. what a training step learns through: the disparities and the pose
    parameters (axis-angle, t); the colours are data."""
    cfg = L.LossConfig(scales=ALL, full_res_multiscale=request.param)
    K = intrinsics(batch=1)

    def objective(disps, colors, aa, tr, key):
        poses = transformation_from_parameters(aa, tr)
        return L.total_loss(disps, colors, poses, K, key, config=cfg)

    return jax.jit(jax.value_and_grad(objective, argnums=(0, 2, 3), has_aux=True))


def test_total_loss_jits_and_has_finite_gradients(loss_and_grad):
    rng = np.random.default_rng(11)
    frames = images(rng, (1, 3, TH, TW, 3))
    disp = images(rng, (1, TH, TW, 1), 0.05, 0.95)
    aa = rng.normal(0, 0.02, (1, 2, 3)).astype(np.float32)
    tr = rng.normal(0, 0.1, (1, 2, 3)).astype(np.float32)
    (value, aux), grads = loss_and_grad(
        pyramid(disp, ALL), pyramid(frames, ALL), aa, tr, jax.random.key(0)
    )
    assert np.isfinite(float(value)) and float(value) > 0
    assert aux["photometric"].shape == aux["smoothness"].shape == (4,)
    assert aux["automask"].shape == (1, TH, TW, 1)
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)
    assert all(np.any(np.asarray(g) != 0) for g in leaves)


def test_static_scene_identity_pose_has_zero_photometric_term(loss_and_grad):
    """Sources = target, pose = identity (zero axis-angle and translation): L_p,s ≈ 0 at every
    scale and the auto-mask drops almost every pixel (identity and warp tie up to the noise)."""
    rng = np.random.default_rng(4)
    frames = np.repeat(images(rng, (1, 1, TH, TW, 3)), 3, axis=1)
    disp = images(rng, (1, TH, TW, 1), 0.05, 0.95)
    zeros = np.zeros((1, 2, 3), np.float32)
    (value, aux), (g_disp, _, g_tr) = loss_and_grad(
        pyramid(disp, ALL), pyramid(frames, ALL), zeros, zeros, jax.random.key(1)
    )
    assert np.all(np.abs(np.asarray(aux["photometric"])) < 1e-4)
    assert np.all(np.asarray(aux["smoothness"]) > 0)
    # The axis-angle gradient is left out here: see test_geometry's xfail on the zero axis-angle.
    for g in jax.tree.leaves((g_disp, g_tr)):
        assert np.all(np.isfinite(np.asarray(g)))


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    disps, colors, poses = static_batch(np.random.default_rng(13), (0, 1))
    cfg = L.LossConfig(scales=(0, 1))
    key = jax.random.key(0)
    K = intrinsics()
    with pytest.raises(ValueError, match="frame_ids"):
        L.total_loss(disps, tuple(c[:, :2] for c in colors), poses, K, key, config=cfg)
    with pytest.raises(ValueError, match="poses"):
        L.total_loss(disps, colors, poses[:, :1], K, key, config=cfg)
    with pytest.raises(ValueError, match="disps has 1 entries"):
        L.total_loss(disps[:1], colors, poses, K, key, config=cfg)
    with pytest.raises(ValueError, match="H/2"):
        L.total_loss(
            (disps[0], disps[0][:, :8, :16]),
            (colors[0], colors[0][:, :, :8, :16]),
            poses,
            K,
            key,
            config=cfg,
        )
    with pytest.raises(ValueError, match="key"):
        L.total_loss(disps, colors, poses, K, None, config=cfg)
    with pytest.raises(ValueError, match="no entry for scale"):
        L.total_loss({0: disps[0]}, colors, poses, K, key, config=cfg)
    with pytest.raises(ValueError, match="frame_ids"):
        L.LossConfig(frame_ids=(-1, 0, 1))
    with pytest.raises(ValueError, match="min_depth"):
        L.LossConfig(min_depth=0.0)
    with pytest.raises(ValueError, match="scale 0"):
        L.LossConfig(scales=(1, 2), full_res_multiscale=True)


def test_mappings_by_scale_and_keyword_overrides_are_accepted():
    frames, poses = shifted_plane_batch(np.random.default_rng(14), 2, 0.1)
    disp = images(np.random.default_rng(15), (TB, TH, TW, 1), 0.05, 0.2)
    cfg = L.LossConfig(scales=(0,), disable_automasking=True, return_warped=True)
    ref, _ = _total((disp,), (frames,), poses, intrinsics(), None, config=cfg)
    by_keyword = jax.jit(functools.partial(L.total_loss, scales=(0,), disable_automasking=True))
    got, aux = by_keyword({0: disp}, {0: frames}, poses, intrinsics())
    assert float(got) == pytest.approx(float(ref), rel=1e-6)
    assert "warped" not in aux
