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

import importlib

__version__ = "0.1.0"

_LAZY = {
    "make_predictor": "inference.predictor",
    "Predictor": "inference.predictor",
    "export_predictor": "inference.exported",
    "load_exported": "inference.exported",
    "dgc_scale": "dgc",
    "dgc_scale_loss": "dgc",
    "DGCResult": "dgc",
    "load_weights": "weights.store",
    "save_weights": "weights.store",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'dnet_jax' has no attribute {name!r}")
