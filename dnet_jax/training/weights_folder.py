"""The trained networks as a weights folder (``weights.store.save_weights``): what ``evaluate``,
``predict`` and ``convert`` load; the learned metric scale s goes in its meta as ``metric_scale``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import numpy as np

from dnet_jax.config import Config
from dnet_jax.weights.store import save_weights


def write_weights_folder(cfg: Config, state, dest: Path) -> None:
    """Write the current networks as a ``weights.save_weights`` checkpoint at ``dest`` (what
    predict / evaluate / convert users load), replacing the previous export atomically."""
    params = jax.device_get(state.params)
    stats = jax.device_get(state.batch_stats)
    depth = {"params": params["depth"], "batch_stats": stats["depth"]}
    pose = None
    if params["pose"]:
        pose = {"params": params["pose"]}
        if stats["pose"]:
            pose["batch_stats"] = stats["pose"]
    n = cfg.num_pose_frames
    meta = {
        "num_layers": cfg.num_layers,
        "dcp": cfg.dcp,
        "height": cfg.height,
        "width": cfg.width,
        "use_stereo": cfg.use_stereo,
        "step": int(jax.device_get(state.step)),
        "pose": None
        if pose is None
        else {
            "pose_model_type": cfg.pose_model_type,
            "num_layers": cfg.num_layers,
            "num_input_frames": n,
            "num_frames_to_predict_for": 2
            if cfg.pose_model_type == "separate_resnet" and n == 2
            else n - 1,
        },
        "source": str(cfg.log_path),
    }
    if "metric" in params:  # the learned metric scale s: metric depth = s · D
        meta["metric_scale"] = float(np.exp(params["metric"]["log_s"]))
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    save_weights(tmp, {"depth": depth, "pose": pose, "meta": meta})
    old = dest.with_name(dest.name + ".old")
    if dest.exists():
        if old.exists():
            shutil.rmtree(old)
        dest.rename(old)
    tmp.rename(dest)
    if old.exists():
        shutil.rmtree(old)


def weights_folder_step(dest: Path) -> int | None:
    """The training step recorded in the weights export at ``dest`` (None when unreadable)."""
    try:
        return json.loads((dest / "dnet_weights.json").read_text()).get("step")
    except (OSError, ValueError):
        return None
