"""Dense geometrical constraint (DGC): metric scale from a relative depth map (paper §III-B).

``normals`` (P = D · K⁻¹ p, N from 8 neighbours), ``scale`` (ground points within S_max, camera
heights ``|N·P|``, their median, ``f_t = h_R / h_M``, ``dgc_scale``), ``selection`` (the exact
median by radix selection), ``ground_plane`` (the robust plane, ``method="robust"``), ``loss``
(``dgc_scale_loss`` for training), ``validity`` (reason bits, input checks), ``scale_filter``
(f_t over a video). The maths in full: docs/dgc.md.
"""

from dnet_jax.dgc.ground_plane import DEFAULT_MAX_TILT_DEG, PlaneFit, fit_ground_plane
from dnet_jax.dgc.loss import DGCLossAux, dgc_scale_loss
from dnet_jax.dgc.normals import NORMAL_EPS, backproject_planes, surface_normals
from dnet_jax.dgc.scale import (
    DGCResult,
    apply_scale,
    camera_heights,
    dgc_scale,
    ground_mask,
    scale_factor,
)
from dnet_jax.dgc.selection import masked_lower_median, weighted_quantile
from dnet_jax.dgc.validity import (
    DEFAULT_MIN_GROUND_RATIO,
    INVALID_SCALE,
    METHODS,
    REASON_BAD_CAM_HEIGHT,
    REASON_BAD_DEPTH,
    REASON_BAD_K,
    REASON_FEW_GROUND,
    REASON_IMPLAUSIBLE_PLANE,
    REASONS,
    describe_reason,
)


__all__ = [
    "DEFAULT_MAX_TILT_DEG",
    "DEFAULT_MIN_GROUND_RATIO",
    "DGCLossAux",
    "DGCResult",
    "INVALID_SCALE",
    "METHODS",
    "NORMAL_EPS",
    "PlaneFit",
    "REASONS",
    "REASON_BAD_CAM_HEIGHT",
    "REASON_BAD_DEPTH",
    "REASON_BAD_K",
    "REASON_FEW_GROUND",
    "REASON_IMPLAUSIBLE_PLANE",
    "apply_scale",
    "backproject_planes",
    "camera_heights",
    "describe_reason",
    "dgc_scale",
    "dgc_scale_loss",
    "fit_ground_plane",
    "ground_mask",
    "masked_lower_median",
    "scale_factor",
    "surface_normals",
    "weighted_quantile",
]
