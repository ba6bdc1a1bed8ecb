"""What a training run needs before its first step: the datasets, checked at their first sample,
the ImageNet encoder file, and the initial variables (random, ImageNet encoders, and the
``--models_to_load`` parts of ``--load_weights_folder`` laid over them, shape-checked)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from dnet_jax.config import Config
from dnet_jax.data import kitti, split_files, synthetic_kitti
from dnet_jax.models.networks import Networks
from dnet_jax.weights.checked import load_weights_checked
from dnet_jax.weights import from_torch, torch_pickle


class TrainError(RuntimeError):
    """A fatal training condition with a one-line explanation (no traceback at the CLI)."""


def build_datasets(cfg: Config):
    """Train and val datasets of ``cfg`` (the synthetic set is generated when absent)."""
    root = cfg.resolved_data_path
    if cfg.dataset == "synthetic":
        synthetic_kitti.prepare(root, default=not cfg.data_path)
    if not root.exists():
        raise TrainError(f"--data_path {root} does not exist")
    train_files = split_files.read_split(cfg.resolved_splits_dir, cfg.resolved_split, "train")
    val_files = split_files.read_split(cfg.resolved_splits_dir, cfg.resolved_split, "val")
    if cfg.use_stereo:
        folder = train_files[0].split()[0]
        if cfg.dataset != "kitti_odom" and not (root / folder / "image_03").exists():
            raise TrainError(f"--use_stereo: {root / folder} has no right camera (image_03)")
    ext = ".png" if cfg.png else ".jpg"
    cls = kitti.KITTIOdomDataset if cfg.dataset == "kitti_odom" else kitti.KITTIRAWDataset
    common = dict(
        height=cfg.height,
        width=cfg.width,
        frame_ids=cfg.loader_frame_ids,
        num_scales=4,
        img_ext=ext,
        use_calib_intrinsics=cfg.use_calib_intrinsics,
        resize_filter=cfg.resolved_resize_filter,
        dynamic_mask_dir=cfg.dynamic_mask_dir and Path(cfg.dynamic_mask_dir).expanduser(),
    )
    made = []
    for name, files, kw in (
        ("train", train_files, dict(is_train=True, load_depth=False)),
        ("val", val_files, dict(is_train=False, load_depth=True)),
    ):
        try:
            made.append(cls(str(root), files, **kw, **common))
        except ValueError as e:  # a malformed split line: say which split file it came from
            path = split_files.split_file(cfg.resolved_splits_dir, cfg.resolved_split, name)
            raise TrainError(f"{path}: {e}") from None
    train, val = made
    return train, val


def check_first_samples(*datasets) -> None:
    """Load sample 0 of each dataset now, so that an unreadable image, calibration or depth file
    fails at start-up with one line naming it, not after the networks are built and compiled."""
    for ds in datasets:
        if len(ds):
            ds.get(0)


def imagenet_weights_path(cfg: Config) -> Path | None:
    """The torchvision ImageNet file for ``--weights_init pretrained`` (the default for KITTI),
    None for scratch: ``--imagenet_weights`` / ``$DNET_JAX_IMAGENET_WEIGHTS``, else the cached
    or newly downloaded file (``from_torch.resolve_imagenet_weights``). Called before
    the networks are built, so that an offline machine fails at start-up with one line."""
    if cfg.resolved_weights_init != "pretrained":
        return None
    return from_torch.resolve_imagenet_weights(
        cfg.imagenet_weights or None, cfg.num_layers, progress=not cfg.no_progress
    )


def initial_variables(cfg: Config, nets, key, imagenet_path: Path | None = None):
    """Network variables: random, with ImageNet encoders (``--weights_init pretrained``) and
    ``--load_weights_folder`` parts laid over them.

    ``imagenet_path``: the file :func:`imagenet_weights_path` gave; None resolves it here. Under
    pretrained there is no silent fallback: a missing or undownloadable file raises
    FileNotFoundError (one line naming ``--imagenet_weights``)."""
    if imagenet_path is None:
        imagenet_path = imagenet_weights_path(cfg)
    loaded = ref = None
    if cfg.load_weights_folder:  # read and check it first: a wrong file fails before the slow init
        loaded = load_weights_checked(cfg.load_weights_folder)
        ref = jax.eval_shape(lambda: nets.init(key))
        load_parts(cfg, jax.tree_util.tree_map(lambda a: a, ref), loaded, ref=ref, quiet=True)
    variables = nets.init(key)
    if cfg.resolved_weights_init == "pretrained":
        path = str(imagenet_path)
        state = torch_pickle.load_state_dict(path)
        enc = from_torch.imagenet_encoder_variables(state, cfg.num_layers, 1, source=path)
        variables["params"]["depth"]["encoder"] = enc["params"]
        variables["batch_stats"]["depth"]["encoder"] = enc["batch_stats"]
        if nets.pose is not None and cfg.pose_model_type == "separate_resnet":
            penc = from_torch.imagenet_encoder_variables(
                state, cfg.num_layers, cfg.num_pose_frames, source=path
            )
            variables["params"]["pose"]["encoder"] = penc["params"]
            variables["batch_stats"]["pose"]["encoder"] = penc["batch_stats"]
        print(f"ImageNet weights loaded from {path}")
    if loaded is not None:
        variables = load_parts(cfg, variables, loaded, ref=ref)
    return jax.tree_util.tree_map(np.asarray, variables)


def load_parts(
    cfg: Config, variables: dict, loaded: dict | None = None, ref=None, quiet: bool = False
) -> dict:
    """Lay the ``--models_to_load`` parts of ``--load_weights_folder`` (``loaded``: its
    ``weights.load_weights`` dict, read when None) over ``variables``; ``ref``: the model's
    abstract variables, for the shape check."""
    if loaded is None:
        loaded = load_weights_checked(cfg.load_weights_folder)
    depth = loaded.get("depth")
    pose = loaded.get("pose")
    p, s = variables["params"], variables["batch_stats"]
    got = []
    for part in cfg.models_to_load:
        if part == "encoder" and depth is not None:
            p["depth"]["encoder"] = depth["params"]["encoder"]
            s["depth"]["encoder"] = depth["batch_stats"]["encoder"]
        elif part == "depth" and depth is not None:
            p["depth"]["decoder"] = depth["params"]["decoder"]
        elif part == "pose_encoder" and pose is not None and "encoder" in pose["params"]:
            p["pose"]["encoder"] = pose["params"]["encoder"]
            s["pose"]["encoder"] = pose.get("batch_stats", {}).get(
                "encoder", s["pose"].get("encoder")
            )
        elif part == "pose" and pose is not None:
            for k, v in pose["params"].items():
                if k != "encoder":
                    p["pose"][k] = v
        else:
            continue
        got.append(part)
    if "metric" in p and "metric_scale" in loaded.get("meta", {}):  # continue from its scale
        p["metric"]["log_s"] = np.float32(np.log(loaded["meta"]["metric_scale"]))
        got.append("metric_scale")
    _check_same_shapes(variables, cfg, ref)
    if not quiet:
        print(f"loaded {', '.join(got) or 'nothing'} from {cfg.load_weights_folder}")
    return variables


def _check_same_shapes(variables, cfg, ref=None):
    if ref is None:
        ref = jax.eval_shape(lambda: Networks(cfg.model).init(jax.random.PRNGKey(0)))
    flat_ref = dict(jax.tree_util.tree_flatten_with_path(ref)[0])
    for path, a in jax.tree_util.tree_flatten_with_path(variables)[0]:
        r = flat_ref.get(path)
        if r is None or tuple(r.shape) != tuple(np.shape(a)):
            name = "/".join(str(getattr(k, "key", k)) for k in path)
            raise TrainError(
                f"--load_weights_folder {cfg.load_weights_folder}: {name} has shape "
                f"{np.shape(a)}, the --num_layers {cfg.num_layers} model needs "
                f"{None if r is None else tuple(r.shape)}"
            )
