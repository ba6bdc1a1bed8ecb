"""Property tests of dnet_jax.geometry against closed forms and independent numpy code."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dnet_jax import geometry as G

B, H, W = 2, 12, 16
PROP = settings(max_examples=25, deadline=None, derandomize=True)
seeds = st.integers(0, 2**31 - 1)

# One compiled function per operation; shapes are fixed so each compiles once.
_backproject = jax.jit(G.backproject)
_project = jax.jit(G.project)
_warp = jax.jit(G.inverse_warp)
_coords = jax.jit(G.reprojection_coords)
_sample = jax.jit(G.bilinear_sample)
_rot = jax.jit(G.rot_from_axisangle)
_tfp = jax.jit(G.transformation_from_parameters, static_argnames=("invert",))
_d2d = jax.jit(G.disp_to_depth, static_argnums=(1, 2))


def random_K(rng, height=H, width=W, batch=B):
    """Pinhole intrinsics (batch, 4, 4) in pixels, float32."""
    K = np.zeros((batch, 4, 4), np.float32)
    K[:, 0, 0] = rng.uniform(10.0, 300.0, batch)
    K[:, 1, 1] = rng.uniform(10.0, 300.0, batch)
    K[:, 0, 2] = rng.uniform(0.0, width, batch)
    K[:, 1, 2] = rng.uniform(0.0, height, batch)
    K[:, 2, 2] = K[:, 3, 3] = 1.0
    return K


def random_scene(seed):
    """``(rng, K, depth)``: the generator of ``seed``, ``random_K(rng)`` and a depth map
    (B, H, W, 1) uniform in [0.5, 80] m, float32."""
    rng = np.random.default_rng(seed)
    K = random_K(rng)
    return rng, K, rng.uniform(0.5, 80.0, (B, H, W, 1)).astype(np.float32)


def pixel_uv(height=H, width=W):
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


# ---------------------------------------------------------------------------------------------
# back-projection / projection / warping
# ---------------------------------------------------------------------------------------------
@PROP
@given(seed=seeds)
def test_project_backproject_is_identity_on_pixels(seed):
    _, K, depth = random_scene(seed)
    points = _backproject(depth, np.linalg.inv(K))
    np.testing.assert_allclose(np.asarray(points[..., 2:]), depth, rtol=1e-6)  # z of P is D
    pix = np.asarray(_project(points, K))
    u, v = pixel_uv()
    np.testing.assert_allclose(pix[..., 0], np.broadcast_to(u, (B, H, W)), atol=2e-3)
    np.testing.assert_allclose(pix[..., 1], np.broadcast_to(v, (B, H, W)), atol=2e-3)


@PROP
@given(seed=seeds)
def test_identity_pose_warp_returns_source(seed):
    rng, K, depth = random_scene(seed)
    src = rng.uniform(0.0, 1.0, (B, H, W, 3)).astype(np.float32)
    T = np.broadcast_to(np.eye(4, dtype=np.float32), (B, 4, 4))
    np.testing.assert_allclose(np.asarray(_warp(src, depth, T, K)), src, atol=2e-4)


@PROP
@given(seed=seeds, du=st.integers(-3, 3), dv=st.integers(-3, 3), z=st.floats(0.5, 50.0))
def test_translation_shifts_fronto_parallel_plane_by_f_t_over_z(seed, du, dv, z):
    """Plane Z = z, pose t = (tx, ty, 0): a target pixel lands at (u + fx tx / z, v + fy ty / z)."""
    rng = np.random.default_rng(seed)
    K = random_K(rng)
    src = rng.uniform(0.0, 1.0, (B, H, W, 3)).astype(np.float32)
    depth = np.full((B, H, W, 1), z, np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, 0, 3] = du * z / K[:, 0, 0]
    T[:, 1, 3] = dv * z / K[:, 1, 1]
    warped = np.asarray(_warp(src, depth, T, K))
    # Interior: target pixels whose shifted position stays inside the source image.
    vs = slice(max(0, -dv), H - max(0, dv))
    us = slice(max(0, -du), W - max(0, du))
    expect = src[:, max(0, dv) : H + min(0, dv), max(0, du) : W + min(0, du)]
    np.testing.assert_allclose(warped[:, vs, us], expect, atol=5e-4)


@PROP
@given(seed=seeds, du=st.floats(-3.5, 3.5), z=st.floats(0.5, 50.0))
def test_subpixel_translation_interpolates_linearly(seed, du, z):
    rng = np.random.default_rng(seed)
    K = random_K(rng)
    src = rng.uniform(0.0, 1.0, (B, H, W, 1)).astype(np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, 0, 3] = du * z / K[:, 0, 0]
    warped = np.asarray(_warp(src, np.full((B, H, W, 1), z, np.float32), T, K))[..., 0]
    u = np.arange(W) + du
    inside = (u >= 0) & (u <= W - 1)
    u0 = np.clip(np.floor(u), 0, W - 1).astype(int)
    u1 = np.clip(u0 + 1, 0, W - 1)
    frac = u - np.floor(u)
    s = src[..., 0].astype(np.float64)
    expect = s[:, :, u0] * (1 - frac) + s[:, :, u1] * frac
    np.testing.assert_allclose(warped[:, :, inside], expect[:, :, inside], atol=5e-4)


@PROP
@given(seed=seeds, tz=st.floats(-0.4, 2.0), z=st.floats(1.0, 30.0))
def test_forward_translation_scales_about_principal_point(seed, tz, z):
    """Plane Z = z, t = (0, 0, tz·z): u' = cx + (u − cx) / (1 + tz), likewise v'."""
    rng = np.random.default_rng(seed)
    K = random_K(rng)
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, 2, 3] = tz * z
    pix = np.asarray(_coords(np.full((B, H, W, 1), z, np.float32), T, K))
    u, v = pixel_uv()
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    np.testing.assert_allclose(pix[..., 0], cx + (u - cx) / (1 + tz), atol=2e-3)
    np.testing.assert_allclose(pix[..., 1], cy + (v - cy) / (1 + tz), atol=2e-3)


# ---------------------------------------------------------------------------------------------
# bilinear sampling == grid_sample(padding_mode="border", align_corners=True)
# ---------------------------------------------------------------------------------------------
def grid_sample_border_align_corners_np(image, grid):
    """numpy port of grid_sample's border/align_corners=True path.

    image (B, H, W, C); grid (B, h, w, 2) normalised to [−1, 1] (x first). Un-normalise with
    (size − 1), clip to the border, then take the four corners with in-bounds checks.
    """
    b, height, width, c = image.shape
    out = np.zeros(grid.shape[:-1] + (c,), np.float64)
    ix = np.clip((grid[..., 0] + 1) / 2 * (width - 1), 0, width - 1)
    iy = np.clip((grid[..., 1] + 1) / 2 * (height - 1), 0, height - 1)
    ix_nw, iy_nw = np.floor(ix), np.floor(iy)
    corners = [
        (ix_nw, iy_nw, (ix_nw + 1 - ix) * (iy_nw + 1 - iy)),
        (ix_nw + 1, iy_nw, (ix - ix_nw) * (iy_nw + 1 - iy)),
        (ix_nw, iy_nw + 1, (ix_nw + 1 - ix) * (iy - iy_nw)),
        (ix_nw + 1, iy_nw + 1, (ix - ix_nw) * (iy - iy_nw)),
    ]
    bidx = np.arange(b).reshape(b, 1, 1)
    for cx, cy, wgt in corners:
        ok = (cx >= 0) & (cx <= width - 1) & (cy >= 0) & (cy <= height - 1)
        xi = np.where(ok, cx, 0).astype(int)
        yi = np.where(ok, cy, 0).astype(int)
        out += np.where(ok[..., None], image[bidx, yi, xi] * wgt[..., None], 0.0)
    return out


@PROP
@given(seed=seeds, integer_coords=st.booleans())
def test_bilinear_sample_matches_grid_sample_border_align_corners(seed, integer_coords):
    rng = np.random.default_rng(seed)
    image = rng.uniform(-1.0, 1.0, (B, H, W, 3)).astype(np.float32)
    # Coordinates well outside the image on every side, and (sometimes) exactly on pixel centres/edges.
    pix = np.stack(
        [rng.uniform(-6.0, W + 5.0, (B, 7, 9)), rng.uniform(-6.0, H + 5.0, (B, 7, 9))], -1
    )
    if integer_coords:
        pix = np.round(pix)
        pix[:, 0, 0] = (W - 1, H - 1)
        pix[:, 0, 1] = (0, 0)
    pix = pix.astype(np.float32)
    grid = np.stack(
        [
            2 * pix[..., 0].astype(np.float64) / (W - 1) - 1,
            2 * pix[..., 1].astype(np.float64) / (H - 1) - 1,
        ],
        -1,
    )
    expect = grid_sample_border_align_corners_np(image.astype(np.float64), grid)
    np.testing.assert_allclose(np.asarray(_sample(image, pix)), expect, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# rotations and pose parameters
# ---------------------------------------------------------------------------------------------
def expm_skew_np(v):
    """exp([v]×) by its Taylor series in float64 (an independent route to Rodrigues)."""
    S = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], np.float64)
    out, term = np.eye(3), np.eye(3)
    for k in range(1, 40):
        term = term @ S / k
        out = out + term
    return out


axisangles = st.tuples(*[st.floats(-2.0, 2.0)] * 3)


@PROP
@given(v=axisangles)
def test_rot_from_axisangle_is_a_proper_rotation_equal_to_expm(v):
    v = np.asarray(v, np.float32)
    R4 = np.asarray(_rot(v[None]))[0].astype(np.float64)
    R = R4[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert abs(np.linalg.det(R) - 1.0) < 1e-5
    np.testing.assert_allclose(R4[3], [0, 0, 0, 1])
    np.testing.assert_allclose(R4[:3, 3], 0)
    if np.linalg.norm(v) > 1e-3:
        np.testing.assert_allclose(R, expm_skew_np(v.astype(np.float64)), atol=2e-5)
        np.testing.assert_allclose(R @ v, v, atol=1e-5)  # the axis is fixed


def test_rot_from_axisangle_zero_is_identity():
    np.testing.assert_allclose(np.asarray(_rot(np.zeros((1, 3), np.float32)))[0], np.eye(4), atol=0)


@PROP
@given(v=axisangles, t=st.tuples(*[st.floats(-5.0, 5.0)] * 3))
def test_transformation_from_parameters_and_its_inverse(v, t):
    aa = np.asarray(v, np.float32)[None]
    tr = np.asarray(t, np.float32)[None]
    M = np.asarray(_tfp(aa, tr, invert=False))[0].astype(np.float64)
    Minv = np.asarray(_tfp(aa, tr, invert=True))[0].astype(np.float64)
    R = np.asarray(_rot(aa))[0, :3, :3].astype(np.float64)
    np.testing.assert_allclose(M[:3, :3], R, atol=1e-6)  # M = [R | t]: rotate, then translate
    np.testing.assert_allclose(M[:3, 3], tr[0], atol=1e-6)
    np.testing.assert_allclose(M[3], [0, 0, 0, 1])
    np.testing.assert_allclose(Minv, np.linalg.inv(M), atol=1e-4)
    np.testing.assert_allclose(Minv @ M, np.eye(4), atol=1e-4)


def test_rot_from_axisangle_gradient_is_finite_at_zero():
    grad = jax.grad(
        lambda a: jnp.sum(G.transformation_from_parameters(a, jnp.ones(3), invert=True))
    )(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(grad)))


# ---------------------------------------------------------------------------------------------
# disparity <-> depth
# ---------------------------------------------------------------------------------------------
@PROP
@given(seed=seeds, min_depth=st.floats(0.01, 1.0), max_depth=st.floats(10.0, 200.0))
def test_disp_to_depth_closed_form(seed, min_depth, max_depth):
    rng = np.random.default_rng(seed)
    disp = rng.uniform(0.0, 1.0, (B, H, W, 1))
    disp[0, 0, 0, 0], disp[0, 0, 1, 0] = 0.0, 1.0
    scaled, depth = _d2d(disp.astype(np.float32), min_depth, max_depth)
    expect = 1.0 / (1.0 / max_depth + (1.0 / min_depth - 1.0 / max_depth) * disp)
    np.testing.assert_allclose(np.asarray(depth), expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(scaled) * np.asarray(depth), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(depth)[0, 0, :2, 0], [max_depth, min_depth], rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# shapes, errors, jit
# ---------------------------------------------------------------------------------------------
def test_as_4x4_embeds_3x3_and_rejects_other_shapes():
    K3 = np.arange(9, dtype=np.float32).reshape(3, 3) + 1
    K4 = np.asarray(G.as_4x4(K3[None]))[0]
    np.testing.assert_array_equal(K4[:3, :3], K3)
    np.testing.assert_array_equal(K4[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(K4[:3, 3], 0)
    with pytest.raises(ValueError, match=r"\(2, 5\)"):
        G.as_4x4(np.zeros((2, 5)))


def test_scale_intrinsics_scales_rows_0_and_1():
    K = random_K(np.random.default_rng(0))
    Ks = np.asarray(G.scale_intrinsics(K, 0.5, 0.25))
    np.testing.assert_allclose(Ks[:, 0], K[:, 0] * 0.5)
    np.testing.assert_allclose(Ks[:, 1], K[:, 1] * 0.25)
    np.testing.assert_allclose(Ks[:, 2:], K[:, 2:])


def test_every_function_jits_and_matches_eager():
    rng = np.random.default_rng(1)
    K = random_K(rng)
    depth = rng.uniform(1.0, 10.0, (B, H, W, 1)).astype(np.float32)
    img = rng.uniform(0, 1, (B, H, W, 3)).astype(np.float32)
    aa = rng.normal(0, 0.1, (B, 3)).astype(np.float32)
    tr = rng.normal(0, 0.5, (B, 3)).astype(np.float32)
    T = np.asarray(G.transformation_from_parameters(aa, tr))
    inv_K = np.linalg.inv(K)
    pts = G.backproject(depth, inv_K)
    pix = G.project(pts, K, T)
    cases = [
        (G.disp_to_depth, (depth / 10, 0.1, 100.0), (1, 2)),
        (G.as_4x4, (K[:, :3, :3],), ()),
        (G.scale_intrinsics, (K, 0.5, 0.5), ()),
        (G.backproject, (depth, inv_K), ()),
        (G.transform_points, (pts, T), ()),
        (G.project, (pts, K, T), ()),
        (G.rot_from_axisangle, (aa,), ()),
        (G.translation_matrix, (tr,), ()),
        (G.transformation_from_parameters, (aa, tr, True), (2,)),
        (G.bilinear_sample, (img, pix), ()),
        (G.reprojection_coords, (depth, T, K), ()),
        (G.inverse_warp, (img, depth, T, K), ()),
    ]
    for fn, args, static in cases:
        eager = jax.tree.leaves(fn(*args))
        jitted = jax.tree.leaves(jax.jit(fn, static_argnums=static)(*args))
        for a, b in zip(eager, jitted):
            np.testing.assert_allclose(
                np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5, err_msg=fn.__name__
            )


def test_warp_gradients_are_finite():
    rng = np.random.default_rng(2)
    K = random_K(rng)
    img = rng.uniform(0, 1, (B, H, W, 3)).astype(np.float32)

    def f(depth, aa, tr):
        T = G.transformation_from_parameters(aa, tr)
        return jnp.mean(G.inverse_warp(img, depth, T, K))

    grads = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(
        rng.uniform(1, 10, (B, H, W, 1)).astype(np.float32),
        rng.normal(0, 0.05, (B, 3)).astype(np.float32),
        rng.normal(0, 0.3, (B, 3)).astype(np.float32),
    )
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
