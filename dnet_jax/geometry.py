"""Camera geometry for self-supervised depth: pure ``jax.numpy``, NHWC, batched.

Conventions (design.md):
  * pixel ``p = (u, v, 1)ᵀ`` with ``u`` the column and ``v`` the row, pixel centres at integers;
  * ``K`` is 3×3 or 4×4 in pixels of the array's own resolution; poses are 4×4 camera-to-camera;
  * sampling matches ``grid_sample(padding_mode="border", align_corners=True)``: coordinates are
    clamped to ``[0, W−1] × [0, H−1]`` and interpolated bilinearly between pixel centres.
"""

from __future__ import annotations

import jax.numpy as jnp

_EPS_PROJECT = 1e-7  # added to z before the perspective divide, as the reference does


def disp_to_depth(disp, min_depth: float, max_depth: float):
    """Monodepth2's scaled disparity.

    ``d_s = 1/max + (1/min − 1/max)·σ`` and ``D = 1/d_s``.

    Args:
      disp: sigmoid output in [0, 1], any shape.
    Returns:
      ``(scaled_disp, depth)``, both with the shape of ``disp``.
    """
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def as_4x4(K):
    """Embed a (..., 3, 3) intrinsics matrix in (..., 4, 4); a (..., 4, 4) passes through.

    Raises:
      ValueError: naming the shape, when ``K`` is neither 3×3 nor 4×4.
    """
    K = jnp.asarray(K)
    if K.ndim < 2 or K.shape[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(f"intrinsics K must have shape (..., 3, 3) or (..., 4, 4), got {K.shape}")
    if K.shape[-2:] == (4, 4):
        return K
    out = jnp.zeros(K.shape[:-2] + (4, 4), K.dtype)
    out = out.at[..., :3, :3].set(K)
    return out.at[..., 3, 3].set(1.0)


def scale_intrinsics(K, sx: float, sy: float):
    """Intrinsics for an image resized by (sx, sy): rows 0 and 1 of K are scaled.

    Monodepth2 stores K normalised by the image size and multiplies row 0 by W and row 1 by H;
    this is the same for K already in pixels of another size.
    """
    K = as_4x4(K)
    s = jnp.array([sx, sy, 1.0, 1.0], K.dtype)
    return K * s[:, None]


def pixel_grid(height: int, width: int, dtype=jnp.float32):
    """Homogeneous pixel coordinates ``p = (u, v, 1)``: shape (H, W, 3)."""
    v, u = jnp.meshgrid(
        jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij"
    )
    return jnp.stack([u, v, jnp.ones_like(u)], axis=-1)


def backproject(depth, inv_K):
    """Back-projection ``P = D(p) · K⁻¹ p`` (paper eq. for D^rel_t p = K P).

    Args:
      depth: (B, H, W, 1) or (B, H, W) depth.
      inv_K: (B, 3, 3) or (B, 4, 4) inverse intrinsics (or one unbatched matrix).
    Returns:
      points: (B, H, W, 3) camera-frame points (X right, Y down, Z forward).
    """
    depth = jnp.asarray(depth)
    if depth.ndim == 3:
        depth = depth[..., None]
    _, h, w, _ = depth.shape
    inv_K = jnp.asarray(inv_K)
    if inv_K.shape[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(f"inv_K must have shape (..., 3, 3) or (..., 4, 4), got {inv_K.shape}")
    inv_K3 = inv_K[..., :3, :3]
    if inv_K3.ndim == 2:
        inv_K3 = inv_K3[None]
    rays = jnp.einsum("bij,hwj->bhwi", inv_K3, pixel_grid(h, w, depth.dtype))
    return depth * rays


def transform_points(points, T):
    """``P' = R P + t`` for a 4×4 ``T``: points (B, H, W, 3), T (B, 4, 4) -> (B, H, W, 3)."""
    return jnp.einsum("bij,bhwj->bhwi", T[:, :3, :3], points) + T[:, None, None, :3, 3]


def project(points, K, T=None):
    """Perspective projection ``p ~ K (T P)`` with the reference's ``z + 1e-7`` divide.

    Args:
      points: (B, H, W, 3) camera-frame points.
      K: (B, 3|4, 3|4) intrinsics in pixels.
      T: optional (B, 4, 4) pose applied before projecting.
    Returns:
      pix: (B, H, W, 2) pixel coordinates (u, v).
    """
    if T is not None:
        points = transform_points(points, T)
    K3 = as_4x4(K)[..., :3, :3]
    if K3.ndim == 2:
        K3 = K3[None]
    cam = jnp.einsum("bij,bhwj->bhwi", K3, points)
    return cam[..., :2] / (cam[..., 2:3] + _EPS_PROJECT)


def rot_from_axisangle(vec):
    """Rodrigues' formula: axis-angle (..., 3) -> homogeneous rotation (..., 4, 4).

    ``θ = ‖v‖``, ``a = v / (θ + 1e-7)``,
    ``R = cos θ · I + (1 − cos θ) a aᵀ + sin θ [a]×``.
    """
    vec = jnp.asarray(vec)
    sq = jnp.sum(vec * vec, axis=-1, keepdims=True)
    # safe norm: the gradient at θ = 0 is 0 (as the reference's), not NaN
    angle = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    axis = vec / (angle + 1e-7)
    ca, sa = jnp.cos(angle)[..., 0], jnp.sin(angle)[..., 0]
    c1 = 1.0 - ca
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    rows = [
        [ca + x * x * c1, x * y * c1 - z * sa, x * z * c1 + y * sa],
        [y * x * c1 + z * sa, ca + y * y * c1, y * z * c1 - x * sa],
        [z * x * c1 - y * sa, z * y * c1 + x * sa, ca + z * z * c1],
    ]
    R = jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)
    out = jnp.zeros(vec.shape[:-1] + (4, 4), vec.dtype)
    out = out.at[..., :3, :3].set(R)
    return out.at[..., 3, 3].set(1.0)


def translation_matrix(t):
    """(..., 3) translation -> (..., 4, 4) homogeneous matrix ``[I | t]``."""
    t = jnp.asarray(t)
    eye = jnp.broadcast_to(jnp.eye(4, dtype=t.dtype), t.shape[:-1] + (4, 4))
    return eye.at[..., :3, 3].set(t)


def transformation_from_parameters(axisangle, translation, invert: bool = False):
    """Pose network output -> 4×4 camera-to-camera transform.

    ``M = [R | t]`` when ``invert`` is False, and its inverse ``[Rᵀ | −Rᵀ t]`` when True
    (the pose net predicts t->t' for t' = +1, and its inverse is used for t' = −1).

    Args:
      axisangle, translation: (..., 3).
    Returns:
      (..., 4, 4).
    """
    R = rot_from_axisangle(axisangle)
    t = jnp.asarray(translation)
    if invert:
        R = jnp.swapaxes(R, -1, -2)
        t = -t
        return R @ translation_matrix(t)
    return translation_matrix(t) @ R


def bilinear_sample(image, pix):
    """Sample ``image`` at pixel coordinates with border padding (align_corners=True semantics).

    ``grid_sample(image, grid, padding_mode="border", align_corners=True)`` with
    ``grid = 2·pix / (size − 1) − 1`` is exactly this: clamp ``u`` to [0, W−1] and ``v`` to
    [0, H−1], then interpolate between the four surrounding pixel centres.

    Args:
      image: (B, H, W, C).
      pix: (B, h, w, 2) pixel coordinates (u, v) into ``image``.
    Returns:
      (B, h, w, C).
    """
    b, height, width, c = image.shape
    u = jnp.clip(pix[..., 0], 0.0, width - 1.0)
    v = jnp.clip(pix[..., 1], 0.0, height - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, width - 2 if width > 1 else 0)
    v0 = jnp.clip(jnp.floor(v), 0, height - 2 if height > 1 else 0)
    du = (u - u0)[..., None]
    dv = (v - v0)[..., None]
    u0i = u0.astype(jnp.int32)
    v0i = v0.astype(jnp.int32)
    u1i = jnp.minimum(u0i + 1, width - 1)
    v1i = jnp.minimum(v0i + 1, height - 1)
    flat = image.reshape(b, height * width, c)

    def gather(vi, ui):
        idx = (vi * width + ui).reshape(b, -1, 1)
        return jnp.take_along_axis(flat, idx, axis=1).reshape(pix.shape[:-1] + (c,))

    top = gather(v0i, u0i) * (1.0 - du) + gather(v0i, u1i) * du
    bottom = gather(v1i, u0i) * (1.0 - du) + gather(v1i, u1i) * du
    return top * (1.0 - dv) + bottom * dv


def reprojection_coords(depth, T, K, inv_K=None):
    """Pixel coordinates in the source view of every target pixel: ``p' ~ K T D K⁻¹ p``.

    Args:
      depth: (B, H, W, 1) target depth; T: (B, 4, 4) target->source; K: (B, 3|4, 3|4).
      inv_K: optional precomputed inverse of K.
    Returns:
      (B, H, W, 2) pixel coordinates (u, v) in the source image.
    """
    K4 = as_4x4(K)
    if inv_K is None:
        inv_K = jnp.linalg.inv(K4)
    return project(backproject(depth, inv_K), K4, T)


def inverse_warp(source, depth, T, K, inv_K=None):
    """Rebuild the target view from a source image: ``I_{t'→t}(p) = I_{t'}⟨K T D(p) K⁻¹ p⟩``.

    Args:
      source: (B, H, W, C) source image I_{t'} at the depth map's resolution.
      depth: (B, H, W, 1) target depth D_t.
      T: (B, 4, 4) pose from the target camera to the source camera.
      K: (B, 3|4, 3|4) intrinsics at this resolution.
    Returns:
      (B, H, W, C) warped image.
    """
    return bilinear_sample(source, reprojection_coords(depth, T, K, inv_K))
