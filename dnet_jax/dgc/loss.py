"""DGC as a training loss: a differentiable camera height pinning the depth to metric scale.

Soft ground weight ``w = σ((|N_y| − cos S_max)/τ) · σ((Y/‖P‖)/τ_y)``, trimmed weighted mean
``h_est`` of ``h = |N·P|`` (or the robust plane's mean inlier height), and per frame
``|log(h_est / h_R)|`` or ``(h_est − h_R)² / h_R²`` averaged over the valid frames. The
gradients and what is stopped are in docs/dgc.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from dnet_jax.dgc.ground_plane import (
    DEFAULT_MAX_TILT_DEG,
    check_max_tilt,
    fit_ground_plane,
    implausible,
)
from dnet_jax.dgc.normals import backproject_planes, normals_planes, safe_rsqrt, usable_points
from dnet_jax.dgc.scale import cos_threshold
from dnet_jax.dgc.selection import weighted_quantile
from dnet_jax.dgc.validity import (
    DEFAULT_MIN_GROUND_RATIO,
    canonical_inputs,
    check_frames,
    check_method,
    squeeze_depth,
)
from dnet_jax.camera import KITTI_CAMERA_HEIGHT

KINDS = ("log_l1", "rel_l2")


class DGCLossAux(NamedTuple):
    """Per-frame diagnostics of ``dgc_scale_loss``: all (B,)."""

    cam_height_est: jax.Array  # soft trimmed-mean camera height (depth units)
    ground_ratio: jax.Array  # mean soft ground weight
    valid: jax.Array  # frames that entered the loss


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
    depth = squeeze_depth(depth)
    inv_K, h_real, reason = check_frames(depth, K3, h_real)
    depth = _loss_depth(depth, scale_only)
    X, Y, Z = backproject_planes(depth, inv_K)
    Nx, Ny, Nz = normals_planes(X, Y, Z)
    if not normal_grad:
        Nx, Ny, Nz = (lax.stop_gradient(c) for c in (Nx, Ny, Nz))
    sin_below = Y * safe_rsqrt(X * X + Y * Y + Z * Z, 1e-12)  # sine of the ray's depression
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
    depth = squeeze_depth(depth)
    inv_K, h_real, reason = check_frames(depth, K3, h_real)
    depth = _loss_depth(depth, scale_only)
    X, Y, Z, ok = usable_points(depth, inv_K)
    fit = fit_ground_plane(*(lax.stop_gradient(c) for c in (X, Y, Z)), ok, max_tilt_deg)
    inl = fit.inliers.astype(depth.dtype)
    n = fit.normal[:, :, None, None]
    heights = n[:, 0] * X + n[:, 1] * Y + n[:, 2] * Z
    cnt = jnp.sum(inl, axis=(1, 2))
    h_est = jnp.sum(inl * heights, axis=(1, 2)) / jnp.maximum(cnt, 1.0)
    ratio = jnp.mean(inl, axis=(1, 2))
    valid = lax.stop_gradient(
        (reason == 0) & (ratio >= min_ratio) & (h_est > 0) & ~implausible(fit, ratio, max_tilt_deg)
    )
    return _height_loss(h_est, h_real, ratio, valid, kind)


def dgc_scale_loss(
    depth,
    K,
    h_real=KITTI_CAMERA_HEIGHT,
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
    """Differentiable DGC loss: ``mean_valid |log(h_est / h_R)|`` (``kind="log_l1"``) or
    ``(h_est − h_R)² / h_R²`` (``"rel_l2"``); inputs and shapes as in ``dgc_scale``.

    ``method="paper"``: h_est is the ``w``-weighted mean of ``h = |N·P|`` between the weighted
    ``trim`` quantiles (``temperature`` τ, ``y_temperature`` τ_y; gradient through P, and N
    only with ``normal_grad``, w only with ``weight_grad``). ``"robust"``: the mean ``N_g · P``
    over the inliers of the plane fitted without gradient. ``scale_only``: the gradient passes
    through each frame's global scale alone. A frame with soft ground ratio under
    ``min_ground_ratio``, bad depth or bad K contributes 0 (``aux.valid`` False).

    Returns ``(loss scalar, DGCLossAux)``. The full derivation is in docs/dgc.md.
    """
    depth, K3, h_r = canonical_inputs(depth, K, h_real, "dgc_scale_loss")
    if kind not in KINDS:
        raise ValueError(f"dgc_scale_loss: kind must be 'log_l1' or 'rel_l2', got {kind!r}")
    check_method(method, "dgc_scale_loss")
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
        cos_threshold(s_max_deg),
        temperature,
        y_temperature,
        min_ground_ratio,
        trim,
        weight_grad,
        normal_grad,
        kind,
        scale_only,
    )
