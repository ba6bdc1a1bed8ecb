"""Per-pixel surface normals from back-projected points (paper §III-B, surface normal calculation).

``P = D · K⁻¹ (u, v, 1)ᵀ`` (X right, Y down, Z forward); for 4 pairs of a pixel's 8 neighbours
``n_g = (G_{g,1} − P) × (G_{g,2} − P)`` and ``N = normalise(Σ_g n_g / ‖n_g‖)``, the one-pixel
border reflect-padded. The geometry runs on separate X, Y, Z planes (…, H, W), a layout that
vectorises far better than a trailing axis of 3.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from dnet_jax.layers import reflect_pad1

NORMAL_EPS = 1e-12  # F.normalize's eps: n / max(‖n‖, eps)

# (G_{g,1}, G_{g,2}) as (row, column) offsets: (left, up), (right, down), (up-left, down-left),
# (up-right, down-right), the reference's order and sign.
_PAIRS = (((0, -1), (-1, 0)), ((0, 1), (1, 0)), ((-1, -1), (1, -1)), ((-1, 1), (1, 1)))


def safe_rsqrt(sq, eps):
    """``1 / max(√sq, eps)`` with finite gradients everywhere (sq >= 0)."""
    return lax.rsqrt(jnp.maximum(sq, eps * eps))


def backproject_planes(depth, inv_K):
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


def usable_points(depth, inv_K):
    """Back-projected planes X, Y, Z (B, H, W) and the usable points (finite, Z > 0)."""
    X, Y, Z = backproject_planes(depth, inv_K)
    ok = jnp.isfinite(X) & jnp.isfinite(Y) & jnp.isfinite(Z) & (Z > 0)
    return X, Y, Z, ok


def interior(a, dv=0, du=0):
    """The (…, H−2, W−2) block of ``a`` shifted by (dv, du) rows/columns from the interior."""
    h, w = a.shape[-2:]
    return a[..., 1 + dv : h - 1 + dv, 1 + du : w - 1 + du]


def normal_sums(X, Y, Z, eps=NORMAL_EPS):
    """``S = Σ_g n_g / max(‖n_g‖, eps)`` on the interior: planes (…, H, W) -> 3 × (…, H−2, W−2).

    The normalised interior normal is ``S / max(‖S‖, 4·eps)``. Each component normalises with
    its own eps (equal to float precision), so that XLA fuses each into one loop instead of
    sharing the per-pair norms through 16 materialised planes (see docs/dgc.md).
    """
    P = (X, Y, Z)
    ctr = [interior(c) for c in P]
    crosses = []
    for (dv1, du1), (dv2, du2) in _PAIRS:
        ax, ay, az = (interior(c, dv1, du1) - c0 for c, c0 in zip(P, ctr))
        bx, by, bz = (interior(c, dv2, du2) - c0 for c, c0 in zip(P, ctr))
        crosses.append((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx))
    sums = []
    for k, eps_k in enumerate((eps, eps * 1.001, eps * 1.002)):
        terms = [n[k] * safe_rsqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], eps_k) for n in crosses]
        sums.append(terms[0] + terms[1] + terms[2] + terms[3])
    return tuple(sums)


def normalise(S, eps=4.0 * NORMAL_EPS):
    """``S / max(‖S‖, eps)`` for a vector given as 3 planes."""
    inv = safe_rsqrt(S[0] * S[0] + S[1] * S[1] + S[2] * S[2], eps)
    return tuple(c * inv for c in S)


def normals_planes(X, Y, Z, eps=NORMAL_EPS):
    """Surface normals from point planes (…, H, W) -> (Nx, Ny, Nz), each (…, H, W).

    ``N = normalise(Σ_g n_g / ‖n_g‖)`` on the interior (H−2, W−2), reflect-padded by one pixel.
    """
    return tuple(reflect_pad1(c, axes=(-2, -1)) for c in normalise(normal_sums(X, Y, Z, eps)))


def check_points(points, name="points"):
    """``points`` as an array of shape (B, H, W, 3) with H, W >= 4, or ValueError naming it."""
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
    points = check_points(points)
    return jnp.stack(normals_planes(points[..., 0], points[..., 1], points[..., 2]), axis=-1)
