"""The importable, jitted inference function: images -> disparity, relative depth, metric depth.

    predict = make_predictor("~/tmp/mdp/weights")          # or a weights dict / .pth folder
    out = predict(images, K=K, cam_height=1.65)            # uint8 or float, (H,W,3) or (B,H,W,3)
    out["disp"], out["depth"]                              # (B,H,W,1): σ disparity, D_rel
    out["depth_metric"], out["dgc"]                        # D_abs = f_t·D_rel, DGCResult
    out["depth_learned_metric"]                            # s·D_rel: a learned metric scale s

``D_rel = 1 / (1/max + (1/min − 1/max)·σ)``; ``f_t = h_R / h_M`` from DGC with ``K`` in pixels
of the input, used where ``dgc.valid``; s is the weights' ``metric_scale``. One compilation per
input shape. ``precision="bf16"`` runs the network in bf16 (BatchNorm statistics, the outputs and
DGC stay float32); ``conv_backend="onednn"`` puts its convolutions on oneDNN (CPU), each call
on all the process's cores. :mod:`dnet_jax.inference.exported` serialises it with ``jax.export``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax import dgc
from dnet_jax.models import PRECISIONS, DepthNet, cast_params, relative_depth
from dnet_jax.cli import check_value
from dnet_jax.inference.config import PredictConfig
from dnet_jax.ops.conv import ConvBackend, parse_backend
from dnet_jax.weights.checked import load_weights_checked
from dnet_jax.camera import KITTI_CAMERA_HEIGHT
from dnet_jax.image_size import check_size


def to_float_images(images) -> np.ndarray:
    """uint8 [0, 255] or float [0, 1], (H,W,3) or (B,H,W,3) -> float32 (B,H,W,3)."""
    x = np.asarray(images)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images must be (H, W, 3) or (B, H, W, 3) RGB, got shape {x.shape}")
    if x.dtype == np.uint8:
        return x.astype(np.float32) / 255.0
    if not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {x.dtype}")
    x = x.astype(np.float32)
    if not np.isfinite(x).all():  # would come out as a silent NaN depth map
        raise ValueError(f"images hold {int(np.sum(~np.isfinite(x)))} NaN or inf values")
    lo, hi = float(x.min()), float(x.max())
    if lo < -1e-3 or hi > 1 + 1e-3:
        raise ValueError(
            f"float images must be in [0, 1], got values in [{lo:g}, {hi:g}]"
            + (" (uint8-range data: pass it as uint8, or divide by 255)" if hi > 2 else "")
        )
    return x


class Predictor:
    """Callable holding the depth-net variables and the jitted inference functions."""

    def __init__(
        self,
        depth_variables: dict,
        num_layers: int = 18,
        dcp: bool = True,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        s_max_deg: float = 5.0,
        dgc_method: str = "paper",
        min_ground_ratio: float = dgc.DEFAULT_MIN_GROUND_RATIO,
        metric_scale: float | None = None,
        precision: str = "f32",
        conv_backend: str | ConvBackend = "xla",
    ):
        for name, value in (
            ("min_depth", min_depth),
            ("max_depth", max_depth),
            ("s_max_deg", s_max_deg),
            ("dgc_min_ground_ratio", min_ground_ratio),
        ):
            key = "min_ground_ratio" if name == "dgc_min_ground_ratio" else name
            check_value(PredictConfig, name, value, label=key)  # predict's declared ranges
        if not min_depth < max_depth:
            raise ValueError(f"min_depth {min_depth} must be < max_depth {max_depth}")
        if dgc_method not in dgc.METHODS:
            raise ValueError(f"dgc_method must be one of {dgc.METHODS}, got {dgc_method!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {tuple(PRECISIONS)}, got {precision!r}")
        self.dtype, self.conv = PRECISIONS[precision], parse_backend(conv_backend)
        self.variables = cast_params(
            jax.tree_util.tree_map(jnp.asarray, depth_variables), self.dtype
        )  # bf16 weights once, not in every call
        self.net = DepthNet(num_layers, dcp, self.conv)
        self.min_depth, self.max_depth, self.s_max_deg = min_depth, max_depth, s_max_deg
        self.dgc_method, self.min_ground_ratio = dgc_method, min_ground_ratio
        if metric_scale is not None and not (np.isfinite(metric_scale) and metric_scale > 0):
            raise ValueError(f"metric_scale must be a positive number, got {metric_scale}")
        self.metric_scale = metric_scale  # learned in training (--dgc_loss_target scale) or None
        self._relative = jax.jit(self._relative_impl)
        self._metric = jax.jit(self._metric_impl)

    def _relative_impl(self, variables, images):
        return relative_depth(
            self.net, variables, images, self.dtype, self.min_depth, self.max_depth
        )

    def _metric_impl(self, variables, images, K, cam_height):
        disp, depth = self._relative_impl(variables, images)
        res = dgc.dgc_scale(
            depth,
            K,
            cam_height,
            s_max_deg=self.s_max_deg,
            min_ground_ratio=self.min_ground_ratio,
            return_normals=True,
            method=self.dgc_method,
        )
        metric = dgc.apply_scale(depth, res.scale)
        return disp, depth, metric, res

    def __call__(self, images, K=None, cam_height: float = KITTI_CAMERA_HEIGHT) -> dict[str, Any]:
        x = to_float_images(images)
        check_size(x.shape[1], x.shape[2])
        if K is None:
            disp, depth = self._relative(self.variables, x)
            return self._with_learned({"disp": disp, "depth": depth})
        K = np.asarray(K, np.float32)
        if K.shape[-2:] not in ((3, 3), (4, 4)):
            raise ValueError(
                f"K must be 3x3 or 4x4 (pixels of the {x.shape[1]}x{x.shape[2]} input), "
                f"got shape {K.shape}"
            )
        if not np.isfinite(cam_height) or cam_height <= 0:
            raise ValueError(f"cam_height must be a positive number of metres, got {cam_height}")
        disp, depth, metric, res = self._metric(self.variables, x, K, jnp.float32(cam_height))
        return self._with_learned(
            {"disp": disp, "depth": depth, "depth_metric": metric, "dgc": res}
        )

    def _with_learned(self, out: dict) -> dict:
        """``depth_learned_metric`` = s · depth for a model with a learned metric scale s."""
        if self.metric_scale is not None:
            out["depth_learned_metric"] = out["depth"] * np.float32(self.metric_scale)
        return out


def make_predictor(weights, **kw) -> Predictor:
    """``Predictor`` from a weights dict (``weights.load_weights`` layout), a bare DepthNet
    variables dict, or a path (DNet checkpoint directory or folder of reference .pth files)."""
    if isinstance(weights, (str, Path)):
        weights = load_weights_checked(weights, flag="weights")
    if "depth" in weights:
        meta = weights.get("meta", {})
        kw.setdefault("num_layers", meta.get("num_layers", 18))
        kw.setdefault("dcp", meta.get("dcp", True))
        kw.setdefault("metric_scale", meta.get("metric_scale"))
        weights = weights["depth"]
    return Predictor(weights, **kw)
