"""The robust ground plane of DGC (``dgc_scale(..., method="robust")``) on closed-form scenes.

Truth comes from ``dnet_jax.data.planar_scene`` (ray-plane intersections in float64 numpy):
KITTI's K at 375x1242, camera height 0.5-3 m, pitch and roll within ±5°, walls on either side,
i.i.d. relative depth noise up to 2 %, and an unknown global scale.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dnet_jax import dgc
from dnet_jax.data import planar_scene as ps

H, W = ps.KITTI_SIZE
K = ps.KITTI_K
SETTINGS = settings(max_examples=20, deadline=None, derandomize=True)

scene_st = st.fixed_dictionaries(
    {
        "cam_h": st.floats(0.5, 3.0),
        "pitch": st.floats(-5.0, 5.0),
        "roll": st.floats(-5.0, 5.0),
        "walls": st.one_of(st.none(), st.tuples(st.floats(1.5, 8.0), st.floats(1.5, 8.0))),
        "noise": st.floats(0.0, 0.02),
        "log10_scale": st.floats(-2.0, 1.0),
        "seed": st.integers(0, 2**16),
    }
)


def make(p):
    sc = ps.render(K, (H, W), p["cam_h"], p["pitch"], p["roll"], p["walls"])
    c = 10.0 ** p["log10_scale"]  # the depth's unknown scale: the true DGC scale is 1 / c
    depth = (c * ps.noisy(sc.depth, p["noise"], p["seed"])).astype(np.float32)[None]
    return sc, depth, c


def test_planar_scene_is_exact():
    """The renderer's own truth: ground pixels back-project onto N_g · P = h, walls onto theirs."""
    sc = ps.render(K, (H, W), 1.7, 3.0, -2.0, (3.0, 5.0))
    P = sc.depth[..., None] * ps.pixel_rays(K, (H, W))
    g = sc.label == ps.LABEL_GROUND
    assert 0.05 < g.mean() < 0.9
    np.testing.assert_allclose(P[g] @ sc.normal, 1.7, rtol=1e-9)
    R = ps.camera_rotation(3.0, -2.0)
    wall = sc.label == ps.LABEL_WALL
    d = np.minimum(
        np.abs(P[wall] @ (R @ [1.0, 0, 0]) - 3.0), np.abs(P[wall] @ (R @ [-1.0, 0, 0]) - 5.0)
    )
    assert d.max() < 1e-9
    assert np.allclose(
        sc.normal,
        [
            -math.sin(math.radians(-2)),
            math.cos(math.radians(3)) * math.cos(math.radians(-2)),
            math.sin(math.radians(3)) * math.cos(math.radians(-2)),
        ],
    )


@SETTINGS
@given(scene_st)
def test_robust_scale_within_one_percent_where_ground_is_five_percent(p):
    sc, depth, c = make(p)
    assume(sc.ground_ratio >= 0.05)
    r = dgc.dgc_scale(depth, K, p["cam_h"], method="robust")
    assert bool(r.valid[0]), dgc.describe_reason(int(r.reason[0]))
    assert abs(float(r.scale[0]) * c - 1.0) < 0.01
    assert abs(float(r.pitch_deg[0]) - p["pitch"]) < 0.3
    assert abs(float(r.roll_deg[0]) - p["roll"]) < 0.3
    np.testing.assert_allclose(np.asarray(r.ground_normal[0]), sc.normal, atol=6e-3)
    # The inliers are the road: most of the true ground, little else.
    inl = np.asarray(r.ground_mask[0])
    g = sc.label == ps.LABEL_GROUND
    assert inl[g].mean() > 0.9
    assert (inl & ~g).sum() < 0.2 * g.sum()


@SETTINGS
@given(scene_st)
def test_paper_method_is_the_default_and_unchanged(p):
    """``method="paper"`` is the default and gives the paper's selection: its scale is h_R over
    the lower median of |N·P| on its own ground mask, recomputed here in numpy."""
    _, depth, _ = make(p)
    a = dgc.dgc_scale(depth, K, p["cam_h"], return_normals=True)
    b = dgc.dgc_scale(depth, K, p["cam_h"], method="paper")
    assert a.ground_normal is None and b.pitch_deg is None
    np.testing.assert_array_equal(np.asarray(a.scale), np.asarray(b.scale))
    mask = np.asarray(a.ground_mask[0])
    if not bool(a.valid[0]) or mask.sum() == 0:
        return
    P = depth[0, ..., None].astype(np.float64) * ps.pixel_rays(K, (H, W))
    N = np.asarray(a.normals[0], np.float64)
    h = np.sort(np.abs(np.sum(N * P, -1))[mask])
    h_m = h[(len(h) - 1) // 2]
    np.testing.assert_allclose(float(a.scale[0]), p["cam_h"] / h_m, rtol=2e-5)


def test_recovers_pitch_and_roll_beyond_the_papers_cone():
    """Pitch 4°, roll -3°: the paper's 5° cone around (0, 1, 0) misses much of the road."""
    sc = ps.render(K, (H, W), 1.65, 4.0, -3.0, (4.0, 4.0))
    depth = ps.noisy(sc.depth, 0.01, 3).astype(np.float32)[None]
    r = dgc.dgc_scale(depth, K, 1.65, method="robust")
    assert bool(r.valid[0])
    assert abs(float(r.scale[0]) - 1.0) < 0.005
    assert abs(float(r.pitch_deg[0]) - 4.0) < 0.1 and abs(float(r.roll_deg[0]) + 3.0) < 0.1


def test_batched_frames_equal_single_frames_and_scale_is_equivariant():
    scenes = [
        ps.render(K, (H, W), 1.65, 1.0, 0.5, (3.0, 6.0)),
        ps.render(K, (H, W), 2.4, -2.0, 2.0, None),
    ]
    depth = np.stack([ps.noisy(s.depth, 0.01, i) for i, s in enumerate(scenes)]).astype(np.float32)
    h_r = np.array([1.65, 2.4], np.float32)
    both = dgc.dgc_scale(depth, K, h_r, method="robust")
    for i in range(2):
        one = dgc.dgc_scale(depth[i : i + 1], K, float(h_r[i]), method="robust")
        np.testing.assert_allclose(float(both.scale[i]), float(one.scale[0]), rtol=1e-5)
    scaled = dgc.dgc_scale(depth * 7.0, K, h_r, method="robust")
    np.testing.assert_allclose(np.asarray(scaled.scale) * 7.0, np.asarray(both.scale), rtol=1e-4)


def test_no_ground_is_flagged_not_nan():
    fronto = np.full((1, H, W), 10.0, np.float32)
    r = dgc.dgc_scale(fronto, K, 1.65, method="robust")
    assert not bool(r.valid[0])
    assert int(r.reason[0]) & dgc.REASON_FEW_GROUND
    assert float(r.scale[0]) == dgc.INVALID_SCALE
    for a in (r.cam_height_est, r.ground_ratio, r.ground_normal, r.pitch_deg, r.roll_deg):
        assert np.all(np.isfinite(np.asarray(a)))


def test_plane_tilted_beyond_the_limit_is_implausible():
    sc = ps.render(K, (H, W), 1.65, 15.0, 0.0)
    depth = sc.depth.astype(np.float32)[None]
    r = dgc.dgc_scale(depth, K, 1.65, method="robust", max_tilt_deg=10.0)
    assert not bool(r.valid[0])
    assert int(r.reason[0]) & dgc.REASON_IMPLAUSIBLE_PLANE
    wide = dgc.dgc_scale(depth, K, 1.65, method="robust", max_tilt_deg=20.0)
    assert bool(wide.valid[0]) and abs(float(wide.scale[0]) - 1.0) < 0.005
    assert abs(float(wide.pitch_deg[0]) - 15.0) < 0.1


def test_bad_depth_is_flagged():
    depth = ps.render(K, (H, W), 1.65).depth.astype(np.float32)[None].copy()
    depth[0, 300, 600] = np.nan
    r = dgc.dgc_scale(depth, K, 1.65, method="robust")
    assert not bool(r.valid[0]) and int(r.reason[0]) & dgc.REASON_BAD_DEPTH
    assert np.isfinite(float(r.scale[0]))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "ransac"}, "method must be one of"),
        ({"method": "robust", "max_tilt_deg": 50.0}, "max_tilt_deg"),
    ],
)
def test_bad_options_raise(kwargs, match):
    depth = np.ones((1, 8, 8), np.float32)
    with pytest.raises(ValueError, match=match):
        dgc.dgc_scale(depth, np.eye(3), 1.65, **kwargs)
    with pytest.raises(ValueError, match=match):
        dgc.dgc_scale_loss(depth, np.eye(3), 1.65, **kwargs)


def test_robust_loss_value_and_gradient_along_the_scale():
    """L = |log(h_est / h_R)| with h_est = c·h for depth c·D: dL/dc = sign(log c)/c, and the
    scale_only gradient is a uniform relative rescaling."""
    sc = ps.render(K, (H, W), 1.65, 2.0, 1.0, (3.0, 3.0))
    depth = jnp.asarray(ps.noisy(sc.depth, 0.01, 5).astype(np.float32)[None])

    def loss(c):
        return dgc.dgc_scale_loss(c * depth, K, 1.65, method="robust", scale_only=True)[0]

    c = 0.5
    val, g = jax.value_and_grad(loss)(c)
    assert abs(float(val) - abs(math.log(c))) < 0.005
    np.testing.assert_allclose(float(g), -1.0 / c, rtol=0.01)
    gd = jax.grad(lambda d: dgc.dgc_scale_loss(d, K, 1.65, method="robust", scale_only=True)[0])(
        c * depth
    )
    rel = np.asarray(gd * c * depth)  # ∂L/∂D · D: the same at every pixel
    np.testing.assert_allclose(rel, rel.mean(), rtol=1e-3)


def test_no_road_in_a_jam_is_flagged_on_rendered_frames(tmp_path):
    """On a rendered jam drive with exact depth: every frame given a scale has the true one within
    1 %, every frame whose truth has ≥ 5 % road gets one, and a frame with no road in view (the
    truck ahead fills it: a false plane on the cars' bonnets would pass the ratio gate) is
    invalid. The truck crowds the camera here (``_jam_scene``), nearer than the default jam's."""
    from _jam_scene import crowding_jam

    from dnet_jax.data import synthetic_kitti

    with crowding_jam():
        root = synthetic_kitti.generate(
            tmp_path, drives=2, frames=8, height=64, width=192, workers=1
        )
    lines = (root / "splits" / "synthetic" / "test_files.txt").read_text().splitlines()
    truth = [synthetic_kitti.load_truth(root, ln.split()[0], int(ln.split()[1])) for ln in lines]
    depth = np.stack([np.where(t["depth"] > 0, t["depth"], 1e3) for t in truth])
    c = np.linspace(0.3, 3.0, len(truth))  # an unknown scale per frame
    h_r = np.array([float(t["camera_height"]) for t in truth])
    r = dgc.dgc_scale(depth / c[:, None, None], truth[0]["K"][:3, :3], h_r, method="robust")
    road = np.array([float(t["ground_ratio"]) for t in truth])
    assert (road >= 0.05).sum() >= 4 and (road == 0).sum() >= 1
    valid = np.asarray(r.valid)
    assert valid[road >= 0.05].all(), (np.round(road, 3), np.asarray(r.reason))
    np.testing.assert_allclose(np.asarray(r.scale)[valid], c[valid], rtol=0.01)
    assert not valid[road == 0].any(), np.asarray(r.scale)[road == 0]
    assert np.all(np.asarray(r.reason)[road == 0] & dgc.REASON_IMPLAUSIBLE_PLANE)
