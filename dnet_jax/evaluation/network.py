"""The networks under evaluation: their weights, their input size and their batched passes over
a split (depth: disparities ``1/D_rel``; pose: ``T_i`` of each frame pair, with DGC of frame i)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.data.pipeline import pad_batch
from dnet_jax.evaluation.config import EvalError
from dnet_jax.evaluation.disparity import batch_post_process_disparity
from dnet_jax.evaluation.scaling import dgc_batch
from dnet_jax.geometry import disp_to_depth, transformation_from_parameters
from dnet_jax.image_size import check_size
from dnet_jax.models import (
    PRECISIONS,
    DepthNet,
    PoseNet,
    cast_params,
    depth_forward,
    relative_depth,
)
from dnet_jax.ops.conv import ConvBackend, parse_backend
from dnet_jax.weights.checked import load_weights_checked


def load_weights(folder: str, num_layers: int | None = None, decoder: str | None = None) -> dict:
    """``load_weights_checked`` of ``--load_weights_folder`` (``num_layers`` and ``decoder`` None
    take the weights' own); a bad folder is an :class:`EvalError`."""
    try:
        return load_weights_checked(
            folder, num_layers, {"dcp": True, "baseline": False}.get(decoder)
        )
    except (FileNotFoundError, ValueError) as exc:
        raise EvalError(str(exc)) from None


def input_size(height: int | None, width: int | None, meta: dict) -> tuple[int, int]:
    """(H, W) of the network input: the flags, else the weights', else 192×640; multiples of 32."""
    height = height or meta.get("height") or 192
    width = width or meta.get("width") or 640
    try:
        check_size(height, width)
    except ValueError as exc:
        raise EvalError(f"--height/--width: {exc}") from None
    return height, width


def _sample_image(sample: dict) -> np.ndarray:
    for key in ("color_0", ("color", 0, 0), "color"):
        if key in sample:
            img = np.asarray(sample[key])
            return img[0] if img.ndim == 4 else img
    raise EvalError(f"dataset sample has no colour image (keys: {sorted(map(str, sample))})")


def predict_disparities(
    weights: dict,
    dataset,
    *,
    height: int,
    width: int,
    batch_size: int,
    post_process: bool,
    min_depth: float,
    max_depth: float,
    num_layers: int,
    dcp: bool,
    precision: str = "f32",
    conv_backend: str | ConvBackend = "xla",
) -> np.ndarray:
    """Network disparities ``1/D_rel`` (N, height, width) for every sample of ``dataset``.

    One jitted forward per batch (padded to ``batch_size``); with ``post_process`` the flipped
    batch runs alongside and Monodepth's flip averaging combines them. ``precision`` and
    ``conv_backend`` as for :class:`dnet_jax.inference.Predictor`.
    """
    try:
        conv = parse_backend(conv_backend)
    except ValueError as e:
        raise EvalError(f"--conv_backend: {e}") from None
    net, dtype = DepthNet(num_layers, dcp, conv), PRECISIONS[precision]
    variables = cast_params(jax.tree_util.tree_map(jnp.asarray, weights["depth"]), dtype)
    forward = jax.jit(lambda v, x: relative_depth(net, v, x, dtype, min_depth, max_depth)[1])
    out = []
    n = len(dataset)
    for start in range(0, n, batch_size):
        idx = list(range(start, min(start + batch_size, n)))
        imgs = np.stack([_sample_image(dataset[i]) for i in idx]).astype(np.float32)
        if imgs.shape[1:3] != (height, width):
            raise EvalError(f"dataset returned {imgs.shape[1:3]} images, expected {height}x{width}")
        m = len(idx)
        if n > batch_size:
            (imgs,) = pad_batch(batch_size, imgs)
        if post_process:
            imgs = np.concatenate([imgs, imgs[:, :, ::-1]])
        depth = np.asarray(forward(variables, jnp.asarray(imgs)))[..., 0]
        disp = 1.0 / depth
        if post_process:
            half = disp.shape[0] // 2
            disp = batch_post_process_disparity(disp[:half], disp[half:, :, ::-1])
        out.append(disp[:m])
    return np.concatenate(out).astype(np.float32)


def _pose_net(weights: dict) -> tuple[PoseNet, bool]:
    meta = weights["meta"]
    pm = meta.get("pose")
    if weights.get("pose") is None or pm is None:
        raise EvalError(f"{meta.get('source', 'the weights')} hold no pose network")
    if pm["num_input_frames"] != 2:
        raise EvalError(
            f"the pose network sees {pm['num_input_frames']} frames; this evaluation "
            "(as Monodepth2's) needs --pose_model_input pairs"
        )
    net = PoseNet(
        pm["pose_model_type"],
        pm.get("num_layers") or meta["num_layers"],
        2,
        pm["num_frames_to_predict_for"],
    )
    return net, pm["pose_model_type"] == "shared"


def predict_local_poses(
    weights: dict,
    dataset,
    *,
    batch_size: int,
    dgc_cfg: dict | None = None,
    min_depth: float = 0.1,
    max_depth: float = 100.0,
):
    """Pose-net ``T_i`` for every sample (frames (i, i+1)), and with ``dgc_cfg`` the DGC of frame i.

    ``dgc_cfg``: ``{"cam_height", "s_max_deg", "min_ground_ratio"}``. Returns
    ``(poses (N, 4, 4), dgc)`` where ``dgc`` is None or ``{"scale", "ground_ratio", "valid"}`` (N,).
    """
    meta = weights["meta"]
    pose_net, shared = _pose_net(weights)
    depth_net = DepthNet(meta["num_layers"], meta["dcp"])
    need_depth = dgc_cfg is not None or shared
    variables = jax.tree_util.tree_map(
        jnp.asarray, {"depth": weights["depth"], "pose": weights["pose"]}
    )

    def depth_and_features(v, x):
        disps, feats = depth_forward(depth_net, v, x)
        return disp_to_depth(disps[0], min_depth, max_depth)[1][..., 0], feats[-1]

    @jax.jit
    def forward(v, x0, x1):
        if shared:
            d0, f0 = depth_and_features(v["depth"], x0)
            _, f1 = depth_and_features(v["depth"], x1)
            inputs = [f0, f1]
        else:
            d0 = depth_and_features(v["depth"], x0)[0] if need_depth else None
            inputs = jnp.concatenate([x0, x1], axis=-1)
        aa, t = pose_net.apply(v["pose"], inputs, train=False)
        return transformation_from_parameters(aa[:, 0], t[:, 0]), d0

    n = len(dataset)
    poses, dgc_parts = [], []
    for start in range(0, n, batch_size):
        samples = [dataset[i] for i in range(start, min(start + batch_size, n))]
        x = np.stack([s["color_0"] for s in samples]).astype(np.float32)  # (b, 2, H, W, 3)
        K = np.stack([s["K_0"] for s in samples]).astype(np.float32)
        m = len(samples)
        if n > batch_size:  # one compiled batch size
            x, K = pad_batch(batch_size, x, K)
        T, depth = forward(variables, jnp.asarray(x[:, 0]), jnp.asarray(x[:, 1]))
        poses.append(np.asarray(T, np.float64)[:m])
        if dgc_cfg is not None:
            dgc_parts.append(
                dgc_batch(
                    depth,
                    K,
                    m,
                    dgc_cfg["cam_height"],
                    s_max_deg=dgc_cfg["s_max_deg"],
                    min_ground_ratio=dgc_cfg["min_ground_ratio"],
                )
            )
    poses = np.concatenate(poses)
    if dgc_cfg is None:
        return poses, None
    scale, ratio, valid = (np.concatenate(parts) for parts in zip(*dgc_parts))
    return poses, {
        "scale": scale.astype(np.float64),
        "ground_ratio": ratio.astype(np.float64),
        "valid": valid.astype(bool),
    }
