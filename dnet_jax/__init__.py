"""dnet_jax: DNet (IROS 2020) in JAX/Flax.

Public API (imported lazily, so ``dnet_jax.data`` stays free of JAX):

* ``make_predictor(weights) -> Predictor``: jitted images -> disparity, relative depth and, given
  K and the camera height, DGC metric depth (:mod:`dnet_jax.inference.predictor`);
* ``export_predictor`` / ``load_exported``: the same function, DGC and metric depth included,
  as serialised StableHLO (:mod:`dnet_jax.inference.exported`);
* ``dgc_scale``, ``dgc_scale_loss``, ``DGCResult``: DGC scale recovery (:mod:`dnet_jax.dgc`);
* ``load_weights`` / ``save_weights``: DNet checkpoints or reference ``.pth`` folders.
"""

from __future__ import annotations

from dnet_jax.lazy import lazy_exports

__version__ = "0.1.0"

__all__, __getattr__ = lazy_exports(
    __name__,
    {
        "inference.predictor": ("make_predictor", "Predictor"),
        "inference.exported": ("export_predictor", "load_exported"),
        "dgc": ("dgc_scale", "dgc_scale_loss", "DGCResult"),
        "weights.store": ("load_weights", "save_weights"),
    },
)
