"""A portable artefact: the whole metric-depth function as ``jax.export`` StableHLO.

``export_predictor`` serialises, with the weights embedded as constants,

* ``metric=True``: ``(images (b, H, W, 3) float32 in [0, 1], K (b, 3, 3) in pixels of the
  input, h_R (b,) metres) -> (disp, D_rel, D_abs = f_t · D_rel, f_t, valid, ground_ratio)``:
  the network, disp → depth, DGC (``Predictor.dgc_method``: paper or robust) and the metric
  depth in one call; invalid frames have ``f_t = 1`` and ``valid = False``;
* ``metric=False``: ``images -> (disp, D_rel)``;
* ``learned_metric=True``: ``images -> (disp, D_rel, D_abs = s · D_rel)`` with the weights'
  learned metric scale s (``Predictor.metric_scale``, trained with ``--dgc_loss_target scale``);

for the ``platforms`` given (``"cpu"``, ``"cuda"``), with a symbolic batch dimension ``b``
unless ``batch`` fixes it. ``load_exported`` returns a callable that checks the platform and
the input shapes and says what is wrong in one line.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.image_size import check_size
from dnet_jax.inference.predictor import Predictor
from dnet_jax.camera import KITTI_CAMERA_HEIGHT

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


def export_predictor(
    predictor: Predictor,
    batch: Optional[int],
    height: int,
    width: int,
    *,
    metric: bool = False,
    learned_metric: bool = False,
    platforms: Sequence[str] = ("cpu",),
) -> bytes:
    """The StableHLO bytes of the function of the module docstring (``batch=None``: symbolic)."""
    check_size(height, width)
    if learned_metric and metric:
        raise ValueError("choose one metric depth: DGC's (metric) or the learned scale's")
    if learned_metric and predictor.metric_scale is None:
        raise ValueError("the weights have no learned metric scale (meta 'metric_scale')")
    bad = [p for p in platforms if p not in PLATFORMS]
    if bad or not platforms:
        raise ValueError(f"platforms must be among {PLATFORMS}, got {list(platforms)}")
    b = jax.export.symbolic_shape("b")[0] if batch is None else int(batch)
    variables = predictor.variables
    images = jax.ShapeDtypeStruct((b, height, width, 3), jnp.float32)
    if metric:

        def fn(images, K, cam_height):
            disp, depth, depth_metric, res = predictor._metric_impl(
                variables, images, K, cam_height
            )
            return disp, depth, depth_metric, res.scale, res.valid, res.ground_ratio

        args = (
            images,
            jax.ShapeDtypeStruct((b, 3, 3), jnp.float32),
            jax.ShapeDtypeStruct((b,), jnp.float32),
        )
    elif learned_metric:
        s = np.float32(predictor.metric_scale)

        def fn(images):
            disp, depth = predictor._relative_impl(variables, images)
            return disp, depth, depth * s

        args = (images,)
    else:

        def fn(images):
            return predictor._relative_impl(variables, images)

        args = (images,)
    exp = jax.export.export(jax.jit(fn), platforms=tuple(platforms))(*args)
    return bytes(exp.serialize())


class ExportedPredictor:
    """``load_exported``'s callable: the artefact's function behind platform and shape checks."""

    def __init__(self, blob: bytes):
        try:
            self.exported = jax.export.deserialize(bytearray(blob))
        except Exception as e:  # flatbuffer / version errors come in several types
            raise ValueError(f"not a dnet_jax export artefact ({type(e).__name__})") from None
        self.platforms = tuple(self.exported.platforms)
        self.metric = len(self.exported.in_avals) == 3
        self.learned_metric = not self.metric and len(self.exported.out_avals) == 3
        shape = self.exported.in_avals[0].shape
        self.batch = shape[0] if isinstance(shape[0], int) else None
        self.height, self.width = int(shape[1]), int(shape[2])

    def _check(self, images, K, cam_height):
        here = {"gpu": "cuda"}.get(jax.default_backend(), jax.default_backend())
        if here not in self.platforms:
            raise ValueError(
                f"the artefact was exported for {', '.join(self.platforms)}; this machine runs "
                f"{here} (export again with --platforms {here})"
            )
        images = np.asarray(images, np.float32)
        want = (self.height, self.width, 3)
        if images.ndim != 4 or images.shape[1:] != want:
            raise ValueError(
                f"images must be (batch, {self.height}, {self.width}, 3) float32, got {images.shape}"
            )
        if self.batch is not None and images.shape[0] != self.batch:
            raise ValueError(f"the artefact has batch {self.batch}, got {images.shape[0]} images")
        if not self.metric:
            if K is not None:
                raise ValueError(
                    "this artefact takes images only (relative, or the learned metric scale's)"
                )
            return (images,)
        if K is None:
            raise ValueError("this artefact gives metric depth: pass K and cam_height")
        b = images.shape[0]
        K = np.asarray(K, np.float32)
        K = np.broadcast_to(K[..., :3, :3], (b, 3, 3)) if K.ndim in (2, 3) else K
        h = np.broadcast_to(np.asarray(cam_height, np.float32), (b,))
        if K.shape != (b, 3, 3):
            raise ValueError(f"K must be (3, 3) or ({b}, 3, 3), got {np.shape(K)}")
        if not np.all(np.isfinite(h) & (h > 0)):
            raise ValueError(f"cam_height must be positive metres, got {cam_height}")
        return images, np.ascontiguousarray(K), np.ascontiguousarray(h)

    def __call__(self, images, K=None, cam_height=KITTI_CAMERA_HEIGHT):
        return self.exported.call(*self._check(images, K, cam_height))


def load_exported(blob: bytes) -> ExportedPredictor:
    """Deserialise ``export_predictor`` output into a checked callable: ``f(images)`` for a
    relative or learned-metric artefact, ``f(images, K, cam_height)`` for a DGC-metric one."""
    return ExportedPredictor(blob)
