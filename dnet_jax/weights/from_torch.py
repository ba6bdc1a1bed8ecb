"""PyTorch state dicts (Monodepth2 / DNet / torchvision layout) → Flax variables, without torch.

Conv ``kernel`` (kh, kw, I, O) ← ``weight`` (O, I, kh, kw) transposed; BatchNorm ``scale``,
``bias``, ``mean``, ``var`` ← ``weight``, ``bias``, ``running_mean``, ``running_var``; module
names follow torch's (``layer{L}_{B}`` ← ``layerL.B``, decoder ``decoder.K`` in creation order,
pose ``net.i``). Every expected Flax leaf must be found with its shape and every torch key used
or ignorable, else ValueError naming the key. The whole mapping and the ImageNet cache:
docs/weights.md. The command line is ``python -m dnet_jax.convert`` (:mod:`dnet_jax.convert`).
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.weights import torch_pickle
from dnet_jax.config import (
    DEFAULT_IMAGENET_CACHE,
    IMAGENET_CACHE_ENV,
    IMAGENET_ENV,
    IMAGENET_URL_ENV,
)
from dnet_jax.data.download import ChecksumError, DownloadError, fetch, sha256_file, sha256_matches
from dnet_jax.models import DepthNet, PoseNet
from dnet_jax.models.resnet import BLOCKS, BOTTLENECK, ResnetEncoder

__all__ = [
    "encoder_variables",
    "imagenet_encoder_variables",
    "depth_variables",
    "pose_variables",
    "infer_num_layers",
    "infer_dcp",
    "infer_pose_config",
    "load_pth_folder",
    "resolve_imagenet_weights",
    "fetch_imagenet_weights",
    "ENCODER_EXTRAS",
    "IMAGENET_ENV",
    "IMAGENET_BASE_URL",
    "IMAGENET_FILES",
]

ENCODER_EXTRAS = (
    "height",
    "width",
    "use_stereo",
)  # non-tensor entries monodepth2 stores in encoder.pth
# torchvision's ImageNet ResNets (IMAGENET1K_V1, the files Monodepth2 loads); each name ends in the
# first 8 hex digits of the file's sha256
IMAGENET_BASE_URL = "https://download.pytorch.org/models/"
IMAGENET_FILES = {
    18: "resnet18-f37072fd.pth",
    34: "resnet34-b627a593.pth",
    50: "resnet50-0676ba61.pth",
    101: "resnet101-63fe2227.pth",
    152: "resnet152-394f9c45.pth",
}
_IGNORED = re.compile(r"(^|\.)(num_batches_tracked)$|^(encoder\.)?fc\.")
_LEAF_TO_TORCH = {
    "kernel": "weight",
    "scale": "weight",
    "bias": "bias",
    "mean": "running_mean",
    "var": "running_var",
}
Variables = dict[str, Any]


# ----------------------------------------------------------------------------- generic machinery


def _abstract_variables(module, *args, **kwargs) -> Variables:
    """Shapes/dtypes of ``module.init`` without running it."""
    return jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *args, **kwargs))


def _fill(
    abstract: Variables,
    state: dict[str, Any],
    module_to_torch: Callable[[tuple[str, ...]], str],
    source: str,
) -> Variables:
    """Fill every leaf of ``abstract`` from ``state``; check shapes and that no torch key is left over."""
    used: set[str] = set()

    def leaf(path, spec):
        names = tuple(p.key for p in path)
        _collection, modules, leaf_name = names[0], names[1:-1], names[-1]
        key = f"{module_to_torch(modules)}.{_LEAF_TO_TORCH[leaf_name]}"
        if key not in state:
            raise ValueError(
                f"{source}: missing key '{key}' (needed for flax {'/'.join(names)} of shape "
                f"{tuple(spec.shape)}); the checkpoint does not match this architecture"
            )
        value = np.asarray(state[key])
        torch_shape = value.shape
        if leaf_name == "kernel" and value.ndim == 4:
            value = value.transpose(2, 3, 1, 0)  # OIHW → HWIO
        if value.shape != tuple(spec.shape):
            layout = f" (→ {value.shape} as HWIO)" if value.shape != torch_shape else ""
            raise ValueError(
                f"{source}: key '{key}' has shape {torch_shape}{layout}, but flax "
                f"{'/'.join(names)} expects {tuple(spec.shape)}; the checkpoint is for a "
                "different architecture (check --num_layers / --decoder)"
            )
        used.add(key)
        return jnp.asarray(value, dtype=spec.dtype)

    filled = jax.tree_util.tree_map_with_path(leaf, abstract)
    extra = [
        k
        for k, v in state.items()
        if k not in used and not _IGNORED.search(k) and isinstance(v, np.ndarray)
    ]
    if extra:
        shown = ", ".join(f"'{k}' {np.shape(state[k])}" for k in extra[:5])
        raise ValueError(
            f"{source}: {len(extra)} unexpected key(s) for this architecture: {shown}"
            f"{' …' if len(extra) > 5 else ''} (check --num_layers / --decoder)"
        )
    return filled


def _encoder_name(prefix: str) -> Callable[[tuple[str, ...]], str]:
    def name(modules: tuple[str, ...]) -> str:
        parts = []
        for m in modules:
            if g := re.fullmatch(r"layer(\d)_(\d+)", m):
                parts.append(f"layer{g[1]}.{g[2]}")
            elif m == "downsample_conv":
                parts.append("downsample.0")
            elif m == "downsample_bn":
                parts.append("downsample.1")
            else:
                parts.append(m)
        return prefix + ".".join(parts)

    return name


def _decoder_name(dcp: bool) -> Callable[[tuple[str, ...]], str]:
    def name(modules: tuple[str, ...]) -> str:
        (m,) = modules
        if g := re.fullmatch(r"upconv_(\d)_(\d)", m):
            return f"decoder.{2 * (4 - int(g[1])) + int(g[2])}.conv.conv"
        s = int(m.rsplit("_", 1)[1])
        if m.startswith("dcpconv_"):
            return f"decoder.{10 + 2 * s}.conv"
        return f"decoder.{(11 + 2 * s) if dcp else (10 + s)}.conv"

    return name


def _pose_decoder_name(modules: tuple[str, ...]) -> str:
    (m,) = modules
    return {"squeeze": "net.0", "pose_0": "net.1", "pose_1": "net.2", "pose_2": "net.3"}[m]


def _posecnn_name(modules: tuple[str, ...]) -> str:
    (m,) = modules
    return "pose_conv" if m == "pose_conv" else f"net.{int(m.split('_')[1])}"


def _subtree(variables: Variables, name: str) -> Variables:
    return {col: tree[name] for col, tree in variables.items() if name in tree}


def _nest(name: str, *parts: Variables) -> Variables:
    """Merge {'params': a, ...} parts under submodule names: {'params': {name_i: a_i}}."""
    out: Variables = {}
    for sub_name, part in zip(name.split(","), parts):
        for col, tree in part.items():
            out.setdefault(col, {})[sub_name] = tree
    return out


# ----------------------------------------------------------------------------- architecture inference


def infer_num_layers(
    state: dict[str, Any], prefix: str = "encoder.", source: str = "encoder"
) -> int:
    """ResNet depth from block counts per stage and the presence of bottleneck ``conv3``."""
    counts = []
    for stage in range(1, 5):
        blocks = {
            int(m[1])
            for k in state
            if (m := re.match(rf"{re.escape(prefix)}layer{stage}\.(\d+)\.", k))
        }
        counts.append(len(blocks))
    bottleneck = any(re.match(rf"{re.escape(prefix)}layer1\.0\.conv3\.", k) for k in state)
    for n, blocks in BLOCKS.items():
        if tuple(counts) == blocks and BOTTLENECK[n] == bottleneck:
            return n
    raise ValueError(
        f"{source}: blocks per stage {tuple(counts)} (bottleneck={bottleneck}) match no ResNet "
        f"depth in {sorted(BLOCKS)}"
    )


def infer_dcp(state: dict[str, Any], source: str = "depth.pth") -> bool:
    """DCP if decoder.10 is the 8-channel reduction conv, baseline if it is a 1-channel disparity conv."""
    w = state.get("decoder.10.conv.weight")
    if w is None:
        raise ValueError(
            f"{source}: no 'decoder.10.conv.weight'; not a Monodepth2/DNet depth decoder"
        )
    return np.shape(w)[0] == 8


def infer_pose_config(
    pose_state: dict[str, Any], have_pose_encoder: bool, source: str = "pose.pth"
) -> dict:
    """pose_model_type, num_input_frames, num_frames_to_predict_for from pose.pth shapes."""
    if "pose_conv.weight" in pose_state:
        n = np.shape(pose_state["net.0.weight"])[1] // 3
        return {
            "pose_model_type": "posecnn",
            "num_input_frames": n,
            "num_frames_to_predict_for": n - 1,
        }
    if "net.3.weight" not in pose_state:
        raise ValueError(
            f"{source}: neither a PoseDecoder (net.0..3) nor a PoseCNN (pose_conv) state dict"
        )
    frames = np.shape(pose_state["net.3.weight"])[0] // 6
    n_feat = np.shape(pose_state["net.1.weight"])[1] // 256
    if have_pose_encoder:
        return {
            "pose_model_type": "separate_resnet",
            "num_input_frames": None,
            "num_frames_to_predict_for": frames,
        }
    return {
        "pose_model_type": "shared",
        "num_input_frames": n_feat,
        "num_frames_to_predict_for": frames,
    }


# ----------------------------------------------------------------------------- public mappings


def encoder_variables(
    state: dict[str, Any],
    num_layers: int,
    num_input_images: int = 1,
    prefix: str = "encoder.",
    source: str = "encoder",
) -> Variables:
    """ResnetEncoder variables from a Monodepth2 encoder state dict (keys ``prefix`` + torchvision name)."""
    abstract = _abstract_variables(
        ResnetEncoder(num_layers, num_input_images),
        jnp.zeros((1, 64, 64, 3 * num_input_images)),
        False,
    )
    return _fill(abstract, state, _encoder_name(prefix), source)


def imagenet_encoder_variables(
    state: dict[str, Any], num_layers: int, num_input_images: int = 1, source: str = "imagenet"
) -> Variables:
    """ResnetEncoder variables from a torchvision ImageNet state dict (no prefix; ``fc.*`` ignored).

    For n = num_input_images > 1 the first conv is W' = concat_n(W, axis=in) / n, so n identical
    frames give the pretrained response.
    """
    state = dict(state)
    if num_input_images > 1 and "conv1.weight" in state:
        w = np.asarray(state["conv1.weight"])
        state["conv1.weight"] = np.concatenate([w] * num_input_images, axis=1) / num_input_images
    return encoder_variables(state, num_layers, num_input_images, prefix="", source=source)


def depth_variables(
    encoder_state: dict[str, Any],
    depth_state: dict[str, Any],
    num_layers: int | None = None,
    dcp: bool | None = None,
    sources: tuple[str, str] = ("encoder.pth", "depth.pth"),
) -> Variables:
    """DepthNet(num_layers, dcp) variables from encoder.pth + depth.pth state dicts.

    ``num_layers``/``dcp`` default to what the checkpoint holds; given explicitly, a mismatch raises.
    """
    num_layers = num_layers or infer_num_layers(encoder_state, source=sources[0])
    dcp = infer_dcp(depth_state, sources[1]) if dcp is None else dcp
    enc = encoder_variables(encoder_state, num_layers, 1, "encoder.", sources[0])
    abstract = _abstract_variables(DepthNet(num_layers, dcp), jnp.zeros((1, 64, 64, 3)), False)
    dec = _fill(_subtree(abstract, "decoder"), depth_state, _decoder_name(dcp), sources[1])
    return _nest("encoder,decoder", enc, dec)


def pose_variables(
    pose_state: dict[str, Any],
    pose_encoder_state: dict[str, Any] | None = None,
    num_layers: int | None = None,
    sources: tuple[str, str] = ("pose.pth", "pose_encoder.pth"),
) -> tuple[Variables, dict]:
    """PoseNet variables and its config {pose_model_type, num_layers, num_input_frames,
    num_frames_to_predict_for} from pose.pth (+ pose_encoder.pth for separate_resnet)."""
    cfg = infer_pose_config(pose_state, pose_encoder_state is not None, sources[0])
    cfg["num_layers"] = None
    if cfg["pose_model_type"] == "separate_resnet":
        num_layers = num_layers or infer_num_layers(pose_encoder_state, source=sources[1])
        w = pose_encoder_state.get("encoder.conv1.weight")
        if w is None:
            raise ValueError(f"{sources[1]}: missing key 'encoder.conv1.weight'")
        cfg.update(num_layers=num_layers, num_input_frames=np.shape(w)[1] // 3)
        enc = encoder_variables(
            pose_encoder_state, num_layers, cfg["num_input_frames"], "encoder.", sources[1]
        )
        net = PoseNet(
            "separate_resnet", num_layers, cfg["num_input_frames"], cfg["num_frames_to_predict_for"]
        )
        abstract = _abstract_variables(
            net, jnp.zeros((1, 64, 64, 3 * cfg["num_input_frames"])), False
        )
        dec = _fill(_subtree(abstract, "decoder"), pose_state, _pose_decoder_name, sources[0])
        return _nest("encoder,decoder", enc, dec), cfg
    n = cfg["num_input_frames"]
    if cfg["pose_model_type"] == "shared":
        net = PoseNet("shared", 18, n, cfg["num_frames_to_predict_for"])
        c = np.shape(pose_state["net.0.weight"])[1]
        abstract = _abstract_variables(net, [jnp.zeros((1, 2, 2, c))] * n, False)
        return _nest(
            "decoder",
            _fill(_subtree(abstract, "decoder"), pose_state, _pose_decoder_name, sources[0]),
        ), cfg
    net = PoseNet("posecnn", 18, n)
    abstract = _abstract_variables(net, jnp.zeros((1, 128, 128, 3 * n)), False)
    return _nest(
        "posecnn", _fill(_subtree(abstract, "posecnn"), pose_state, _posecnn_name, sources[0])
    ), cfg


def load_pth_folder(
    folder: str | Path, num_layers: int | None = None, dcp: bool | None = None
) -> dict:
    """Read a Monodepth2/DNet weights folder (encoder.pth, depth.pth[, pose_encoder.pth, pose.pth]).

    Returns the weights dict documented in :mod:`dnet_jax.weights.store`.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"--load_weights_folder {folder} is not a directory")
    paths = {n: folder / f"{n}.pth" for n in ("encoder", "depth", "pose_encoder", "pose")}
    for n in ("encoder", "depth"):
        if not paths[n].is_file():
            raise FileNotFoundError(
                f"{paths[n]} not found: a weights folder needs encoder.pth and depth.pth"
            )
    enc_sd = torch_pickle.load_state_dict(paths["encoder"])
    depth_sd = torch_pickle.load_state_dict(paths["depth"])
    num_layers = num_layers or infer_num_layers(enc_sd, source=str(paths["encoder"]))
    dcp = infer_dcp(depth_sd, str(paths["depth"])) if dcp is None else dcp
    depth = depth_variables(
        enc_sd, depth_sd, num_layers, dcp, (str(paths["encoder"]), str(paths["depth"]))
    )
    meta = {"num_layers": num_layers, "dcp": dcp, "source": str(folder)}
    for k in ENCODER_EXTRAS:
        v = enc_sd.get(k)
        meta[k] = v.item() if isinstance(v, np.ndarray) else v
    pose, pose_cfg = None, None
    if paths["pose"].is_file():
        pose_enc_sd = (
            torch_pickle.load_state_dict(paths["pose_encoder"])
            if paths["pose_encoder"].is_file()
            else None
        )
        pose, pose_cfg = pose_variables(
            torch_pickle.load_state_dict(paths["pose"]),
            pose_enc_sd,
            sources=(str(paths["pose"]), str(paths["pose_encoder"])),
        )
    meta["pose"] = pose_cfg
    return {"depth": depth, "pose": pose, "meta": meta}


def resolve_imagenet_weights(
    path: str | Path | None, num_layers: int, progress: bool = True
) -> Path:
    """The torchvision ImageNet file for ``--weights_init pretrained``.

    ``path`` (``--imagenet_weights``) or else ``$DNET_JAX_IMAGENET_WEIGHTS`` may name the .pth
    file or a folder holding ``resnet{num_layers}-*.pth``; when neither is given, the file comes
    from :func:`fetch_imagenet_weights` (the cache, or downloaded into it now).

    Raises:
      FileNotFoundError: one line; a given file or folder does not hold the weights, or the
        download failed or did not match its hash (the message names ``--imagenet_weights``
        and ``--weights_init scratch``).
    """
    given = path or os.environ.get(IMAGENET_ENV)
    if not given:
        return fetch_imagenet_weights(num_layers, progress=progress)
    p = Path(given).expanduser()
    if p.is_dir():
        found = sorted(p.glob(f"resnet{num_layers}-*.pth")) + sorted(
            p.glob(f"resnet{num_layers}.pth")
        )
        if not found:
            raise FileNotFoundError(f"{p} holds no resnet{num_layers}-*.pth")
        p = found[0]
    if not p.is_file():
        raise FileNotFoundError(f"ImageNet weights file not found: {p}")
    return p


def fetch_imagenet_weights(
    num_layers: int,
    cache_dir: str | Path | None = None,
    base_url: str | None = None,
    progress: bool = True,
    timeout: float = 60.0,
) -> Path:
    """torchvision's ImageNet ``resnet{num_layers}-<hash8>.pth`` from the cache, downloaded into
    it when absent.

    The cache is ``cache_dir``, else ``$DNET_JAX_IMAGENET_CACHE``, else
    ``~/.cache/dnet_jax/imagenet``; the file comes from ``base_url``, else
    ``$DNET_JAX_IMAGENET_URL``, else :data:`IMAGENET_BASE_URL`. The sha256 of the bytes must
    start with the 8 hex digits in the name (as ``torch.hub``'s ``check_hash``), checked on every
    call; a cached file that fails is downloaded again. See docs/weights.md.

    Returns:
      The path of the verified file in the cache.
    Raises:
      FileNotFoundError: one line naming the URL, the reason, and the ways on
        (``--imagenet_weights`` / ``$DNET_JAX_IMAGENET_WEIGHTS``, ``--weights_init scratch``).
      ValueError: ``num_layers`` is not one of torchvision's ResNets.
    """
    if num_layers not in IMAGENET_FILES:
        raise ValueError(
            f"no torchvision ImageNet file for resnet{num_layers} (known: {sorted(IMAGENET_FILES)})"
        )
    name = IMAGENET_FILES[num_layers]
    pin = name.rsplit("-", 1)[1].split(".")[0]
    cache = Path(cache_dir or os.environ.get(IMAGENET_CACHE_ENV) or DEFAULT_IMAGENET_CACHE)
    cache = cache.expanduser()
    target = cache / name
    base = base_url or os.environ.get(IMAGENET_URL_ENV) or IMAGENET_BASE_URL
    url = base.rstrip("/") + "/" + name
    try:
        if target.is_file():
            if sha256_matches(sha256_file(target), pin):
                return target
            print(
                f"{target} does not match its sha256 prefix {pin}; downloading it again",
                file=sys.stderr,
            )
            target.unlink()
        print(f"downloading the ImageNet weights {url} to {target}", file=sys.stderr)
        return fetch(url, target, pin, timeout=timeout, progress=progress)
    except (DownloadError, ChecksumError) as e:
        raise FileNotFoundError(
            f"--weights_init pretrained: no ImageNet weights for resnet{num_layers} ({e}); pass a "
            f"local torchvision {name} with --imagenet_weights PATH (or ${IMAGENET_ENV}), or train "
            f"with --weights_init scratch"
        ) from None
    except OSError as e:  # the cache folder itself cannot be read, created or written
        raise FileNotFoundError(
            f"--weights_init pretrained: cannot use the ImageNet cache {cache} "
            f"({e.strerror or e}); set ${IMAGENET_CACHE_ENV}, pass a local file with "
            f"--imagenet_weights PATH, or train with --weights_init scratch"
        ) from None
