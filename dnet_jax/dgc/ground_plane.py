"""The robust ground plane of DGC: the plane ``N_g · P = h_M`` fitted to the back-projected points.

Hypotheses ``N(p, r) = R_x(p) R_z(r) (0,1,0) = (−sin r, cos p cos r, sin p cos r)`` over camera
pitch p and roll r vote with a histogram of ``log(N · P)`` of block means (three rounds, coarse
to fine); trimmed total least squares then refits the plane, and at full resolution ``h_M`` is
the mean ``N_g · P`` of the inlier pixels. Fixed shapes and iteration counts (jit, batched).
The method, its constants and why it votes in log heights: docs/dgc.md.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

# (grid points per axis, spacing as a fraction of max_tilt, log-height bin width) per round.
_ROUNDS = ((11, 1.0 / 5.0, 0.06), (5, 1.0 / 15.0, 0.03), (5, 1.0 / 45.0, 0.02))
_LOG_RANGE = (-7.0, 3.0)  # histogram range of log(h) − log(mean Z of the candidates)
_SUBSAMPLE_TARGET = 8_000  # blocks voting on the hypotheses
_FIT_ROUNDS = 3
_BAND0 = 0.05  # first inlier band, relative to h
_MIN_BAND = 0.003
DEFAULT_MAX_TILT_DEG = 10.0
# The ground is the lowest surface: a plane with more than MAX_BELOW of its inliers' count of
# points farther than (1 + BELOW_BAND) h beyond it (under it) is not the road (a car's bonnet).
BELOW_BAND = 0.15
MAX_BELOW = 0.25


class PlaneFit(NamedTuple):
    """Per frame (B,): the fitted plane ``normal · P = height`` and its inliers."""

    normal: jax.Array  # (B, 3) unit N_g, N_y > 0
    height: jax.Array  # (B,) h_M in the depth's units (0 where no inliers)
    inliers: jax.Array  # (B, H, W) bool
    tilt_deg: jax.Array  # (B,) angle between N_g and (0, 1, 0)
    pitch_deg: jax.Array  # (B,) atan2(N_z, N_y)
    roll_deg: jax.Array  # (B,) asin(−N_x)
    below_ratio: jax.Array  # (B,) fraction of the image's points with N·P > (1 + BELOW_BAND) h


def subsample_stride(h: int, w: int) -> int:
    """The block size (rows and columns, at least 2) that leaves about 8 000 voting blocks."""
    return max(2, int(round(math.sqrt(h * w / _SUBSAMPLE_TARGET))))


def tilt_normal(pitch, roll):
    """``N(p, r) = R_x(p) R_z(r) (0, 1, 0) = (−sin r, cos p cos r, sin p cos r)`` (radians)."""
    return jnp.stack(
        [-jnp.sin(roll), jnp.cos(pitch) * jnp.cos(roll), jnp.sin(pitch) * jnp.cos(roll)], -1
    )


def _vote(P, cand, ref, centre, spacing, n_grid, bin_w):
    """One hypothesis round. P (B, 3, M), cand (B, M) bool, ref (B,) log reference, centre
    (B, 2) (pitch, roll) radians. Returns the best (pitch, roll) (B, 2) and its log h (B,)."""
    b, m = cand.shape
    offs = (jnp.arange(n_grid, dtype=P.dtype) - (n_grid - 1) / 2) * spacing
    dp, dr = jnp.meshgrid(offs, offs, indexing="ij")
    hyp = centre[:, None, :] + jnp.stack([dp.ravel(), dr.ravel()], -1)[None]  # (B, K, 2)
    k = hyp.shape[1]
    N = tilt_normal(hyp[..., 0], hyp[..., 1])  # (B, K, 3)
    h = jnp.einsum("bkc,bcm->bkm", N, P)
    ok = cand[:, None, :] & (h > 0)
    lo, hi = _LOG_RANGE
    n_bins = int(math.ceil((hi - lo) / bin_w))
    t = (jnp.log(jnp.where(ok, h, 1.0)) - ref[:, None, None] - lo) / bin_w
    idx = jnp.clip(jnp.floor(t).astype(jnp.int32), 0, n_bins - 1)
    flat = idx + (jnp.arange(b * k, dtype=jnp.int32) * n_bins).reshape(b, k, 1)
    flat = jnp.where(ok, flat, b * k * n_bins)
    hist = jnp.zeros(b * k * n_bins, jnp.float32).at[flat.ravel()].add(1.0, mode="drop")
    hist = hist.reshape(b, k, n_bins)
    padded = jnp.pad(hist, ((0, 0), (0, 0), (1, 1)))
    peak = padded[..., :-2] + padded[..., 1:-1] + padded[..., 2:]  # three bins summed
    best_bin = jnp.argmax(peak, axis=-1)  # (B, K)
    best_k = jnp.argmax(jnp.max(peak, axis=-1), axis=-1)  # (B,)
    pr = jnp.take_along_axis(hyp, best_k[:, None, None], axis=1)[:, 0]
    bin_k = jnp.take_along_axis(best_bin, best_k[:, None], axis=1)[:, 0]
    # The peak's height: the mean log h of the three bins' points (the winner's own t and ok).
    okb = jnp.take_along_axis(ok, best_k[:, None, None], axis=1)[:, 0]
    tb = jnp.take_along_axis(t, best_k[:, None, None], axis=1)[:, 0]
    near = okb & (jnp.abs(tb - (bin_k[:, None] + 0.5)) <= 1.5)
    cnt = jnp.sum(near, axis=1)
    log_h = jnp.sum(jnp.where(near, tb, 0.0), axis=1) / jnp.maximum(cnt, 1)
    return pr, log_h * bin_w + lo + ref


def _fit_round(P, ok, normal, height, band):
    """Inliers of the plane, then its trimmed total-least-squares refit.

    P (B, 3, N), ok (B, N), normal (B, 3), height (B,), band (B,) -> (normal, height, band,
    inliers (B, N), count (B,))."""
    res = jnp.einsum("bc,bcn->bn", normal, P) - height[:, None]
    inl = ok & (jnp.abs(res) <= (band * height)[:, None])
    w = inl.astype(P.dtype)
    cnt = jnp.sum(w, axis=1)
    cnt_safe = jnp.maximum(cnt, 1.0)
    c = jnp.sum(P * w[:, None, :], axis=2) / cnt_safe[:, None]  # (B, 3)
    D = (P - c[:, :, None]) * w[:, None, :]
    C = jnp.einsum("bin,bjn->bij", D, P - c[:, :, None]) / cnt_safe[:, None, None]
    _, vecs = jnp.linalg.eigh(C)
    n_new = vecs[:, :, 0]
    n_new = n_new * jnp.where(n_new[:, 1:2] < 0, -1.0, 1.0)
    enough = cnt >= 3
    n_new = jnp.where(enough[:, None], n_new, normal)
    h_new = jnp.where(enough, jnp.einsum("bc,bc->b", n_new, c), height)
    res_new = jnp.einsum("bc,bcn->bn", n_new, P) - h_new[:, None]
    rms = jnp.sqrt(jnp.sum(jnp.where(inl, res_new * res_new, 0.0), axis=1) / cnt_safe)
    band_new = jnp.clip(3.0 * rms / jnp.maximum(h_new, 1e-30), _MIN_BAND, band)
    return n_new, h_new, band_new, inl, cnt


def _pooled_candidates(X, Y, Z, ok, s, cone_deg):
    """Block means of the points over s×s blocks, and which of them vote: usable blocks whose
    normal from the central differences of the block grid lies within ``cone_deg`` of (0, 1, 0).

    Averaging s² points cuts relative noise by s and the grid's spacing is s pixels, so these
    normals are good enough to drop walls (about 90° off) even at 2 % depth noise, where the
    per-pixel normals of the paper's DGC are not. Returns ``P (B, 3, M)``, ``cand (B, M)``.
    """
    b, h, w = X.shape
    hs, ws = h // s, w // s

    def pool(a):
        return a[:, : hs * s, : ws * s].reshape(b, hs, s, ws, s).mean(axis=(2, 4))

    okf = ok.astype(X.dtype)
    P = [pool(jnp.where(ok, c, 0.0)) for c in (X, Y, Z)]
    okb = pool(okf) > 0.999
    tu = [c[:, 1:-1, 2:] - c[:, 1:-1, :-2] for c in P]
    tv = [c[:, 2:, 1:-1] - c[:, :-2, 1:-1] for c in P]
    nx = tu[1] * tv[2] - tu[2] * tv[1]
    ny = tu[2] * tv[0] - tu[0] * tv[2]
    nz = tu[0] * tv[1] - tu[1] * tv[0]
    cos2 = ny * ny / jnp.maximum(nx * nx + ny * ny + nz * nz, 1e-30)
    flat = cos2 > math.cos(math.radians(cone_deg)) ** 2
    flat = jnp.pad(flat, ((0, 0), (1, 1), (1, 1)))  # border blocks do not vote
    cand = okb & flat
    return jnp.stack(P, 1).reshape(b, 3, -1), cand.reshape(b, -1)


def fit_ground_plane(X, Y, Z, ok, max_tilt_deg: float = DEFAULT_MAX_TILT_DEG) -> PlaneFit:
    """The robust ground plane of back-projected points (docs/dgc.md).

    The hypotheses are voted on by block means over s×s blocks (s = ``subsample_stride``)
    whose block-grid normal lies within 2 × ``max_tilt_deg`` of (0, 1, 0); the least-squares
    fit then uses every usable pixel.

    Args:
      X, Y, Z: (B, H, W) camera-frame points (X right, Y down, Z forward), any common scale.
      ok: (B, H, W) bool, the usable points (finite, Z > 0).
      max_tilt_deg: the hypotheses cover pitch and roll within ± this (static float).
    Returns:
      ``PlaneFit`` (shapes there).
    """
    b, hh, ww = X.shape
    s = subsample_stride(hh, ww)
    P_full = jnp.stack([jnp.where(ok, c, 0.0) for c in (X, Y, Z)], 1).reshape(b, 3, -1)
    ok_full = ok.reshape(b, -1)
    P_sub, ok_sub = _pooled_candidates(X, Y, Z, ok, s, 2.0 * float(max_tilt_deg))
    n_sub = jnp.maximum(jnp.sum(ok_sub, axis=1), 1)
    ref = jnp.log(jnp.maximum(jnp.sum(P_sub[:, 2] * ok_sub, axis=1) / n_sub, 1e-30))

    tilt = math.radians(float(max_tilt_deg))
    centre = jnp.zeros((b, 2), X.dtype)
    log_h = ref
    for n_grid, frac, bin_w in _ROUNDS:
        centre, log_h = _vote(P_sub, ok_sub, ref, centre, tilt * frac, n_grid, bin_w)

    normal = tilt_normal(centre[:, 0], centre[:, 1])
    height = jnp.exp(log_h)
    band = jnp.full((b,), _BAND0, X.dtype)
    # On the voting block means (a plane's block means lie on it). The first round takes only
    # the blocks nearer than their mean depth: a normal a fraction of a degree off moves far
    # points by more than the band, and far mixed ground / background blocks would tilt it.
    near_sub = ok_sub & (P_sub[:, 2] <= jnp.exp(ref)[:, None])
    normal, height, band, _, _ = _fit_round(P_sub, near_sub, normal, height, band)
    for _ in range(_FIT_ROUNDS):
        normal, height, band, _, _ = _fit_round(P_sub, ok_sub, normal, height, band)
    # Full resolution, the plane's normal fixed: the pixels' own noise sets their band (the
    # block means' is s times smaller), then the inliers and h_M = their mean N·P.
    h_px = jnp.einsum("bc,bcn->bn", normal, P_full)
    res = h_px - height[:, None]
    near = ok_full & (jnp.abs(res) <= _BAND0 * height[:, None])
    rms = jnp.sqrt(
        jnp.sum(jnp.where(near, res * res, 0.0), axis=1) / jnp.maximum(jnp.sum(near, 1), 1)
    )
    band = jnp.clip(3.0 * rms / jnp.maximum(height, 1e-30), _MIN_BAND, _BAND0)
    inl = ok_full & (jnp.abs(res) <= (band * height)[:, None])
    cnt = jnp.sum(inl, axis=1)
    height = jnp.sum(jnp.where(inl, h_px, 0.0), axis=1) / jnp.maximum(cnt, 1)
    below = ok_full & (h_px > (1.0 + BELOW_BAND) * height[:, None])
    ny = jnp.clip(normal[:, 1], -1.0, 1.0)
    return PlaneFit(
        normal=normal,
        height=jnp.where(cnt > 0, height, 0.0),
        inliers=inl.reshape(b, hh, ww),
        tilt_deg=jnp.degrees(jnp.arccos(ny)),
        pitch_deg=jnp.degrees(jnp.arctan2(normal[:, 2], normal[:, 1])),
        roll_deg=jnp.degrees(jnp.arcsin(jnp.clip(-normal[:, 0], -1.0, 1.0))),
        below_ratio=jnp.mean(below.astype(X.dtype), axis=1),
    )


def implausible(fit: PlaneFit, ratio, max_tilt_deg: float):
    """(B,) bool: the fitted plane is not a road: its normal is more than ``max_tilt_deg`` from
    (0, 1, 0), or more than ``MAX_BELOW`` × its inlier ``ratio`` of the points lie under it."""
    return (fit.tilt_deg > max_tilt_deg) | (fit.below_ratio > MAX_BELOW * ratio)


def check_max_tilt(max_tilt_deg, fn: str) -> float:
    """``max_tilt_deg`` as a float in (0, 45), or ValueError naming ``fn``."""
    if isinstance(max_tilt_deg, jax.core.Tracer):
        raise ValueError(f"{fn}: max_tilt_deg must be a concrete number (it sets the grid)")
    t = float(max_tilt_deg)
    if not 0.0 < t < 45.0:
        raise ValueError(f"{fn}: max_tilt_deg must be in (0, 45) degrees, got {max_tilt_deg}")
    return t
