"""Load and save DNet network weights: one dict used by predict, evaluate and train.

The weights dict::

    {"depth": {"params": {"encoder", "decoder"}, "batch_stats": {"encoder"}},  # DepthNet vars
     "pose":  PoseNet variables or None,
     "meta":  {"num_layers", "dcp", "height", "width", "use_stereo", "pose", "source", ...}}

:func:`save_weights` writes a directory with ``dnet_weights.json`` (meta) and orbax ``depth/``
[, ``pose/``]; :func:`load_weights` also reads a ``.pth`` folder or a training checkpoint.
The meta's fields and the on-disk format: docs/weights.md.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from dnet_jax.models import DepthNet, PoseNet, num_ch_enc
from dnet_jax.models.resnet import BLOCKS, BOTTLENECK
from dnet_jax.weights.from_torch import load_pth_folder
from dnet_jax.weights.integrity import verify_readable

__all__ = ["load_weights", "save_weights", "infer_meta", "META_FILE", "FORMAT_VERSION"]

META_FILE = "dnet_weights.json"
FORMAT_VERSION = 1


def _checkpointer():

    pid = jax.process_index()  # process-local: only process 0 exports, so no cross-process barrier
    return ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(
            primary_host=pid, active_processes={pid}
        )
    )


def save_weights(path: str | Path, weights: dict[str, Any], overwrite: bool = False) -> Path:
    """Write ``weights`` (the dict above) to directory ``path``; returns the absolute path.

    An existing ``path`` is replaced only with ``overwrite=True`` and only if it is a DNet checkpoint.
    """
    if not isinstance(weights, dict) or "depth" not in weights or "meta" not in weights:
        raise ValueError(
            "save_weights expects {'depth': variables, 'pose': variables|None, 'meta': {...}}"
        )
    path = Path(path).expanduser().resolve()
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"--out {path} already exists (pass --overwrite to replace it)")
        if not (path / META_FILE).is_file():
            raise FileExistsError(
                f"--out {path} exists and is not a DNet checkpoint; refusing to replace it"
            )
        shutil.rmtree(path)
    path.mkdir(parents=True)
    ckpt = _checkpointer()
    ckpt.save(path / "depth", weights["depth"])
    if weights.get("pose") is not None:
        ckpt.save(path / "pose", weights["pose"])
    ckpt.wait_until_finished()
    meta = dict(weights["meta"], format_version=FORMAT_VERSION)
    (path / META_FILE).write_text(json.dumps(meta, indent=1, default=_json_default))
    return path


def _json_default(v):
    if isinstance(v, (np.generic, np.ndarray)):
        return v.tolist()
    raise TypeError(f"meta value {v!r} is not JSON-serialisable")


def _check_against_model(variables, abstract, what: str, source: Path) -> None:
    want = {
        jax.tree_util.keystr(k): tuple(v.shape)
        for k, v in jax.tree_util.tree_leaves_with_path(abstract)
    }
    have = {
        jax.tree_util.keystr(k): tuple(np.shape(v))
        for k, v in jax.tree_util.tree_leaves_with_path(variables)
    }
    missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    if missing or extra:
        raise ValueError(
            f"{source}: {what} variables do not match the model recorded in {META_FILE}: "
            f"missing {missing[:3]}, unexpected {extra[:3]}"
        )
    for k in want:
        if want[k] != have[k]:
            raise ValueError(
                f"{source}: {what} variable {k} has shape {have[k]}, the model expects {want[k]}"
            )


def _load_orbax(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads((path / META_FILE).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path / META_FILE}: unreadable checkpoint metadata ({exc})") from exc
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path / META_FILE}: format_version {meta.get('format_version')!r}, "
            f"this dnet_jax reads {FORMAT_VERSION}"
        )
    meta.pop("format_version")
    ckpt = _checkpointer()
    if not (path / "depth").is_dir():
        raise FileNotFoundError(f"{path / 'depth'} missing: incomplete checkpoint")
    verify_readable(path / "depth")
    depth = ckpt.restore(path / "depth")
    net = DepthNet(meta["num_layers"], meta["dcp"])
    _check_against_model(
        depth,
        jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))),
        "depth",
        path,
    )
    pose = None
    if meta.get("pose") is not None:
        if not (path / "pose").is_dir():
            raise FileNotFoundError(
                f"{path / 'pose'} missing though {META_FILE} describes a pose network"
            )
        verify_readable(path / "pose")
        pose = ckpt.restore(path / "pose")
        _check_against_model(pose, _pose_abstract(meta["pose"], meta["num_layers"]), "pose", path)
    return {"depth": depth, "pose": pose, "meta": meta}


def _pose_abstract(cfg: dict, depth_num_layers: int):
    """Abstract PoseNet(**cfg) variables (shapes only)."""
    net = PoseNet(
        cfg["pose_model_type"],
        cfg.get("num_layers") or depth_num_layers,
        cfg["num_input_frames"],
        cfg["num_frames_to_predict_for"],
    )
    n = cfg["num_input_frames"]
    if cfg["pose_model_type"] == "shared":
        x = [jnp.zeros((1, 2, 2, num_ch_enc(depth_num_layers)[-1]))] * n
    else:
        x = jnp.zeros((1, 128, 128, 3 * n))
    return jax.eval_shape(net.init, jax.random.PRNGKey(0), x)


def infer_meta(depth: dict, pose: dict | None) -> dict[str, Any]:
    """Architecture of DepthNet/PoseNet variables read off their names and shapes.

    num_layers from the ``layer{L}_{B}`` block counts (+ bottleneck ``conv3``), dcp from ``dcpconv_0``;
    pose type from which submodules exist (``encoder`` → separate_resnet, ``posecnn``, else shared).
    """

    def layers(enc: dict) -> int:
        counts = tuple(len([k for k in enc if k.startswith(f"layer{L}_")]) for L in range(1, 5))
        bottleneck = "conv3" in enc.get("layer1_0", {})
        for n, blocks in BLOCKS.items():
            if counts == blocks and BOTTLENECK[n] == bottleneck:
                return n
        raise ValueError(f"encoder with blocks per stage {counts} matches no ResNet depth")

    meta: dict[str, Any] = {
        "num_layers": layers(depth["params"]["encoder"]),
        "dcp": "dcpconv_0" in depth["params"]["decoder"],
        "pose": None,
    }
    params = (pose or {}).get("params") or {}
    if "encoder" in params:
        n = np.shape(params["encoder"]["conv1"]["kernel"])[2] // 3
        meta["pose"] = {
            "pose_model_type": "separate_resnet",
            "num_layers": layers(params["encoder"]),
            "num_input_frames": n,
            "num_frames_to_predict_for": np.shape(params["decoder"]["pose_2"]["kernel"])[-1] // 6,
        }
    elif "posecnn" in params:
        n = np.shape(params["posecnn"]["conv_0"]["kernel"])[2] // 3
        meta["pose"] = {
            "pose_model_type": "posecnn",
            "num_layers": None,
            "num_input_frames": n,
            "num_frames_to_predict_for": n - 1,
        }
    elif "decoder" in params:
        meta["pose"] = {
            "pose_model_type": "shared",
            "num_layers": None,
            "num_input_frames": np.shape(params["decoder"]["pose_0"]["kernel"])[2] // 256,
            "num_frames_to_predict_for": np.shape(params["decoder"]["pose_2"]["kernel"])[-1] // 6,
        }
    return meta


def _training_step_dirs(path: Path) -> list[Path]:
    """Step directories (``<step>/state``) of a training CheckpointManager, newest first."""
    for root in (path, path / "models"):
        if (root / "state").is_dir():
            return [root]
        steps = (
            [
                d
                for d in root.iterdir()
                if d.is_dir() and d.name.isdigit() and (d / "state").is_dir()
            ]
            if root.is_dir()
            else []
        )
        if steps:
            return sorted(steps, key=lambda d: int(d.name), reverse=True)
    return []


def _load_training(step_dir: Path) -> dict[str, Any]:
    """Depth/pose variables out of a training checkpoint step (TrainState with params/batch_stats
    {'depth', 'pose'}); the architecture is inferred from the variables, height/width from its meta."""
    verify_readable(step_dir / "state")
    state = _checkpointer().restore(step_dir / "state")
    get = (lambda k: state[k]) if isinstance(state, dict) else (lambda k: getattr(state, k))
    params, stats = get("params"), get("batch_stats")
    depth = {"params": params["depth"], "batch_stats": stats["depth"]}
    pose = None
    if params.get("pose"):
        pose = {"params": params["pose"]}
        if stats.get("pose"):
            pose["batch_stats"] = stats["pose"]
    meta = infer_meta(depth, pose)
    cfg: dict[str, Any] = {}
    meta_file = (
        next((p for p in (step_dir / "meta").glob("*") if p.is_file()), None)
        if (step_dir / "meta").is_dir()
        else None
    )
    if meta_file is not None:
        try:
            raw = json.loads(meta_file.read_text())
            cfg = raw.get("config", raw) if isinstance(raw, dict) else {}
        except (OSError, json.JSONDecodeError):
            cfg = {}
    meta.update(
        height=cfg.get("height"),
        width=cfg.get("width"),
        use_stereo=cfg.get("use_stereo"),
        source=str(step_dir),
    )
    return {"depth": depth, "pose": pose, "meta": meta}


def load_weights(
    path: str | Path, num_layers: int | None = None, dcp: bool | None = None
) -> dict[str, Any]:
    """Read weights from any of:

    * a checkpoint directory written by :func:`save_weights` (e.g. by ``python -m dnet_jax.convert``);
    * a Monodepth2/DNet folder of ``.pth`` files (encoder.pth, depth.pth[, pose_encoder.pth, pose.pth]);
    * a training checkpoint: a step directory holding ``state/``, or the ``models/`` CheckpointManager
      directory (or its parent), whose newest step is used.

    ``num_layers``/``dcp``, when given, must agree with the weights; otherwise they are taken from them.
    Returns the weights dict described in the module docstring.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"--load_weights_folder {path} does not exist")
    if (path / "encoder.pth").is_file():
        return load_pth_folder(path, num_layers, dcp)
    if (path / META_FILE).is_file():
        weights = _load_orbax(path.resolve())
    elif path.is_dir() and (steps := _training_step_dirs(path.resolve())):
        weights = _load_training(steps[0])
    else:
        raise FileNotFoundError(
            f"--load_weights_folder {path}: neither a DNet checkpoint ({META_FILE}), "
            "a training checkpoint (<step>/state), nor a folder with encoder.pth and depth.pth"
        )
    meta = weights["meta"]
    if num_layers is not None and num_layers != meta["num_layers"]:
        raise ValueError(
            f"{path}: holds ResNet-{meta['num_layers']} weights, but num_layers={num_layers}"
        )
    if dcp is not None and dcp != meta["dcp"]:
        raise ValueError(
            f"{path}: holds a {'DCP' if meta['dcp'] else 'baseline'} decoder, but dcp={dcp}"
        )
    return weights
