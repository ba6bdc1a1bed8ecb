"""When a DGC frame is valid: the reason bits and the input checks of ``dgc_scale`` and the loss.

Static checks (shapes, a concrete camera height, the method) raise ValueError outside jit; the
per-frame checks under jit (bad depth, bad K, bad traced camera height) set bits of ``reason``
and never raise. docs/dgc.md lists what each reason means for the outputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_MIN_GROUND_RATIO = 0.0103  # the paper: DGC is reliable above 1.03 % ground points
INVALID_SCALE = 1.0  # the scale reported for an invalid frame (never NaN)
METHODS = ("paper", "robust")

# Bits of DGCResult.reason (0 means valid).
REASON_FEW_GROUND = 1  # ground ratio under min_ground_ratio (including no ground at all)
REASON_BAD_DEPTH = 2  # some depth is NaN, ±inf or <= 0
REASON_BAD_CAM_HEIGHT = 4  # h_R is not finite or <= 0 (only reachable under jit: see dgc_scale)
REASON_BAD_K = 8  # K is singular or not finite
REASON_IMPLAUSIBLE_PLANE = 16  # robust method: normal beyond max_tilt_deg, or points under it
REASONS = {
    REASON_FEW_GROUND: "ground-point ratio under min_ground_ratio (or no ground points)",
    REASON_BAD_DEPTH: "depth has NaN, inf or non-positive values",
    REASON_BAD_CAM_HEIGHT: "camera height is not finite or not positive",
    REASON_BAD_K: "intrinsics K are singular or not finite",
    REASON_IMPLAUSIBLE_PLANE: "fitted ground plane tilted beyond max_tilt_deg, or not the "
    "lowest surface (many points under it)",
}


def describe_reason(code: int) -> list[str]:
    """The messages of the bits set in one ``DGCResult.reason`` value."""
    return [msg for bit, msg in REASONS.items() if int(code) & bit]


def check_method(method: str, fn: str) -> None:
    """ValueError naming ``fn`` unless ``method`` is one of ``METHODS``."""
    if method not in METHODS:
        raise ValueError(f"{fn}: method must be one of {METHODS}, got {method!r}")


def canonical_inputs(depth, K, cam_height, fn):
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


def squeeze_depth(depth):
    """Depth (B, H, W) or (B, H, W, 1) -> float32 (B, H, W)."""
    depth = jnp.asarray(depth, jnp.float32)
    return depth[..., 0] if depth.ndim == 4 else depth


def check_frames(depth, K3, h_real):
    """Per-frame validity (B,) reason bits, plus inv_K (identity where K is bad) and h_R
    (1 where it is bad), so that nothing downstream turns NaN.

    depth (B, H, W), K3 (B, 3, 3), h_real (B,) -> ``(inv_K (B, 3, 3), h_R (B,), reason (B,))``.
    """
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
