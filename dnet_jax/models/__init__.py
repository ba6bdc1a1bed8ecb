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

from dnet_jax.models.depth_decoder import DepthDecoder
from dnet_jax.models.pose import PoseCNN, PoseDecoder, PoseNet, num_pose_frames
from dnet_jax.models.resnet import ResnetEncoder, num_ch_enc

__all__ = [
    "DepthNet",
    "DepthDecoder",
    "ResnetEncoder",
    "num_ch_enc",
    "PoseDecoder",
    "PoseCNN",
    "PoseNet",
    "num_pose_frames",
    "DepthNet",
    "depth_forward",
]


class DepthNet(nn.Module):
    """ResnetEncoder(num_layers) followed by DepthDecoder(num_ch_enc(num_layers), dcp)."""

    num_layers: int = 18
    dcp: bool = True

    @nn.compact
    def __call__(self, image, train: bool = False):
        features = ResnetEncoder(self.num_layers, 1, name="encoder")(image, train)
        disps = DepthDecoder(num_ch_enc(self.num_layers), self.dcp, name="decoder")(features)
        return disps, features


def depth_forward(net: DepthNet, variables: dict, image, dtype=jnp.float32):
    """The depth network's inference pass (eval-mode BatchNorm), the one every consumer calls.

    image (B, H, W, 3) in [0, 1] → (disps, features): disps = (disp_0..disp_3), disp_s
    (B, H/2^s, W/2^s, 1) float32 sigmoid outputs, features the 5 encoder maps. ``variables`` =
    {'params': {'encoder', 'decoder'}, 'batch_stats': {'encoder'}}; ``dtype`` (bf16 for mixed
    precision) casts the parameters and the image, BatchNorm statistics stay float32.
    """
    if dtype != jnp.float32:
        cast = lambda a: a.astype(dtype)  # noqa: E731
        variables = {**variables, "params": jax.tree_util.tree_map(cast, variables["params"])}
        image = image.astype(dtype)
    disps, features = net.apply(variables, image, train=False)
    return tuple(d.astype(jnp.float32) for d in disps), features
