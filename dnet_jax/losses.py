"""Self-supervised training objective (paper §Method A, eqs. PE, L_p, L_s and the overall loss).

Pure ``jax.numpy``, NHWC, float32. Every function here jits; :func:`total_loss` takes its
configuration as a hashable, frozen :class:`LossConfig` (pass it as a static argument or close over it).

Per-pixel terms follow Monodepth2's ``compute_reprojection_loss`` / ``get_smooth_loss`` semantics:
channel means, 3×3 mean-pooled SSIM over reflection-padded inputs, and identity-reprojection
auto-masking with 1e-5 noise drawn from an explicit ``jax.random`` key. See docs/training.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from dnet_jax.geometry import as_4x4, disp_to_depth, inverse_warp, scale_intrinsics
from dnet_jax.ops.box_filter import box3_reflect

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
AUTOMASK_NOISE = 1e-5  # std of the noise added to identity errors to break ties (Monodepth2)
_MEAN_DISP_EPS = 1e-7  # d* = d / (mean(d) + eps)


# ----------------------------------------------------------------------------------------------
# Per-pixel terms
# ----------------------------------------------------------------------------------------------
def local_means(y):
    """``[μy, E[y²]]``: the 3×3 reflection-padded means of a target image and of its square,
    (B, H, W, C) -> (B, H, W, 2C). One target's statistics serve every image compared with it."""
    return box3_reflect(jnp.concatenate([y, y * y], axis=-1))


def ssim(x, y, y_means=None):
    """SSIM dissimilarity ``clamp((1 − SSIM(x, y)) / 2, 0, 1)`` per pixel and channel.

    ``μ`` and ``σ`` are 3×3 means (stride 1) of the reflection-padded images:
    ``SSIM = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))``,
    with ``C1 = 0.01²``, ``C2 = 0.03²``, ``σx² = E[x²] − μx²`` and ``σxy = E[xy] − μx μy``.

    The means of x (``μx``, ``E[x²]``, ``E[xy]``) and of y (:func:`local_means`) are pooled in two
    passes, so a backward pass with respect to x alone never runs through y's.

    Args:
      x, y: (B, H, W, C) images, H and W ≥ 2.
      y_means: optional ``local_means(y)``, computed once for a target shared by several x.
    Returns:
      (B, H, W, C) loss in [0, 1].
    """
    c = x.shape[-1]
    mu_y, e_yy = jnp.split(local_means(y) if y_means is None else y_means, 2, axis=-1)
    stats = box3_reflect(jnp.concatenate([x, x * x, x * y], axis=-1))
    mu_x, e_xx, e_xy = (stats[..., i * c : (i + 1) * c] for i in range(3))
    sigma_x = e_xx - mu_x * mu_x
    sigma_y = e_yy - mu_y * mu_y
    sigma_xy = e_xy - mu_x * mu_y
    num = (2.0 * mu_x * mu_y + SSIM_C1) * (2.0 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return jnp.clip((1.0 - num / den) / 2.0, 0.0, 1.0)


def photometric_error(pred, target, no_ssim: bool = False, alpha: float = 0.85, target_means=None):
    """Photometric error ``PE = α·mean_c (1 − SSIM)/2 + (1 − α)·mean_c |pred − target|`` (eq. PE).

    With ``no_ssim`` the error is ``mean_c |pred − target|`` alone.

    Args:
      pred, target: (B, H, W, C).
      target_means: optional ``local_means(target)`` (see :func:`ssim`).
    Returns:
      (B, H, W, 1).
    """
    l1 = jnp.mean(jnp.abs(pred - target), axis=-1, keepdims=True)
    if no_ssim:
        return l1
    dissimilarity = ssim(pred, target, target_means)
    return alpha * jnp.mean(dissimilarity, axis=-1, keepdims=True) + (1.0 - alpha) * l1


def min_reprojection(
    reprojection_errors, identity_errors, key=None, avg_reprojection: bool = False, identity_on=None
):
    """Per-pixel minimum reprojection with identity auto-masking (eq. L_p).

    ``L_p = min(PE(I_{t'}, I_t) + ε, PE(I_{t'→t}, I_t))`` over every source ``t'``, with
    ``ε ~ N(0, 1e-5²)`` drawn from ``key``; ``avg_reprojection`` first averages each group.
    ``identity_on`` (traced bool) False sets the identity candidates to +inf. docs/training.md.

    Args:
      reprojection_errors: (B, H, W, n) PE of each warped source.
      identity_errors: (B, H, W, m) PE of each unwarped source, or None (no auto-masking, no key).
      key: ``jax.random`` key for the tie-breaking noise; required with identity errors.
    Returns:
      ``(min_error (B, H, W, 1), automask (B, H, W, 1) float32, index (B, H, W) int32)``:
      automask 1 where a reprojection wins, 0 where an identity wins (all ones without
      auto-masking); ``index`` into ``[identity…, reprojection…]``.
    """
    reproj = reprojection_errors
    if avg_reprojection:
        reproj = jnp.mean(reproj, axis=-1, keepdims=True)
    if identity_errors is None:
        combined = reproj
        n_identity = 0
    else:
        if key is None:
            raise ValueError(
                "min_reprojection: auto-masking (identity_errors given) needs a jax.random key"
            )
        ident = identity_errors
        if avg_reprojection:
            ident = jnp.mean(ident, axis=-1, keepdims=True)
        ident = ident + jax.random.normal(key, ident.shape, ident.dtype) * AUTOMASK_NOISE
        if identity_on is not None:
            ident = jnp.where(identity_on, ident, jnp.inf)
        combined = jnp.concatenate([ident, reproj], axis=-1)
        n_identity = ident.shape[-1]
    index = jnp.argmin(combined, axis=-1).astype(jnp.int32)
    # The candidate at the argmin rather than jnp.min: the same value, and the gradient goes to
    # that one candidate, the first of any tie, as torch.min(dim)'s backward does. jnp.min's VJP
    # divides by the number of candidates equal to the minimum, and XLA recomputes the candidates
    # for that comparison in another fused kernel: where the two kernels round differently (seen
    # with XLA:CPU at --xla_backend_optimization_level=0) none is equal and the gradient is 0/0.
    min_error = jnp.take_along_axis(combined, index[..., None], axis=-1)
    automask = (index >= n_identity).astype(jnp.float32)[..., None]
    return min_error, automask, index


def smoothness(disp, image):
    """Edge-aware smoothness on mean-normalised disparity (eq. L_s).

    ``d* = d / (mean_{H,W} d + 1e-7)`` per image and
    ``L_s = mean |∂x d*| e^{−mean_c |∂x I|} + mean |∂y d*| e^{−mean_c |∂y I|}``
    (each term averaged over its own (W−1) or (H−1) differences, then the two are added).

    Args:
      disp: (B, H, W, 1) disparity; image: (B, H, W, 3) the target colour at the same size.
    Returns:
      scalar.
    """
    d = disp / (jnp.mean(disp, axis=(1, 2), keepdims=True) + _MEAN_DISP_EPS)
    dx = jnp.abs(d[:, :, :-1] - d[:, :, 1:])
    dy = jnp.abs(d[:, :-1] - d[:, 1:])
    ix = jnp.mean(jnp.abs(image[:, :, :-1] - image[:, :, 1:]), axis=-1, keepdims=True)
    iy = jnp.mean(jnp.abs(image[:, :-1] - image[:, 1:]), axis=-1, keepdims=True)
    return jnp.mean(dx * jnp.exp(-ix)) + jnp.mean(dy * jnp.exp(-iy))


def upsample_bilinear(x, height: int, width: int):
    """Resize (B, h, w, C) to (B, height, width, C) like ``F.interpolate(mode="bilinear",
    align_corners=False)``: half-pixel centres, border samples clamped, no anti-aliasing."""
    if x.shape[1:3] == (height, width):
        return x
    return jax.image.resize(
        x, (x.shape[0], height, width, x.shape[3]), method="bilinear", antialias=False
    )


# ----------------------------------------------------------------------------------------------
# Multi-scale total
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Static configuration of :func:`total_loss` (hashable: usable as a jit static argument).

    Field names keep the Monodepth2 / DNet flag names. ``full_res_multiscale=True`` selects
    Monodepth2's form; the default is DNet's (see :func:`total_loss`).

    ``scale_translation_by_inv_depth`` (set for ``--pose_model_type posecnn``): at every scale the
    translation of each temporal source's pose is multiplied by that scale's per-sample mean
    inverse depth before warping (:func:`scale_pose_translations`); a stereo source ``'s'`` keeps
    its fixed pose (the reference's posecnn branch has no pose parameters for ``'s'`` and fails
    there).
    """

    frame_ids: tuple = (0, -1, 1)
    scales: tuple[int, ...] = (0, 1, 2, 3)
    min_depth: float = 0.1
    max_depth: float = 100.0
    disparity_smoothness: float = 1e-3
    alpha: float = 0.85
    no_ssim: bool = False
    avg_reprojection: bool = False
    disable_automasking: bool = False
    full_res_multiscale: bool = False
    return_warped: bool = False
    scale_translation_by_inv_depth: bool = False

    def __post_init__(self):
        object.__setattr__(self, "frame_ids", tuple(self.frame_ids))
        object.__setattr__(self, "scales", tuple(int(s) for s in self.scales))
        if len(self.frame_ids) < 2 or self.frame_ids[0] != 0:
            raise ValueError(
                f"LossConfig.frame_ids must start with the target 0 and name at least one "
                f"source, got {self.frame_ids}"
            )
        if (
            not self.scales
            or any(s < 0 for s in self.scales)
            or len(set(self.scales)) != len(self.scales)
        ):
            raise ValueError(
                f"LossConfig.scales must be distinct non-negative ints, got {self.scales}"
            )
        if self.full_res_multiscale and 0 not in self.scales:
            raise ValueError(
                f"LossConfig.full_res_multiscale needs scale 0 in scales, got {self.scales}"
            )
        if not 0.0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"LossConfig needs 0 < min_depth < max_depth, got min_depth={self.min_depth}, "
                f"max_depth={self.max_depth}"
            )


def _per_scale(name: str, value, scales: tuple[int, ...]) -> list:
    """A per-scale input given as a mapping {scale: array} or a sequence aligned with ``scales``."""
    if isinstance(value, Mapping):
        missing = [s for s in scales if s not in value]
        if missing:
            raise ValueError(
                f"total_loss: {name} has no entry for scale(s) {missing}; keys {sorted(value)}"
            )
        return [value[s] for s in scales]
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != len(scales):
            raise ValueError(f"total_loss: {name} has {len(value)} entries but scales={scales}")
        return list(value)
    raise ValueError(
        f"total_loss: {name} must be a sequence aligned with scales={scales} or a "
        f"{{scale: array}} mapping, got {type(value).__name__}"
    )


def _check_shapes(disps, colors, poses, cfg: LossConfig):
    n_frames = len(cfg.frame_ids)
    b = disps[0].shape[0]
    for s, d, c in zip(cfg.scales, disps, colors):
        if d.ndim != 4 or d.shape[-1] != 1:
            raise ValueError(
                f"total_loss: disparity at scale {s} must be (B, H_s, W_s, 1), got {d.shape}"
            )
        expect = (b, n_frames) + d.shape[1:3] + (3,)
        if c.shape != expect:
            raise ValueError(
                f"total_loss: colors at scale {s} must be (B, F={n_frames}, H_s, W_s, 3) = "
                f"{expect} for frame_ids {cfg.frame_ids}, got {c.shape}"
            )
    full = [(d.shape[1] * 2**s, d.shape[2] * 2**s) for s, d in zip(cfg.scales, disps)]
    if len(set(full)) != 1:
        raise ValueError(
            f"total_loss: disparity sizes {[d.shape[1:3] for d in disps]} are not H/2^s, W/2^s "
            f"of one full resolution for scales {cfg.scales}"
        )
    if poses.shape != (b, n_frames - 1, 4, 4):
        raise ValueError(
            f"total_loss: poses must be (B, F-1={n_frames - 1}, 4, 4) target->source, one per "
            f"source in frame_ids {cfg.frame_ids[1:]}, got {poses.shape}"
        )
    return full[0]


def scale_pose_translations(poses, depth, scaled: Sequence[bool]):
    """PoseCNN's depth-scaled poses: each flagged source's translation times the mean inverse depth.

        m_b = mean_{H,W} 1 / D[b]            T'[b, j, :3, 3] = m_b · T[b, j, :3, 3]

    Equal to rebuilding the pose from ``m_b · t`` (the translation is linear in t, inverted or
    not). m_b is not stopped. Reference shapes and broadcasting: docs/training.md.

    Args:
      poses: (B, F−1, 4, 4) unscaled target->source poses, one per source.
      depth: (B, H, W, 1) depth of the scale being warped.
      scaled: F−1 static bools: which sources are scaled (False: left exactly as given).
    Returns:
      (B, F−1, 4, 4).
    """
    scaled = tuple(bool(x) for x in scaled)
    if not any(scaled):
        return poses
    mean_inv_depth = jnp.mean(1.0 / depth, axis=(1, 2, 3))  # (B,)
    factor = jnp.where(jnp.asarray(scaled)[None, :], mean_inv_depth[:, None], 1.0)  # (B, F−1)
    return poses.at[..., :3, 3].multiply(factor[..., None])


def _photometric_at(disp, colors, poses, K, key, cfg: LossConfig, automask_on=None, static=None):
    """Warp every source with ``disp`` and take the auto-masked minimum PE; all at one resolution.

    ``L_p = mean_{b,u} e`` or, with ``static`` weights m (B, H, W, 1), ``Σ m e / max(Σ m, 1)``.
    Returns ``(L_p scalar, automask (B,H,W,1), warped (B,F-1,H,W,3))``.
    """
    _, depth = disp_to_depth(disp, cfg.min_depth, cfg.max_depth)
    if cfg.scale_translation_by_inv_depth:  # posecnn: t · mean(1/D) of this scale's depth
        poses = scale_pose_translations(poses, depth, [f != "s" for f in cfg.frame_ids[1:]])
    target, sources = colors[:, 0], colors[:, 1:]
    inv_K = jnp.linalg.inv(K)
    # One traced warp / PE, mapped over the source axis (keeps compile time flat in F).
    warped = jax.vmap(inverse_warp, in_axes=(1, None, 1, None, None), out_axes=1)(
        sources, depth, poses, K, inv_K
    )
    # the target's local means are pooled once and shared by every warped and unwarped source
    means = None if cfg.no_ssim else local_means(target)
    pe = jax.vmap(
        lambda a: photometric_error(a, target, cfg.no_ssim, cfg.alpha, means),
        in_axes=1,
        out_axes=-1,
    )
    reproj = pe(warped)[..., 0, :]
    # the unwarped sources' errors hold no parameter: no backward pass runs through them
    identity = None if cfg.disable_automasking else jax.lax.stop_gradient(pe(sources)[..., 0, :])
    min_error, automask, _ = min_reprojection(
        reproj, identity, key, cfg.avg_reprojection, automask_on
    )
    if static is None:
        return jnp.mean(min_error), automask, warped
    static = jnp.asarray(static, min_error.dtype)
    return jnp.sum(static * min_error) / jnp.maximum(jnp.sum(static), 1.0), automask, warped


def total_loss(
    disps,
    colors,
    poses,
    K,
    key=None,
    config: LossConfig | None = None,
    automask_on=None,
    static=None,
    **overrides: Any,
):
    """Multi-scale self-supervised loss; jit with ``config`` static. Derivation: docs/training.md.

    DNet (default): ``L = (1/N) Σ_s (v_s L_{p,s} + λ w_s L_{s,s})``, ``v_s = w_s = 1/2^s``,
    L_{p,s} at (H/2^s, W/2^s). Monodepth2 (``full_res_multiscale``):
    ``L = (1/N) Σ_s (L_{p,s} + λ L_{s,s} / 2^s)``, L_{p,s} on disparity upsampled to (H, W).
    N = len(scales), λ = ``disparity_smoothness``, L_{s,s} = :func:`smoothness` at scale s.
    Inconsistent shapes raise ValueError at trace time, naming the argument.

    Args:
      disps, colors: per scale (sequence aligned with ``config.scales``, or ``{s: array}``):
        (B, H/2^s, W/2^s, 1) sigmoid disparities; (B, F, H/2^s, W/2^s, 3) in ``frame_ids`` order.
      poses: (B, F−1, 4, 4) target->source, one per source in ``frame_ids[1:]`` order.
      K: per scale (B, 3|4, 3|4) in pixels of that scale, or one full-resolution array.
      key: ``jax.random`` key for the auto-mask noise; None only with ``disable_automasking``.
      config, overrides: a :class:`LossConfig`, and keyword replacements of its fields.
      automask_on: optional traced bool; False turns the identity candidates off.
      static: optional per scale (like ``disps``) (B, H/2^s, W/2^s, 1) weights in [0, 1] of the
        target's static pixels (``data.dynamic_masks``): L_{p,s} is their weighted mean
        ``Σ m e / max(Σ m, 1)``; with ``full_res_multiscale`` scale 0's serves every scale.
    Returns:
      ``(loss, aux)``: float32 scalar; aux ``photometric``, ``smoothness``, ``per_scale`` (N,),
      ``automask`` (B, H, W, 1) at scale 0, and ``warped`` (B, F−1, H, W, 3) with ``return_warped``.
    """
    cfg = config if config is not None else LossConfig()
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    if key is None and not cfg.disable_automasking:
        raise ValueError(
            "total_loss: auto-masking needs a jax.random key (or set disable_automasking=True)"
        )
    disps = [jnp.asarray(d) for d in _per_scale("disps", disps, cfg.scales)]
    colors = [jnp.asarray(c) for c in _per_scale("colors", colors, cfg.scales)]
    poses = jnp.asarray(poses)
    full_hw = _check_shapes(disps, colors, poses, cfg)
    if isinstance(K, (Mapping, list, tuple)):
        Ks = [as_4x4(k) for k in _per_scale("K", K, cfg.scales)]
    else:
        K0 = as_4x4(K)
        Ks = [scale_intrinsics(K0, 1.0 / 2**s, 1.0 / 2**s) for s in cfg.scales]
    if static is not None:
        static = [jnp.asarray(m) for m in _per_scale("static", static, cfg.scales)]
        for s, m, d in zip(cfg.scales, static, disps):
            if m.shape != d.shape:
                raise ValueError(
                    f"total_loss: static at scale {s} must be {d.shape} like the disparity, "
                    f"got {m.shape}"
                )
    keys = jax.random.split(key, len(cfg.scales)) if key is not None else [None] * len(cfg.scales)
    i0 = cfg.scales.index(0) if 0 in cfg.scales else None

    lam = cfg.disparity_smoothness
    photo, smooth, per_scale = [], [], []
    automask = warped = None
    for i, s in enumerate(cfg.scales):
        w_s = 1.0 / 2**s
        if cfg.full_res_multiscale:
            disp_full = upsample_bilinear(disps[i], *full_hw)
            m = None if static is None else static[i0]
            lp, mask, warp = _photometric_at(
                disp_full, colors[i0], poses, Ks[i0], keys[i], cfg, automask_on, m
            )
            v_s = 1.0
        else:
            m = None if static is None else static[i]
            lp, mask, warp = _photometric_at(
                disps[i], colors[i], poses, Ks[i], keys[i], cfg, automask_on, m
            )
            v_s = w_s
        ls = smoothness(disps[i], colors[i][:, 0])
        if s == 0:
            automask, warped = mask, warp
        photo.append(lp)
        smooth.append(ls)
        per_scale.append(v_s * lp + lam * w_s * ls)
    per_scale = jnp.stack(per_scale)
    loss = jnp.sum(per_scale) / len(cfg.scales)
    aux = {
        "photometric": jnp.stack(photo),
        "smoothness": jnp.stack(smooth),
        "per_scale": per_scale,
        "automask": automask,
    }
    if cfg.return_warped:
        aux["warped"] = warped
    return loss, aux
