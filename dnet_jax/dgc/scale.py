"""DGC's metric scale (paper §III-B: ground point detection, camera height, scale factor).

``GP = {P : |cos∠(N, (0,1,0))| > cos S_max, Y > 0}``, ``h = |N · P|``, ``h_M`` = the lower
median of h over GP, ``f_t = h_R / h_M`` and ``D_abs = f_t · D_rel``. ``dgc_scale`` is the
jitted, batched form (``method="paper"``, or ``"robust"``: the fitted plane of
:mod:`dnet_jax.dgc.ground_plane`); it flags invalid frames instead of raising.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dnet_jax.dgc.ground_plane import (
    DEFAULT_MAX_TILT_DEG,
    check_max_tilt,
    fit_ground_plane,
    implausible,
)
from dnet_jax.dgc.normals import (
    NORMAL_EPS,
    backproject_planes,
    check_points,
    interior,
    normal_sums,
    normalise,
    normals_planes,
    safe_rsqrt,
    usable_points,
)
from dnet_jax.dgc.selection import lower_median_rank, select_key
from dnet_jax.dgc.validity import (
    DEFAULT_MIN_GROUND_RATIO,
    INVALID_SCALE,
    REASON_FEW_GROUND,
    REASON_IMPLAUSIBLE_PLANE,
    REASON_BAD_K,
    canonical_inputs,
    check_frames,
    check_method,
    squeeze_depth,
)
from dnet_jax.layers import reflect_pad1
from dnet_jax.camera import KITTI_CAMERA_HEIGHT


class DGCResult(NamedTuple):
    """Output of ``dgc_scale`` for a batch of B frames (a pytree).

    scale:          (B,) f_t = h_R / h_M; ``INVALID_SCALE`` (1.0) where ``valid`` is False.
    cam_height_est: (B,) h_M in the depth map's units; 0.0 where there are no ground points.
    ground_ratio:   (B,) ground points / (H·W).
    ground_mask:    (B, H, W) bool.
    valid:          (B,) bool: reason == 0.
    reason:         (B,) int32 bit mask of ``REASON_*`` (see ``REASONS``, ``describe_reason``).
    normals:        (B, H, W, 3) surface normals, or None unless ``return_normals=True``.
    ground_normal:  (B, 3) fitted ground normal N_g (``method="robust"`` only, else None).
    pitch_deg:      (B,) camera pitch implied by N_g, ``atan2(N_z, N_y)`` (robust only).
    roll_deg:       (B,) camera roll implied by N_g, ``asin(−N_x)`` (robust only).
    """

    scale: jax.Array
    cam_height_est: jax.Array
    ground_ratio: jax.Array
    ground_mask: jax.Array
    valid: jax.Array
    reason: jax.Array
    normals: Optional[jax.Array] = None
    ground_normal: Optional[jax.Array] = None
    pitch_deg: Optional[jax.Array] = None
    roll_deg: Optional[jax.Array] = None


def cos_threshold(s_max_deg):
    """``cos S_max`` as float32; in double precision first when concrete, as the reference."""
    if isinstance(s_max_deg, jax.core.Tracer):
        return jnp.cos(jnp.deg2rad(jnp.asarray(s_max_deg, jnp.float32)))
    return np.float32(math.cos(math.radians(float(s_max_deg))))


def ground_mask(normals, points, s_max_deg: float = 5.0):
    """Ground points ``GP = {P : |cos∠(N, (0,1,0))| > cos S_max, Y > 0}``.

    Args:
      normals, points: (B, H, W, 3).
    Returns:
      (B, H, W) bool.
    """
    normals = check_points(normals, "normals")
    points = check_points(points)
    norm = jnp.sqrt(jnp.sum(normals * normals, axis=-1))
    cos = normals[..., 1] / jnp.maximum(norm, 1e-6)
    return (jnp.abs(cos) > cos_threshold(s_max_deg)) & (points[..., 1] > 0)


def camera_heights(normals, points):
    """Per-point camera height ``h = |N · P|``: (B, H, W, 3) x2 -> (B, H, W)."""
    return jnp.abs(jnp.sum(jnp.asarray(normals) * jnp.asarray(points), axis=-1))


def scale_factor(h_real, h_median):
    """``f_t = h_R / h_M``."""
    return h_real / h_median


def apply_scale(depth_rel, scale):
    """Absolute depth ``D_abs = f_t · D_rel``.

    An invalid ``DGCResult`` frame has ``scale == INVALID_SCALE`` (1.0): its depth comes back
    unchanged, so check ``valid`` first.

    Args:
      depth_rel: (B, H, W) or (B, H, W, 1).
      scale: (B,) per-frame ``f_t`` (e.g. ``DGCResult.scale``) or a scalar.
    """
    depth_rel = jnp.asarray(depth_rel)
    scale = jnp.asarray(scale)
    if scale.ndim == 0:
        return depth_rel * scale
    if scale.ndim != 1 or depth_rel.ndim not in (3, 4) or scale.shape[0] != depth_rel.shape[0]:
        raise ValueError(
            f"apply_scale: scale must be scalar or (B,) matching depth (B, H, W[, 1]); "
            f"got scale {scale.shape}, depth {depth_rel.shape}"
        )
    return depth_rel * scale.reshape((-1,) + (1,) * (depth_rel.ndim - 1))


def _border_strips(N_int, X, Y, Z):
    """The one-pixel border under ReflectionPad2d(1) of the interior normals (B, H−2, W−2):
    rows 0 / H−1 take the normals of full rows 2 / H−3, columns 0 / W−1 those of columns
    2 / W−3. Returns [(N (3 × (B, n)), P (3 × (B, n)))] for top, bottom, left, right."""

    def pad1(a):
        return jnp.pad(a, ((0, 0), (1, 1)), mode="reflect")

    return [
        (tuple(pad1(c[:, 1, :]) for c in N_int), tuple(c[:, 0, :] for c in (X, Y, Z))),
        (tuple(pad1(c[:, -2, :]) for c in N_int), tuple(c[:, -1, :] for c in (X, Y, Z))),
        (tuple(c[:, :, 1] for c in N_int), tuple(c[:, 1:-1, 0] for c in (X, Y, Z))),
        (tuple(c[:, :, -2] for c in N_int), tuple(c[:, 1:-1, -1] for c in (X, Y, Z))),
    ]


def _ground_heights(depth, inv_K, cos_thr, return_normals):
    """Per-pixel camera heights ``|N·P|`` on ground points, +inf elsewhere.

    Returns ``(interior (B, H−2, W−2), [top (B, W), bottom (B, W), left (B, H−2),
    right (B, H−2)], normals (B, H, W, 3) or None)``. Bad depth pixels need no replacing: NaN /
    inf points or normals fail the ground test, so every finite height is a real one.
    """
    X, Y, Z = backproject_planes(depth, inv_K)
    S = normal_sums(X, Y, Z)
    # Interior: ground test and height in one pass, ‖S‖ recomputed rather than normalising S.
    inv = safe_rsqrt(S[0] * S[0] + S[1] * S[1] + S[2] * S[2], 4.0 * NORMAL_EPS)
    Xc, Yc, Zc = interior(X), interior(Y), interior(Z)
    ground = (jnp.abs(S[1] * inv) > cos_thr) & (Yc > 0)
    h_int = jnp.where(ground, jnp.abs((S[0] * Xc + S[1] * Yc + S[2] * Zc) * inv), jnp.inf)
    # Border (reflect-padded normals): four thin strips.
    N_int = normalise(S)
    strips = []
    for (nx, ny, nz), (px, py, pz) in _border_strips(N_int, X, Y, Z):
        ground = (jnp.abs(ny) > cos_thr) & (py > 0)
        strips.append(jnp.where(ground, jnp.abs(nx * px + ny * py + nz * pz), jnp.inf))
    normals = (
        jnp.stack([reflect_pad1(c, axes=(-2, -1)) for c in N_int], axis=-1)
        if return_normals
        else None
    )
    return h_int, strips, normals


def _no_heights(depth, return_normals):
    """``_ground_heights``'s outputs for frames without a usable K: no ground anywhere."""
    b, h, w = depth.shape

    def inf(*shape):
        return jnp.full(shape, jnp.inf, depth.dtype)

    strips = [inf(b, w), inf(b, w), inf(b, h - 2), inf(b, h - 2)]
    return (
        inf(b, h - 2, w - 2),
        strips,
        jnp.zeros((b, h, w, 3), depth.dtype) if return_normals else None,
    )


def _scale_of(h_real, h_m, reason):
    """``(valid, f_t)``: ``h_R / h_M`` where reason == 0, else ``INVALID_SCALE``."""
    valid = reason == 0
    return valid, jnp.where(valid, h_real / jnp.where(valid, h_m, 1.0), INVALID_SCALE)


@jax.jit(static_argnames=("return_normals",))
def _dgc_batch(depth, K3, h_real, cos_thr, min_ratio, return_normals=False):
    depth = squeeze_depth(depth)
    inv_K, h_real, reason = check_frames(depth, K3, h_real)
    # The geometry runs inside a conditional (skipped when no frame has a usable K). Besides
    # that, its outputs are then buffers: XLA cannot fuse (and so recompute) the normals into
    # each of the two selection passes, which costs ~4 ms on a 2-core CPU at 375x1242.
    any_k = jnp.any((reason & REASON_BAD_K) == 0)
    h_int, strips, normals = lax.cond(
        any_k,
        lambda d, ik, c: _ground_heights(d, ik, c, return_normals),
        lambda d, ik, c: _no_heights(d, return_normals),
        depth,
        inv_K,
        cos_thr,
    )
    # Heights are >= 0, so their raw float bits already sort.
    chunks = [
        (lax.bitcast_convert_type(c, jnp.uint32), c < jnp.inf, None) for c in [h_int] + strips
    ]
    key, n = select_key(chunks, lower_median_rank)
    h_m = jnp.where(n > 0, lax.bitcast_convert_type(key, jnp.float32), 0.0)
    top, bottom, left, right = (c < jnp.inf for c in strips)
    middle = jnp.concatenate([left[:, :, None], h_int < jnp.inf, right[:, :, None]], axis=2)
    mask = jnp.concatenate([top[:, None], middle, bottom[:, None]], axis=1)

    ratio = n.astype(jnp.float32) / float(depth.shape[1] * depth.shape[2])
    few = (n == 0) | (ratio < min_ratio)
    reason = reason | jnp.where(few, REASON_FEW_GROUND, 0).astype(jnp.int32)
    valid, scale = _scale_of(h_real, h_m, reason)
    return DGCResult(scale, h_m, ratio, mask, valid, reason, normals)


@jax.jit(static_argnames=("max_tilt_deg", "return_normals"))
def _dgc_robust_batch(depth, K3, h_real, min_ratio, max_tilt_deg, return_normals=False):
    depth = squeeze_depth(depth)
    inv_K, h_real, reason = check_frames(depth, K3, h_real)
    X, Y, Z, ok = usable_points(depth, inv_K)
    fit = fit_ground_plane(X, Y, Z, ok, max_tilt_deg)
    ratio = jnp.mean(fit.inliers.astype(jnp.float32), axis=(1, 2))
    few = (fit.height <= 0) | (ratio < min_ratio)
    reason = (
        reason
        | jnp.where(few, REASON_FEW_GROUND, 0)
        | jnp.where(implausible(fit, ratio, max_tilt_deg), REASON_IMPLAUSIBLE_PLANE, 0)
    ).astype(jnp.int32)
    valid, scale = _scale_of(h_real, fit.height, reason)
    normals = jnp.stack(normals_planes(X, Y, Z), axis=-1) if return_normals else None
    return DGCResult(
        scale,
        fit.height,
        ratio,
        fit.inliers,
        valid,
        reason,
        normals,
        fit.normal,
        fit.pitch_deg,
        fit.roll_deg,
    )


def dgc_scale(
    depth,
    K,
    cam_height=KITTI_CAMERA_HEIGHT,
    *,
    s_max_deg: float = 5.0,
    min_ground_ratio: float = DEFAULT_MIN_GROUND_RATIO,
    return_normals: bool = False,
    method: str = "paper",
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
) -> DGCResult:
    """DGC scale recovery ``f_t = h_R / Median{|N·P| : P ∈ GP}`` for a batch of frames (jitted).

    ``h_M`` is torch.median's lower median (rank ``(n − 1) // 2``), by exact radix selection.
    ``method="robust"`` fits ``N_g · P = h_M`` to the points instead (:mod:`.ground_plane`;
    ``s_max_deg`` unused, ``max_tilt_deg`` bounds the searched pitch / roll and the plausible
    normal). Bad shapes and a concrete bad ``cam_height`` raise ValueError; bad depth, bad K,
    too few ground points never raise but give ``valid=False``, ``scale = INVALID_SCALE``
    and a ``reason`` (docs/dgc.md). Nothing in the outputs is NaN.

    depth: (B, H, W) | (B, H, W, 1) D_rel, H, W >= 4; K: (3, 3) | (4, 4) | (B, 3, 3) | (B, 4, 4)
    in pixels of the depth map; cam_height: h_R (metres), scalar or (B,). Returns ``DGCResult``.
    """
    depth, K3, h_r = canonical_inputs(depth, K, cam_height, "dgc_scale")
    check_method(method, "dgc_scale")
    if method == "robust":
        tilt = check_max_tilt(max_tilt_deg, "dgc_scale")
        return _dgc_robust_batch(
            depth, K3, h_r, min_ground_ratio, tilt, return_normals=return_normals
        )
    if not isinstance(s_max_deg, jax.core.Tracer) and not 0.0 < float(s_max_deg) < 90.0:
        raise ValueError(f"dgc_scale: s_max_deg must be in (0, 90) degrees, got {s_max_deg}")
    cos_thr = cos_threshold(s_max_deg)
    return _dgc_batch(depth, K3, h_r, cos_thr, min_ground_ratio, return_normals=return_normals)
