"""DNet networks (flax.linen, NHWC): ResNet encoder, DCP / baseline depth decoder, pose networks.

``DepthNet(num_layers, dcp)(image (B,H,W,3) in [0,1], train) -> (disps, features)`` with
``disps = (disp_0..disp_3)``, disp_s (B, H/2^s, W/2^s, 1) sigmoid, and the 5 encoder features.
Submodules are named ``encoder`` and ``decoder``, so variables are
``{'params': {'encoder': …, 'decoder': …}, 'batch_stats': {'encoder': …}}``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.geometry import disp_to_depth
from dnet_jax.models.depth_decoder import DepthDecoder
from dnet_jax.models.pose import PoseCNN, PoseDecoder, PoseNet, num_pose_frames
from dnet_jax.models.resnet import ResnetEncoder, num_ch_enc
from dnet_jax.ops.conv import XLA, ConvBackend

__all__ = [
    "DepthNet",
    "DepthDecoder",
    "ResnetEncoder",
    "num_ch_enc",
    "PoseDecoder",
    "PoseCNN",
    "PoseNet",
    "num_pose_frames",
    "depth_forward",
    "relative_depth",
    "random_depth_variables",
    "random_variables",
    "PRECISIONS",
    "cast_params",
]

PRECISIONS = {"f32": jnp.float32, "bf16": jnp.bfloat16}  # --precision: the compute dtype


class DepthNet(nn.Module):
    """ResnetEncoder(num_layers) followed by DepthDecoder(num_ch_enc(num_layers), dcp), their
    convolutions computed by ``conv``."""

    num_layers: int = 18
    dcp: bool = True
    conv: ConvBackend = XLA

    @nn.compact
    def __call__(self, image, train: bool = False):
        features = ResnetEncoder(self.num_layers, 1, self.conv, name="encoder")(image, train)
        disps = DepthDecoder(num_ch_enc(self.num_layers), self.dcp, self.conv, name="decoder")(
            features
        )
        return disps, features


def cast_params(variables: dict, dtype) -> dict:
    """``variables`` with its 'params' in ``dtype`` (the compute dtype of mixed precision); the
    other collections (BatchNorm statistics) unchanged. Casting once, outside a jitted forward
    pass, saves the pass reading every float32 weight (27 M for ResNet-18 DCP)."""
    if dtype == jnp.float32:
        return variables
    cast = lambda a: a.astype(dtype)  # noqa: E731
    return {**variables, "params": jax.tree_util.tree_map(cast, variables["params"])}


def depth_forward(net: DepthNet, variables: dict, image, dtype=jnp.float32):
    """The depth network's inference pass (eval-mode BatchNorm), the one every consumer calls.

    image (B, H, W, 3) in [0, 1] → (disps, features): disps = (disp_0..disp_3), disp_s
    (B, H/2^s, W/2^s, 1) float32 sigmoid outputs, features the 5 encoder maps. ``variables`` =
    {'params': {'encoder', 'decoder'}, 'batch_stats': {'encoder'}}; ``dtype`` (bf16 for mixed
    precision) casts the parameters and the image, BatchNorm statistics stay float32.
    """
    variables, image = cast_params(variables, dtype), image.astype(dtype)
    disps, features = net.apply(variables, image, train=False)
    return tuple(d.astype(jnp.float32) for d in disps), features


def relative_depth(
    net: DepthNet,
    variables: dict,
    image,
    dtype=jnp.float32,
    min_depth: float = 0.1,
    max_depth: float = 100.0,
):
    """disp_0 and D_rel = 1 / (1/max + (1/min − 1/max)·disp_0) of :func:`depth_forward`; image
    (B, H, W, 3) → two (B, H, W, 1) float32. What the inference and evaluation paths both run."""
    disps, _ = depth_forward(net, variables, image, dtype)
    return disps[0], disp_to_depth(disps[0], min_depth, max_depth)[1]


def random_variables(module: nn.Module, example, rng: np.random.Generator) -> dict:
    """Random variables of ``module`` (applied to ``example``) without an ``init`` compile:
    kernels He-normal, N(0, 2 / fan_in) with fan_in = k·k·C_in; BatchNorm scale and running
    variance 1; biases and means 0 (numpy float32, filled from the abstract shapes)."""
    abstract = jax.eval_shape(module.init, jax.random.PRNGKey(0), example)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "var" in name or "scale" in name:
            return np.ones(leaf.shape, np.float32)
        if "kernel" in name:
            std = np.sqrt(2.0 / np.prod(leaf.shape[:-1]))
            return (rng.standard_normal(leaf.shape) * std).astype(np.float32)
        return np.zeros(leaf.shape, np.float32)

    return jax.tree_util.tree_map_with_path(fill, abstract)


def random_depth_variables(num_layers: int = 18, dcp: bool = True, seed: int = 0) -> dict:
    """:func:`random_variables` of ``DepthNet(num_layers, dcp)``."""
    example = jnp.zeros((1, 64, 64, 3))
    return random_variables(DepthNet(num_layers, dcp), example, np.random.default_rng(seed))
