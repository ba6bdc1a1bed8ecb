"""Dense geometrical constraint (DGC): metric scale from a relative depth map (paper §Scale recovery).

Pipeline, per frame, all pure ``jax.numpy`` and jittable:

1. back-project ``P = D_rel(p) · K⁻¹ p`` (X right, Y down, Z forward);
2. ``surface_normals``: for each pixel, 4 pairs of its 8 neighbours give
   ``n_g = (G_{g,1} − P) × (G_{g,2} − P)`` with the pairs (left, up), (right, down),
   (up-left, down-left), (up-right, down-right); ``N = normalise(Σ_g n_g / ‖n_g‖)``, and the
   one-pixel border is reflect-padded;
3. ``ground_mask``: ``|cos∠(N, (0,1,0))| > cos S_max`` and ``Y > 0``;
4. ``camera_heights``: ``h = |N · P|``;
5. ``h_M`` = the (lower) median of ``h`` over ground points, ``f_t = h_R / h_M`` (``scale_factor``),
   and ``D_abs = f_t · D_rel`` (``apply_scale``).

``dgc_scale`` is the jitted, batched evaluation form and returns a ``DGCResult`` with a
``valid`` flag; ``dgc_scale_loss`` is a differentiable training form (soft ground weight, trimmed
mean). The median is an exact selection by two counting passes over the float bit patterns
(a 16-bit radix histogram each), never a sort.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import numpy as np
import jax.numpy as jnp
from jax import lax

from dnet_jax.ground_plane import DEFAULT_MAX_TILT_DEG, check_max_tilt, fit_ground_plane
from dnet_jax.layers import reflect_pad1

NORMAL_EPS = 1e-12  # F.normalize's eps: n / max(‖n‖, eps)
DEFAULT_MIN_GROUND_RATIO = 0.0103  # the paper: DGC is reliable above 1.03 % ground points
INVALID_SCALE = 1.0  # the scale reported for an invalid frame (never NaN)

# Bits of DGCResult.reason (0 means valid).
REASON_FEW_GROUND = 1  # ground ratio under min_ground_ratio (including no ground at all)
REASON_BAD_DEPTH = 2  # some depth is NaN, ±inf or <= 0
REASON_BAD_CAM_HEIGHT = 4  # h_R is not finite or <= 0 (only reachable under jit: see dgc_scale)
REASON_BAD_K = 8  # K is singular or not finite
REASON_IMPLAUSIBLE_PLANE = 16  # robust method: fitted ground normal beyond max_tilt_deg
REASONS = {
    REASON_FEW_GROUND: "ground-point ratio under min_ground_ratio (or no ground points)",
    REASON_BAD_DEPTH: "depth has NaN, inf or non-positive values",
    REASON_BAD_CAM_HEIGHT: "camera height is not finite or not positive",
    REASON_BAD_K: "intrinsics K are singular or not finite",
    REASON_IMPLAUSIBLE_PLANE: "fitted ground plane tilted beyond max_tilt_deg",
}
METHODS = ("paper", "robust")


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


class DGCLossAux(NamedTuple):
    """Per-frame diagnostics of ``dgc_scale_loss``: all (B,)."""

    cam_height_est: jax.Array  # soft trimmed-mean camera height (depth units)
    ground_ratio: jax.Array  # mean soft ground weight
    valid: jax.Array  # frames that entered the loss


def describe_reason(code: int) -> list[str]:
    """The messages of the bits set in one ``DGCResult.reason`` value."""
    return [msg for bit, msg in REASONS.items() if int(code) & bit]


# ----------------------------------------------------------------------------------------------
# Geometry on separate X, Y, Z planes (the (…, H, W) layout vectorises far better than a
# trailing axis of 3).


def _safe_rsqrt(sq, eps):
    """``1 / max(√sq, eps)`` with finite gradients everywhere (sq >= 0)."""
    return lax.rsqrt(jnp.maximum(sq, eps * eps))


def _backproject_planes(depth, inv_K):
    """``P = D · K⁻¹ (u, v, 1)ᵀ``: depth (B, H, W), inv_K (B, 3, 3) -> X, Y, Z, each (B, H, W)."""
    h, w = depth.shape[-2:]
    u = lax.broadcasted_iota(depth.dtype, (1, h, w), 2)
    v = lax.broadcasted_iota(depth.dtype, (1, h, w), 1)
    a = inv_K.astype(depth.dtype)[:, :, :, None, None]  # (B, 3, 3, 1, 1)
    # ``+ zero`` (a runtime +0, exact) ends each coordinate on an add: when XLA fuses the planes
    # into the neighbour differences, LLVM can then not contract d·r − d'·r' into one FMA, which
    # would round differently from the reference (up to 3e-4 in N at near-degenerate pixels).
    zero = 0.0 * depth[:, :1, :1]
    return tuple(depth * (a[:, i, 0] * u + a[:, i, 1] * v + a[:, i, 2]) + zero for i in range(3))


def _interior(a, dv=0, du=0):
    """The (…, H−2, W−2) block of ``a`` shifted by (dv, du) rows/columns from the interior."""
    h, w = a.shape[-2:]
    return a[..., 1 + dv : h - 1 + dv, 1 + du : w - 1 + du]


# (G_{g,1}, G_{g,2}) as (row, column) offsets: (left, up), (right, down), (up-left, down-left),
# (up-right, down-right), the reference's order and sign.
_PAIRS = (((0, -1), (-1, 0)), ((0, 1), (1, 0)), ((-1, -1), (1, -1)), ((-1, 1), (1, 1)))


def _normal_sums(X, Y, Z, eps=NORMAL_EPS):
    """``S = Σ_g n_g / max(‖n_g‖, eps)`` on the interior: planes (…, H, W) -> 3 × (…, H−2, W−2).

    ``n_g = (G_{g,1} − P) × (G_{g,2} − P)``. The normalised interior normal is
    ``S / max(‖S‖, 4·eps)`` (normalising the sum equals normalising the mean of the four).

    Performance note: each component normalises with its own (equal to float precision) eps,
    so XLA cannot share the per-pair norms between the three components; it then fuses each
    component into one loop instead of materialising 16 intermediate planes (about 2x faster
    on CPU). Values differ only for degenerate normals with ‖n_g‖ < 1e-12.
    """
    P = (X, Y, Z)
    ctr = [_interior(c) for c in P]
    crosses = []
    for (dv1, du1), (dv2, du2) in _PAIRS:
        ax, ay, az = (_interior(c, dv1, du1) - c0 for c, c0 in zip(P, ctr))
        bx, by, bz = (_interior(c, dv2, du2) - c0 for c, c0 in zip(P, ctr))
        crosses.append((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx))
    sums = []
    for k, eps_k in enumerate((eps, eps * 1.001, eps * 1.002)):
        terms = [
            n[k] * _safe_rsqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], eps_k) for n in crosses
        ]
        sums.append(terms[0] + terms[1] + terms[2] + terms[3])
    return tuple(sums)


def _normalise(S, eps=4.0 * NORMAL_EPS):
    inv = _safe_rsqrt(S[0] * S[0] + S[1] * S[1] + S[2] * S[2], eps)
    return tuple(c * inv for c in S)


def _normals_planes(X, Y, Z, eps=NORMAL_EPS):
    """Surface normals from point planes (…, H, W) -> (Nx, Ny, Nz), each (…, H, W).

    ``N = normalise(Σ_g n_g / ‖n_g‖)`` on the interior (H−2, W−2), reflect-padded by one pixel.
    """
    return tuple(reflect_pad1(c, axes=(-2, -1)) for c in _normalise(_normal_sums(X, Y, Z, eps)))


def _check_points(points, name="points"):
    points = jnp.asarray(points)
    if points.ndim != 4 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, H, W, 3), got {points.shape}")
    if points.shape[1] < 4 or points.shape[2] < 4:
        raise ValueError(
            f"{name} needs H, W >= 4 (8-neighbourhood plus reflect padding), got {points.shape}"
        )
    return points


def surface_normals(points):
    """Per-pixel surface normals from 8 neighbours in 4 pairs (paper eq. n_g, N).

    ``n_g = (G_{g,1} − P_ij) × (G_{g,2} − P_ij)``, ``N = normalise(Σ_g n_g / ‖n_g‖)``, pairs
    (left, up), (right, down), (up-left, down-left), (up-right, down-right); the border is
    reflect-padded. For camera-frame points of a plane the normal points away from the camera
    (``N · P > 0``): ground gives ≈ (0, 1, 0).

    Args:
      points: (B, H, W, 3) camera-frame points, H, W >= 4.
    Returns:
      (B, H, W, 3) unit normals (zero where all four cross products vanish).
    """
    points = _check_points(points)
    return jnp.stack(_normals_planes(points[..., 0], points[..., 1], points[..., 2]), axis=-1)


def _cos_threshold(s_max_deg):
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
    normals = _check_points(normals, "normals")
    points = _check_points(points)
    norm = jnp.sqrt(jnp.sum(normals * normals, axis=-1))
    cos = normals[..., 1] / jnp.maximum(norm, 1e-6)
    return (jnp.abs(cos) > _cos_threshold(s_max_deg)) & (points[..., 1] > 0)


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


# ----------------------------------------------------------------------------------------------
# Exact selection without sorting, batched over a leading axis.

_RADIX_BITS = 16
_RADIX_BINS = 1 << _RADIX_BITS
_SIGN = np.uint32(0x80000000)


def _order_key(x):
    """float32 -> uint32 with the same order (−0 just below +0): flip all bits of negatives,
    set the sign bit of non-negatives."""
    bits = lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)
    return jnp.where(bits >= _SIGN, ~bits, bits | _SIGN)


def _from_order_key(key):
    bits = jnp.where(key >= _SIGN, key & np.uint32(0x7FFFFFFF), ~key)
    return lax.bitcast_convert_type(bits, jnp.float32)


def _pick(a, i):
    """``a[b, i[b]]`` for a (B, n, …) and i (B,)."""
    return jnp.take_along_axis(a, i.reshape((-1,) + (1,) * (a.ndim - 1)), axis=1)[:, 0]


def _crossing(hist, target):
    """Per frame, the first bin whose inclusive cumulative weight exceeds ``target``.

    hist (B, 65536), target (B,). Two levels (256 rows × 256) keep every cumulative sum short
    (XLA's CPU cumsum of 65536 entries alone costs ~0.5 ms).
    Returns ``(bin (B,), weight strictly before that bin (B,))``.
    """
    b = hist.shape[0]
    rows = hist.reshape(b, 256, _RADIX_BINS // 256)
    row_tot = jnp.sum(rows, axis=2)
    row_cum = lax.associative_scan(jnp.add, row_tot, axis=1)
    r = jnp.minimum(jnp.sum(row_cum <= target[:, None], axis=1), 255)
    before_r = _pick(row_cum - row_tot, r)
    row = _pick(rows, r)
    col_cum = lax.associative_scan(jnp.add, row, axis=1) + before_r[:, None]
    c = jnp.minimum(jnp.sum(col_cum <= target[:, None], axis=1), rows.shape[2] - 1)
    return r * rows.shape[2] + c, _pick(col_cum - row, c)


def _histogram(chunks, digit, weighted, b):
    """(B, 65536) Σ weight per 16-bit digit over the valid entries of the chunks
    ``(key (B, …), valid (B, …), weight (B, …) | None)``. One flat scatter-add per chunk with
    frame offsets (a vmapped scatter would build (N, 2) index arrays)."""
    offset = (jnp.arange(b, dtype=jnp.int32) * _RADIX_BINS)[:, None]
    if not weighted:
        hist = jnp.zeros(b * _RADIX_BINS, jnp.int32)
        for key, valid, _ in chunks:
            idx = digit(key.reshape(b, -1)).astype(jnp.int32) + offset
            idx = jnp.where(valid.reshape(b, -1), idx, b * _RADIX_BINS)
            hist = hist.at[idx.ravel()].add(1, mode="drop")
    else:
        hist = jnp.zeros(b * _RADIX_BINS, jnp.float32)
        for key, valid, w in chunks:
            idx = digit(key.reshape(b, -1)).astype(jnp.int32) + offset
            upd = jnp.where(valid, w, 0.0).reshape(b, -1)
            hist = hist.at[idx.ravel()].add(upd.ravel(), mode="drop")
    return hist.reshape(b, _RADIX_BINS)


def _select_key(chunks, target_of_total, weighted=False):
    """Per frame, the smallest key ``x`` with ``Σ_{valid, key <= x} weight > target``
    (weight 1 unless ``weighted``), over chunks ``(key uint32 (B, …), valid bool, weight)``,
    where ``target = target_of_total(Σ weight)``.

    Two radix passes of 16 bits, each one scatter-add histogram: the high halves, find the bin
    where the cumulative weight crosses ``target``; then the low halves of the keys in that bin.
    Returns ``(key (B,), total weight (B,))``.
    """
    b = chunks[0][0].shape[0]

    def hi(k):
        return k >> _RADIX_BITS

    def lo(k):
        return k & np.uint32(_RADIX_BINS - 1)

    hist1 = _histogram(chunks, hi, weighted, b)
    total = jnp.sum(hist1, axis=1)
    target = target_of_total(total)
    b1, before1 = _crossing(hist1, target)
    b1u = b1.astype(jnp.uint32)
    in_b1 = [(k, v & (hi(k) == b1u.reshape((b,) + (1,) * (k.ndim - 1))), w) for k, v, w in chunks]
    b2, _ = _crossing(_histogram(in_b1, lo, weighted, b), target - before1)
    return (b1u << _RADIX_BITS) | b2.astype(jnp.uint32), total


def _lower_median_chunks(chunks):
    """Per-frame lower median over the valid entries of ``[(values (B, …), valid), …]``."""
    keyed = [(_order_key(v), m, None) for v, m in chunks]
    key, n = _select_key(keyed, lambda n: jnp.maximum(n - 1, 0) // 2)
    return jnp.where(n > 0, _from_order_key(key), 0.0), n


def masked_lower_median(values, mask):
    """Exact lower median of ``values[mask]`` over the last axis (torch.median's convention):
    the element of 0-based rank ``(n − 1) // 2`` among the n selected values, found by two
    counting passes (radix selection), not by sorting.

    Args:
      values: (..., N) float32; mask: (..., N) bool.
    Returns:
      ``(median (...), n (...))``; median is 0.0 where n == 0.
    """
    values, mask = jnp.asarray(values), jnp.asarray(mask)
    lead = values.shape[:-1]
    med, n = _lower_median_chunks(
        [(values.reshape(-1, values.shape[-1]), mask.reshape(-1, mask.shape[-1]))]
    )
    return med.reshape(lead).astype(values.dtype), n.reshape(lead)


def weighted_quantile(values, weights, q):
    """Weighted ``q``-quantile over the last axis: the smallest value v with
    ``Σ_{x <= v} w > q · Σ w`` (w >= 0), by the same two radix passes (no sort).

    values, weights: (..., N); q: scalar in [0, 1). Returns (...); 0.0 where Σ w == 0.
    """
    values = jnp.asarray(values)
    lead = values.shape[:-1]
    values = values.reshape(-1, values.shape[-1])
    weights = jnp.asarray(weights, jnp.float32).reshape(values.shape)
    key, total = _select_key(
        [(_order_key(values), weights > 0, weights)], lambda t: q * t, weighted=True
    )
    return jnp.where(total > 0, _from_order_key(key), 0.0).reshape(lead)


# ----------------------------------------------------------------------------------------------
# Input checks shared by the hard and the soft forms.


def _canonical_inputs(depth, K, cam_height, fn):
    """Static checks on shapes (and on a concrete camera height), outside jit.

    Returns ``(depth, K3 (B, 3, 3) float32, h_R (B,) float32)`` so that one compiled program
    serves every accepted K / height form (numpy inputs are reshaped without any dispatch).
    """
    dshape = np.shape(depth)
    if not (len(dshape) == 3 or (len(dshape) == 4 and dshape[-1] == 1)):
        raise ValueError(f"{fn}: depth must be (B, H, W) or (B, H, W, 1), got {dshape}")
    b, h, w = dshape[:3]
    if h < 4 or w < 4:
        raise ValueError(
            f"{fn}: depth needs H, W >= 4 (8-neighbourhood plus reflect padding), got {dshape}"
        )
    kshape = np.shape(K)
    if (
        len(kshape) not in (2, 3)
        or kshape[-2:] not in ((3, 3), (4, 4))
        or (len(kshape) == 3 and kshape[0] != b)
    ):
        raise ValueError(
            f"{fn}: K must be (3, 3), (4, 4), (B, 3, 3) or (B, 4, 4) with B = {b}, got {kshape}"
        )
    hshape = np.shape(cam_height)
    if len(hshape) > 1 or (len(hshape) == 1 and hshape[0] not in (1, b)):
        raise ValueError(
            f"{fn}: camera height must be a scalar or shape ({b},), got shape {hshape}"
        )
    if not isinstance(cam_height, jax.core.Tracer):
        h_r = np.asarray(cam_height, np.float64)
        if not np.all(np.isfinite(h_r) & (h_r > 0)):
            raise ValueError(
                f"{fn}: camera height must be finite and > 0 (metres), got {cam_height}"
            )
    xp = jnp if isinstance(K, jax.Array) else np
    K3 = xp.broadcast_to(xp.asarray(K, np.float32)[..., :3, :3], (b, 3, 3))
    xp = jnp if isinstance(cam_height, jax.Array) else np
    h_r = xp.broadcast_to(xp.asarray(cam_height, np.float32), (b,))
    return depth, K3, h_r


def _squeeze_depth(depth):
    depth = jnp.asarray(depth, jnp.float32)
    return depth[..., 0] if depth.ndim == 4 else depth


def _check_frames(depth, K3, h_real):
    """Per-frame validity (B,) reason bits, plus inv_K (identity where K is bad) and h_R
    (1 where it is bad), so that nothing downstream turns NaN."""
    depth_ok = jnp.all(jnp.isfinite(depth) & (depth > 0), axis=(1, 2))
    inv_K = jnp.linalg.inv(K3)
    eye = jnp.eye(3, dtype=K3.dtype)
    resid = jnp.max(jnp.abs(K3 @ inv_K - eye), axis=(1, 2))

    def finite(a):
        return jnp.all(jnp.isfinite(a), axis=(1, 2))

    k_ok = finite(K3) & finite(inv_K) & (resid < 1e-3)
    h_ok = jnp.isfinite(h_real) & (h_real > 0)
    reason = (
        jnp.where(depth_ok, 0, REASON_BAD_DEPTH)
        | jnp.where(h_ok, 0, REASON_BAD_CAM_HEIGHT)
        | jnp.where(k_ok, 0, REASON_BAD_K)
    ).astype(jnp.int32)
    inv_K = jnp.where(k_ok[:, None, None], inv_K, eye)
    return inv_K, jnp.where(h_ok, h_real, 1.0), reason


# ----------------------------------------------------------------------------------------------
# Evaluation form.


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
    X, Y, Z = _backproject_planes(depth, inv_K)
    S = _normal_sums(X, Y, Z)
    # Interior: ground test and height in one pass, ‖S‖ recomputed rather than normalising S.
    inv = _safe_rsqrt(S[0] * S[0] + S[1] * S[1] + S[2] * S[2], 4.0 * NORMAL_EPS)
    Xc, Yc, Zc = _interior(X), _interior(Y), _interior(Z)
    ground = (jnp.abs(S[1] * inv) > cos_thr) & (Yc > 0)
    h_int = jnp.where(ground, jnp.abs((S[0] * Xc + S[1] * Yc + S[2] * Zc) * inv), jnp.inf)
    # Border (reflect-padded normals): four thin strips.
    N_int = _normalise(S)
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
    b, h, w = depth.shape

    def inf(*shape):
        return jnp.full(shape, jnp.inf, depth.dtype)

    strips = [inf(b, w), inf(b, w), inf(b, h - 2), inf(b, h - 2)]
    return (
        inf(b, h - 2, w - 2),
        strips,
        jnp.zeros((b, h, w, 3), depth.dtype) if return_normals else None,
    )


@jax.jit(static_argnames=("return_normals",))
def _dgc_batch(depth, K3, h_real, cos_thr, min_ratio, return_normals=False):
    depth = _squeeze_depth(depth)
    inv_K, h_real, reason = _check_frames(depth, K3, h_real)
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
    chunks = [
        (lax.bitcast_convert_type(c, jnp.uint32), c < jnp.inf, None) for c in [h_int] + strips
    ]
    key, n = _select_key(chunks, lambda n: jnp.maximum(n - 1, 0) // 2)  # heights >= 0: bits sort
    h_m = jnp.where(n > 0, lax.bitcast_convert_type(key, jnp.float32), 0.0)
    top, bottom, left, right = (c < jnp.inf for c in strips)
    middle = jnp.concatenate([left[:, :, None], h_int < jnp.inf, right[:, :, None]], axis=2)
    mask = jnp.concatenate([top[:, None], middle, bottom[:, None]], axis=1)

    ratio = n.astype(jnp.float32) / float(depth.shape[1] * depth.shape[2])
    few = (n == 0) | (ratio < min_ratio)
    reason = reason | jnp.where(few, REASON_FEW_GROUND, 0).astype(jnp.int32)
    valid = reason == 0
    scale = jnp.where(valid, h_real / jnp.where(valid, h_m, 1.0), INVALID_SCALE)
    return DGCResult(scale, h_m, ratio, mask, valid, reason, normals)


def _usable_points(depth, inv_K):
    """Back-projected planes X, Y, Z (B, H, W) and the usable points (finite, Z > 0)."""
    X, Y, Z = _backproject_planes(depth, inv_K)
    ok = jnp.isfinite(X) & jnp.isfinite(Y) & jnp.isfinite(Z) & (Z > 0)
    return X, Y, Z, ok


@jax.jit(static_argnames=("max_tilt_deg", "return_normals"))
def _dgc_robust_batch(depth, K3, h_real, min_ratio, max_tilt_deg, return_normals=False):
    depth = _squeeze_depth(depth)
    inv_K, h_real, reason = _check_frames(depth, K3, h_real)
    X, Y, Z, ok = _usable_points(depth, inv_K)
    fit = fit_ground_plane(X, Y, Z, ok, max_tilt_deg)
    ratio = jnp.mean(fit.inliers.astype(jnp.float32), axis=(1, 2))
    few = (fit.height <= 0) | (ratio < min_ratio)
    reason = (
        reason
        | jnp.where(few, REASON_FEW_GROUND, 0)
        | jnp.where(fit.tilt_deg > max_tilt_deg, REASON_IMPLAUSIBLE_PLANE, 0)
    ).astype(jnp.int32)
    valid = reason == 0
    scale = jnp.where(valid, h_real / jnp.where(valid, fit.height, 1.0), INVALID_SCALE)
    normals = jnp.stack(_normals_planes(X, Y, Z), axis=-1) if return_normals else None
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
    cam_height=1.65,
    *,
    s_max_deg: float = 5.0,
    min_ground_ratio: float = DEFAULT_MIN_GROUND_RATIO,
    return_normals: bool = False,
    method: str = "paper",
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
) -> DGCResult:
    """DGC scale recovery ``f_t = h_R / Median{|N·P| : P ∈ GP}`` for a batch of frames (jitted).

    ``h_M`` is torch.median's lower median: rank ``(n − 1) // 2`` of the n ground heights, found
    by an exact radix selection (two scatter-add histograms), not a sort.

    Args:
      depth: (B, H, W) or (B, H, W, 1) relative depth D_rel, H, W >= 4.
      K: (3, 3) | (4, 4) | (B, 3, 3) | (B, 4, 4) intrinsics in pixels of the depth map's size.
      cam_height: h_R in metres, scalar or (B,).
      s_max_deg: S_max, the ground-normal tolerance in degrees.
      min_ground_ratio: frames with fewer ground points (fraction of H·W) are invalid.
      return_normals: also return the (B, H, W, 3) normals.
      method: ``"paper"`` (the default, the reference's selection above) or ``"robust"``: the
        ground plane ``N_g · P = h_M`` fitted to the points themselves
        (:mod:`dnet_jax.ground_plane`: plane hypotheses over camera pitch and roll, then a
        trimmed least-squares fit), robust to pitch, roll, noisy depth and walls. ``s_max_deg``
        is unused there; the result also carries ``ground_normal``, ``pitch_deg``, ``roll_deg``.
      max_tilt_deg: robust only: the pitch / roll searched, and the plausibility limit on the
        fitted normal's angle with (0, 1, 0) (``REASON_IMPLAUSIBLE_PLANE`` beyond it).

    Errors and flags:
      * a bad shape (depth, K, cam_height) raises ValueError naming it;
      * a concrete camera height that is not finite or <= 0 raises ValueError; under an outer
        ``jit`` (traced value) that frame gets ``REASON_BAD_CAM_HEIGHT`` instead;
      * NaN / inf / non-positive depth (``REASON_BAD_DEPTH``), a singular or non-finite K
        (``REASON_BAD_K``) and a ground ratio under ``min_ground_ratio`` or no ground at all
        (``REASON_FEW_GROUND``) never raise: the frame gets ``valid=False`` and
        ``scale = INVALID_SCALE`` (1.0). Nothing in the scalar outputs is NaN: NaN / inf points
        fail the ground test and a bad K is replaced by the identity, so mask, ratio and
        ``cam_height_est`` stay finite (diagnostic only for such frames). A point whose height
        overflows float32 counts as not ground.
    Returns:
      ``DGCResult``.
    """
    depth, K3, h_r = _canonical_inputs(depth, K, cam_height, "dgc_scale")
    if method not in METHODS:
        raise ValueError(f"dgc_scale: method must be one of {METHODS}, got {method!r}")
    if method == "robust":
        tilt = check_max_tilt(max_tilt_deg, "dgc_scale")
        return _dgc_robust_batch(
            depth, K3, h_r, min_ground_ratio, tilt, return_normals=return_normals
        )
    if not isinstance(s_max_deg, jax.core.Tracer) and not 0.0 < float(s_max_deg) < 90.0:
        raise ValueError(f"dgc_scale: s_max_deg must be in (0, 90) degrees, got {s_max_deg}")
    cos_thr = _cos_threshold(s_max_deg)
    return _dgc_batch(depth, K3, h_r, cos_thr, min_ground_ratio, return_normals=return_normals)


# ----------------------------------------------------------------------------------------------
# Training form.


@jax.jit(static_argnames=("trim", "weight_grad", "normal_grad", "kind", "scale_only"))
def _loss_batch(
    depth,
    K3,
    h_real,
    cos_thr,
    tau,
    tau_y,
    min_ratio,
    trim,
    weight_grad,
    normal_grad,
    kind,
    scale_only=False,
):
    depth = _squeeze_depth(depth)
    inv_K, h_real, reason = _check_frames(depth, K3, h_real)
    depth = _loss_depth(depth, scale_only)
    X, Y, Z = _backproject_planes(depth, inv_K)
    Nx, Ny, Nz = _normals_planes(X, Y, Z)
    if not normal_grad:
        Nx, Ny, Nz = (lax.stop_gradient(c) for c in (Nx, Ny, Nz))
    sin_below = Y * _safe_rsqrt(X * X + Y * Y + Z * Z, 1e-12)  # sine of the ray's depression
    w = jax.nn.sigmoid((jnp.abs(Ny) - cos_thr) / tau) * jax.nn.sigmoid(sin_below / tau_y)
    if not weight_grad:
        w = lax.stop_gradient(w)
    heights = jnp.abs(Nx * X + Ny * Y + Nz * Z)
    b = depth.shape[0]
    h_sg, w_sg = lax.stop_gradient(heights).reshape(b, -1), lax.stop_gradient(w).reshape(b, -1)
    lo = weighted_quantile(h_sg, w_sg, trim[0])[:, None, None]
    hi = weighted_quantile(h_sg, w_sg, trim[1])[:, None, None]
    inlier = lax.stop_gradient(((heights >= lo) & (heights <= hi)).astype(w.dtype))
    ww = w * inlier
    w_sum = jnp.sum(ww, axis=(1, 2))
    h_est = jnp.sum(ww * heights, axis=(1, 2)) / jnp.maximum(w_sum, 1e-20)
    ratio = jnp.mean(w, axis=(1, 2))
    valid = lax.stop_gradient((reason == 0) & (ratio >= min_ratio) & (w_sum > 1e-6) & (h_est > 0))
    return _height_loss(h_est, h_real, ratio, valid, kind)


def _loss_depth(depth, scale_only):
    """Bad pixels replaced by 1 (finite gradients); with ``scale_only``, ``D = c · sg(D / c)``,
    ``log c = mean log D``: the same values, the gradient along each frame's c only."""
    depth = jnp.where(jnp.isfinite(depth) & (depth > 0), depth, 1.0)
    if scale_only:
        log_c = jnp.mean(jnp.log(depth), axis=(1, 2), keepdims=True)
        depth = jnp.exp(log_c) * lax.stop_gradient(depth * jnp.exp(-log_c))
    return depth


def _height_loss(h_est, h_real, ratio, valid, kind):
    """Mean over the valid frames of ``|log(h_est / h_R)|`` or ``(h_est − h_R)² / h_R²``."""
    h_safe = jnp.where(valid, h_est, 1.0)  # invalid frames: 1 vs 1, zero loss and gradient
    h_ref = jnp.where(valid, h_real, 1.0)
    if kind == "log_l1":
        per = jnp.abs(jnp.log(h_safe) - jnp.log(h_ref))
    else:  # "rel_l2"
        per = (h_safe - h_ref) ** 2 / (h_ref * h_ref)
    per = jnp.where(valid, per, 0.0)
    n_valid = jnp.sum(valid.astype(per.dtype))
    aux = DGCLossAux(jnp.where(valid, h_est, 0.0), ratio, valid)
    return jnp.sum(per) / jnp.maximum(n_valid, 1.0), aux


@jax.jit(static_argnames=("kind", "scale_only", "max_tilt_deg"))
def _robust_loss_batch(depth, K3, h_real, min_ratio, kind, scale_only, max_tilt_deg):
    """The robust plane (no gradient) with ``h_est = mean over its inliers of N_g · P``."""
    depth = _squeeze_depth(depth)
    inv_K, h_real, reason = _check_frames(depth, K3, h_real)
    depth = _loss_depth(depth, scale_only)
    X, Y, Z, ok = _usable_points(depth, inv_K)
    fit = fit_ground_plane(*(lax.stop_gradient(c) for c in (X, Y, Z)), ok, max_tilt_deg)
    inl = fit.inliers.astype(depth.dtype)
    n = fit.normal[:, :, None, None]
    heights = n[:, 0] * X + n[:, 1] * Y + n[:, 2] * Z
    cnt = jnp.sum(inl, axis=(1, 2))
    h_est = jnp.sum(inl * heights, axis=(1, 2)) / jnp.maximum(cnt, 1.0)
    ratio = jnp.mean(inl, axis=(1, 2))
    valid = lax.stop_gradient(
        (reason == 0) & (ratio >= min_ratio) & (h_est > 0) & (fit.tilt_deg <= max_tilt_deg)
    )
    return _height_loss(h_est, h_real, ratio, valid, kind)


def dgc_scale_loss(
    depth,
    K,
    h_real=1.65,
    *,
    s_max_deg: float = 5.0,
    temperature: float = 1e-3,
    y_temperature: float = 1e-2,
    trim: tuple[float, float] = (0.25, 0.75),
    min_ground_ratio: float = DEFAULT_MIN_GROUND_RATIO,
    weight_grad: bool = False,
    normal_grad: bool = False,
    kind: str = "log_l1",
    scale_only: bool = False,
    method: str = "paper",
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
):
    """Differentiable DGC loss pinning the predicted depth to metric scale.

    ``method="robust"`` takes h_est from the robust ground plane instead
    (:mod:`dnet_jax.ground_plane`, fitted without gradient): ``h_est = mean over its inlier
    pixels of N_g · P``, differentiable through P; ``ratio`` is the inlier ratio, and a frame
    whose plane is tilted beyond ``max_tilt_deg`` is invalid. The soft-weight options
    (``s_max_deg``, temperatures, ``trim``, ``weight_grad``, ``normal_grad``) are the paper
    method's only.

    Soft ground weight ``w = σ((|N_y| − cos S_max)/τ) · σ((Y/‖P‖)/τ_y)`` (τ = ``temperature``,
    τ_y = ``y_temperature``: ``Y/‖P‖`` is the sine of the ray's angle below the horizon, so the
    weight is invariant to the depth's scale). Robust height: the w-weighted mean of ``h = |N·P|``
    over points between the weighted ``trim`` quantiles q_lo, q_hi (exact weighted selection),
    ``h_est = Σ w·[q_lo <= h <= q_hi]·h / Σ w·[q_lo <= h <= q_hi]``. Per frame
    ``|log(h_est / h_R)|`` (``kind="log_l1"``) or ``(h_est − h_R)² / h_R²`` (``"rel_l2"``),
    averaged over the valid frames.

    Differentiable w.r.t. ``depth`` through the points P in ``h = |N·P|``, and also through the
    normals N when ``normal_grad=True``. N is scale-invariant, so the gradient along the depth's
    scale is exact either way (``h_est(c·D) = c·h_est(D)``: the loss pulls the scale towards
    metric); N's own gradient only tilts local geometry and is off by default, also because
    XLA:CPU fuses its backward pass badly (about 100 ms per 192x640 frame instead of ~10 ms).
    Stopped gradients: N unless ``normal_grad``, the soft weights w unless ``weight_grad``, the
    trim quantiles and the inlier indicator, and the validity flags. K and h_R get gradients
    too but are not meant to be trained. Norms are eps-guarded and bad depth pixels are
    replaced by 1 before the geometry, so gradients are finite for any input. A frame with soft
    ground ratio ``mean(w) < min_ground_ratio`` (e.g. all sky), bad depth or bad K contributes 0
    with zero gradient (``aux.valid`` False); a batch with no valid frame has loss 0. Shapes and
    a concrete bad ``h_real`` raise ValueError as in ``dgc_scale``.

    ``scale_only=True`` passes the gradient through each frame's global scale alone:
    ``D = c · sg(D / c)`` with ``log c = mean(log D)``, the same loss value, and ``∂L/∂D_ij =
    (∂L/∂log c) / (H·W·D_ij)``, a uniform relative rescaling. Otherwise the gradient reaches only
    the inlier ground pixels, and training can bend the road instead of rescaling the scene.

    Returns:
      ``(loss scalar, DGCLossAux)``.
    """
    depth, K3, h_r = _canonical_inputs(depth, K, h_real, "dgc_scale_loss")
    if kind not in ("log_l1", "rel_l2"):
        raise ValueError(f"dgc_scale_loss: kind must be 'log_l1' or 'rel_l2', got {kind!r}")
    if method not in METHODS:
        raise ValueError(f"dgc_scale_loss: method must be one of {METHODS}, got {method!r}")
    if method == "robust":
        tilt = check_max_tilt(max_tilt_deg, "dgc_scale_loss")
        return _robust_loss_batch(depth, K3, h_r, min_ground_ratio, kind, scale_only, tilt)
    trim = tuple(float(t) for t in trim)
    if len(trim) != 2 or not 0.0 <= trim[0] < trim[1] < 1.0:
        raise ValueError(f"dgc_scale_loss: trim must be (lo, hi) with 0 <= lo < hi < 1, got {trim}")
    if not isinstance(temperature, jax.core.Tracer) and not (
        float(temperature) > 0 and float(y_temperature) > 0
    ):
        raise ValueError(
            f"dgc_scale_loss: temperatures must be > 0, got {temperature}, {y_temperature}"
        )
    return _loss_batch(
        depth,
        K3,
        h_r,
        _cos_threshold(s_max_deg),
        temperature,
        y_temperature,
        min_ground_ratio,
        trim,
        weight_grad,
        normal_grad,
        kind,
        scale_only,
    )
