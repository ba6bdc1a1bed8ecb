"""DGC under stress: the ground-point ratio drives ``valid``, noisy planes stay within a measured
bound, and a scene that is half wall still gives the camera height.

Truth is independent of ``dnet_jax.dgc``: depth maps are rendered in float64 numpy by ray-plane
intersection (a z-buffer of planes) with KITTI-like intrinsics (Monodepth2's average K at
48x160); the ground pixels are counted from the rendering, the true scale is the factor the
depth was divided by.

Documented bound (measured on 4000 frames per noise kind: KITTI-average K with the principal
point moved by up to 3 px, camera height 1-2.5 m, pitch and roll within 2 degrees, a back wall at
80 m, relative depth = metric / c for c in [e^-3, e^3]; multiplicative depth noise of amplitude
sigma <= 5 %):

* per-pixel independent noise, uniform in [-sigma, sigma]: |f_dgc / f - 1| <= 1.6 sigma measured,
  asserted <= 2 sigma + 1e-3 (so <= 11 % at sigma = 5 %; the ground ratio falls from ~42 % to ~4-5 %
  because the noisy normals leave the 5-degree cone, but stays above 1.03 %);
* spatially smooth noise (uniform on a coarse 7x21 grid, cubic-upsampled, clipped to +-sigma):
  0.6 sigma measured, asserted <= sigma + 1e-3.

The bound depends on the view: with a narrower field of view (f_x up to 250 px at this width) and
the camera pitched up to 3 degrees, per-pixel noise gave up to 5.8 sigma at ground ratios near 2 %.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from hypothesis import given, settings, strategies as st

from dnet_jax import dgc
from dnet_jax.data import planar_scene as ps

H, W = 48, 160  # the size test_dgc.py uses: the jitted DGC compiles once per test run
PAPER_MIN_RATIO = 0.0103
FAR = 80.0
SETTINGS = settings(max_examples=30, deadline=None, derandomize=True)
IID_K, SMOOTH_K, FLOOR = 2.0, 1.0, 1e-3  # the documented bound: |f_dgc/f - 1| <= k·sigma + FLOOR


def kitti_K(dcx=0.0, dcy=0.0, shape=(H, W)):
    """Monodepth2's average KITTI K in pixels of ``shape``, principal point moved by (dcx, dcy)."""
    h, w = shape
    return np.array(
        [[0.58 * w, 0.0, 0.5 * w + dcx], [0.0, 1.92 * h, 0.5 * h + dcy], [0.0, 0.0, 1.0]]
    )


def hit(r, n, d):
    """Ray parameter t (= depth, r_z = 1) where rays r meet the plane n·P = d; inf when behind."""
    den = r @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(den > 1e-9, d / np.where(den > 1e-9, den, 1.0), np.inf)
    return t


def ground_scene(K, cam_h, pitch=0.0, roll=0.0, back_wall=FAR, shape=(H, W)):
    """Depth of the ground n·P = h closed by a fronto-parallel wall Z = back_wall, and the mask of
    pixels that see the ground."""
    r = ps.pixel_rays(K, shape)
    t_ground = hit(r, ps.camera_rotation(pitch, roll) @ np.array([0.0, 1.0, 0.0]), cam_h)
    depth = np.minimum(t_ground, back_wall)
    return depth, t_ground < back_wall


def interior(mask):
    """Pixels whose 3x3 neighbourhood is all in ``mask`` (their DGC normal is exact)."""
    h, w = mask.shape
    m = np.pad(mask, 1, constant_values=False)
    out = np.ones_like(mask)
    for dv in range(3):
        for du in range(3):
            out &= m[dv : dv + h, du : du + w]
    return out


def run_dgc(depth_rel, K, cam_h, **kw):
    r = dgc.dgc_scale(
        np.asarray(depth_rel, np.float32)[None], np.asarray(K, np.float32), cam_h, **kw
    )
    return {
        k: np.asarray(getattr(r, k))[0]
        for k in ("scale", "ground_ratio", "valid", "reason", "cam_height_est")
    }


def noise(rng, sigma, kind):
    if kind == "iid":
        return rng.uniform(-sigma, sigma, (H, W))
    coarse = rng.uniform(-sigma, sigma, (H // 8 + 1, W // 8 + 1)).astype(np.float32)
    return np.clip(cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC), -sigma, sigma)


# ------------------------------------------------------------------------------------------
# 1. The ground-point ratio drives ``valid``.


@SETTINGS
@given(
    back_wall=st.floats(2.0, FAR),
    cam_h=st.floats(1.0, 2.5),
    pitch=st.floats(-2.0, 2.0),
    roll=st.floats(-2.0, 2.0),
    threshold=st.floats(0.0, 0.45),
    c=st.floats(0.05, 20.0),
)
def test_ground_ratio_drives_valid(back_wall, cam_h, pitch, roll, threshold, c):
    K = kitti_K()
    depth, on_ground = ground_scene(K, cam_h, pitch, roll, back_wall)
    out = run_dgc(depth / c, K, cam_h, min_ground_ratio=threshold)
    lo, hi = interior(on_ground).mean(), on_ground.mean()  # independent bounds on the true ratio
    n = round(float(out["ground_ratio"]) * H * W)  # ground points DGC found
    assert interior(on_ground).sum() <= n <= on_ground.sum(), (lo, out["ground_ratio"], hi)
    # the rule, and the independent ratio driving it
    assert bool(out["valid"]) == (out["ground_ratio"] >= threshold and out["ground_ratio"] > 0)
    if lo >= threshold and lo > 0:
        assert out["valid"]
    if hi < threshold:
        assert not out["valid"] and out["reason"] & dgc.REASON_FEW_GROUND and out["scale"] == 1.0
    assert np.isfinite([out["scale"], out["ground_ratio"], out["cam_height_est"]]).all()


def test_paper_threshold_splits_a_sweep_of_ground_ratios():
    """Sweeping the back wall from 1.5 m to 80 m moves the ground ratio from 0 to ~44 %: with the
    paper's 1.03 % threshold, ``valid`` switches exactly where the reported ratio crosses it, the
    scenes whose surely-ground pixels exceed it are all valid, and from 4 ground rows on the
    height is exact.

    Thinner ground is a limit of the method, recorded here: with 3 rows at the image's bottom
    (ratio 6.25 % at 48x160, wall at 7.56 m) the row on the ground/wall crease and the bottom row
    (whose normals are reflect-padded from that crease row) both pass the 5-degree test with
    tilted normals, 2/3 of the heights are off, and f_t is 5.2 % low although valid. The 1.03 %
    threshold presumes the ground is at least ~4 pixel rows thick (true at KITTI's 192x640, where
    1.03 % of the pixels is 2 full rows or 4 half rows: see the half-wall test)."""
    K = kitti_K()
    seen, rows_err = set(), []
    for wall in np.geomspace(1.5, FAR, 60):
        depth, on_ground = ground_scene(K, 1.65, back_wall=wall)
        out = run_dgc(depth / 3.0, K, 1.65, min_ground_ratio=PAPER_MIN_RATIO)
        assert bool(out["valid"]) == (out["ground_ratio"] >= PAPER_MIN_RATIO)
        if interior(on_ground).mean() >= PAPER_MIN_RATIO:
            assert out["valid"]
        rows = int(on_ground.any(axis=1).sum())
        if rows >= 4:
            assert out["valid"] and abs(out["scale"] / 3.0 - 1) < 1e-3, (
                wall,
                rows,
                out["scale"] / 3.0,
            )
        elif out["valid"]:
            rows_err.append((rows, float(out["scale"] / 3.0 - 1)))
        seen.add(bool(out["valid"]))
    assert seen == {True, False}
    assert all(r == 3 and abs(e) < 0.06 for r, e in rows_err), rows_err


# ------------------------------------------------------------------------------------------
# 2. Noisy planes: the documented bound.


@SETTINGS
@given(
    sigma=st.floats(0.0, 0.05),
    kind=st.sampled_from(["iid", "smooth"]),
    cam_h=st.floats(1.0, 2.5),
    pitch=st.floats(-2.0, 2.0),
    roll=st.floats(-2.0, 2.0),
    dcx=st.floats(-3.0, 3.0),
    dcy=st.floats(-2.0, 2.0),
    log_c=st.floats(-3.0, 3.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_noise_up_to_5_percent_keeps_scale_error_within_bound(
    sigma, kind, cam_h, pitch, roll, dcx, dcy, log_c, seed
):
    K = kitti_K(dcx, dcy)
    c = math.exp(log_c)
    depth, _ = ground_scene(K, cam_h, pitch, roll)
    noisy = depth * (1.0 + noise(np.random.default_rng(seed), sigma, kind)) / c
    out = run_dgc(noisy, K, cam_h, min_ground_ratio=PAPER_MIN_RATIO)
    assert out["valid"], out
    k = IID_K if kind == "iid" else SMOOTH_K
    assert abs(out["scale"] / c - 1) <= k * sigma + FLOOR, (out["scale"] / c - 1, sigma)


def test_noise_bound_measured_on_a_batch():
    """The figure behind the bound: 256 noisy frames per kind in one batch; prints the worst
    |f_dgc/f - 1| / sigma (the module docstring records a 4000-frame run)."""
    rng = np.random.default_rng(7)
    for kind, k in (("iid", IID_K), ("smooth", SMOOTH_K)):
        depths, Ks, hs, cs, sig = [], [], [], [], []
        for _ in range(256):
            K = kitti_K(rng.uniform(-3, 3), rng.uniform(-2, 2))
            h, c, s = rng.uniform(1.0, 2.5), math.exp(rng.uniform(-3, 3)), rng.uniform(0.0, 0.05)
            depth, _ = ground_scene(K, h, rng.uniform(-2, 2), rng.uniform(-2, 2))
            depths.append(depth * (1 + noise(rng, s, kind)) / c)
            Ks.append(K), hs.append(h), cs.append(c), sig.append(s)
        r = dgc.dgc_scale(
            np.array(depths, np.float32), np.array(Ks, np.float32), np.array(hs, np.float32)
        )
        err = np.abs(np.asarray(r.scale) / np.array(cs) - 1)
        sig = np.array(sig)
        assert np.asarray(r.valid).all()
        assert np.all(err <= k * sig + FLOOR)
        big = sig > 0.005
        print(
            f"\nDGC noise ({kind}): worst |f/f_true-1|/sigma = {np.max(err[big] / sig[big]):.2f}, "
            f"worst error at sigma<=5% = {err.max():.4f}, min ground ratio = "
            f"{np.asarray(r.ground_ratio).min():.4f}"
        )


# ------------------------------------------------------------------------------------------
# 3. Half the image is a wall (at KITTI's network size 192x640, where 1.03 % is 4 half rows).

HK, WK = 192, 640


def wall_scene(K, cam_h, side_wall_x, back_wall, pitch=0.0, roll=0.0):
    """Left half of the columns: a vertical side wall X = -side_wall_x (a building facade along
    the road) closed at Z = FAR; right half: the ground closed by a wall Z = back_wall.
    Returns depth and the ground mask."""
    r = ps.pixel_rays(K, (HK, WK))
    t_side = np.minimum(hit(r, np.array([-1.0, 0.0, 0.0]), side_wall_x), FAR)
    depth, on_ground = ground_scene(K, cam_h, pitch, roll, back_wall, (HK, WK))
    left = np.zeros((HK, WK), bool)
    left[:, : WK // 2] = True
    return np.where(left, t_side, depth), on_ground & ~left


@SETTINGS
@given(
    cam_h=st.floats(1.0, 2.5),
    side=st.floats(1.0, 8.0),
    back_wall=st.floats(5.0, FAR),
    pitch=st.floats(-2.0, 2.0),
    roll=st.floats(-2.0, 2.0),
    dcx=st.floats(-3.0, 3.0),
    log_c=st.floats(-3.0, 3.0),
)
def test_half_wall_scene_recovers_height_when_ground_over_paper_threshold(
    cam_h, side, back_wall, pitch, roll, dcx, log_c
):
    K = kitti_K(dcx, shape=(HK, WK))
    c = math.exp(log_c)
    depth, on_ground = wall_scene(K, cam_h, side, back_wall, pitch, roll)
    assert abs(on_ground[:, : WK // 2].mean()) == 0  # the left half is all wall
    out = run_dgc(depth / c, K, cam_h, min_ground_ratio=PAPER_MIN_RATIO)
    assert (
        round(float(out["ground_ratio"]) * HK * WK) <= on_ground.sum()
    )  # no wall pixel counts as ground
    if interior(on_ground).mean() > PAPER_MIN_RATIO:
        assert out["valid"]
    if out["valid"]:  # ground > 1.03 %: the right height despite the 50 % wall
        assert abs(out["cam_height_est"] * c / cam_h - 1) < 1e-3
        assert abs(out["scale"] / c - 1) < 1e-3
    else:
        assert out["ground_ratio"] < PAPER_MIN_RATIO and out["scale"] == 1.0


def test_half_wall_sweep_across_the_paper_threshold():
    """Deterministic sweep of the back wall for three camera heights, so that ground ratios just
    under and just over 1.03 % are both hit: over it the height is exact, under it invalid."""
    hit_valid = hit_invalid = 0
    for cam_h in (1.0, 1.65, 2.5):
        K = kitti_K(shape=(HK, WK))
        for wall in np.geomspace(3.0, 20.0, 25):
            depth, on_ground = wall_scene(K, cam_h, 3.0, wall)
            out = run_dgc(depth / 2.0, K, cam_h, min_ground_ratio=PAPER_MIN_RATIO)
            if out["valid"]:
                assert out["ground_ratio"] >= PAPER_MIN_RATIO and abs(out["scale"] / 2.0 - 1) < 1e-3
                hit_valid += out["ground_ratio"] < 0.02
            else:
                assert (
                    out["ground_ratio"] < PAPER_MIN_RATIO
                    and interior(on_ground).mean() < PAPER_MIN_RATIO
                )
                hit_invalid += out["ground_ratio"] > 0
    assert hit_valid >= 1 and hit_invalid >= 1  # both sides of the threshold were exercised
