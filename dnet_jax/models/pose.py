"""Pose networks (Monodepth2's three variants) predicting axis-angle + translation per frame pair.

PoseDecoder, for F = ``num_frames_to_predict_for`` and the last encoder features of N frames:

    s_k = ReLU(conv1x1_256(f4_k))                       k = 1..N  (shared squeeze)
    y   = conv1x1_{6F}(ReLU(conv3x3_256(ReLU(conv3x3_256(concat_k s_k)))))
    p   = 0.01 · mean_{H,W}(y)  reshaped (B, F, 6);  axisangle = p[..., :3], translation = p[..., 3:]

PoseCNN: seven stride-2 ReLU convs, a 1x1 conv to 6(N − 1), spatial mean, × 0.01. PoseNet wraps
``separate_resnet`` | ``shared`` | ``posecnn``, each giving (B, F, 3) twice. See docs/models.md.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from dnet_jax.models.resnet import ResnetEncoder, conv_kxk
from dnet_jax.models.torch_init import torch_conv_bias, torch_conv_kernel
from dnet_jax.ops.conv import XLA, ConvBackend

__all__ = ["PoseDecoder", "PoseCNN", "PoseNet", "num_pose_frames", "POSE_MODEL_TYPES"]

POSE_MODEL_TYPES = ("separate_resnet", "shared", "posecnn")
POSECNN_CHANNELS = (16, 32, 64, 128, 256, 256, 256)
POSECNN_KERNELS = (7, 5, 3, 3, 3, 3, 3)


def num_pose_frames(pose_model_input: str, frame_ids: Sequence[int] = (0, -1, 1)) -> int:
    """N frames the pose net sees at once: 2 for ``pairs``, len(frame_ids) for ``all``."""
    if pose_model_input == "pairs":
        return 2
    if pose_model_input == "all":
        return len([f for f in frame_ids if f != "s"])
    raise ValueError(f"pose_model_input={pose_model_input!r}; expected 'pairs' or 'all'")


def _split_pose(y: jnp.ndarray, frames: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(B, h, w, 6F) → 0.01·mean over h,w → axisangle (B,F,3), translation (B,F,3)."""
    p = 0.01 * jnp.mean(y, axis=(1, 2)).reshape(y.shape[0], frames, 6)
    return p[..., :3], p[..., 3:]


def _torch_conv(
    features: int,
    k: int,
    c_in: int,
    stride: int = 1,
    name: str | None = None,
    conv: ConvBackend = XLA,
) -> nn.Conv:
    """``nn.Conv2d(c_in, features, k, stride, padding=k // 2)`` with torch's default initialisation."""
    init = dict(kernel_init=torch_conv_kernel, bias_init=torch_conv_bias(k * k * c_in))
    return conv_kxk(features, k, stride, name, conv, **init)


class PoseDecoder(nn.Module):
    """``__call__(last_features: list over N inputs of (B,h,w,C)) -> (axisangle, translation)``."""

    num_input_features: int
    num_frames_to_predict_for: int | None = None
    conv: ConvBackend = XLA

    @nn.compact
    def __call__(self, last_features: Sequence[jnp.ndarray]):
        if len(last_features) != self.num_input_features:
            raise ValueError(
                f"PoseDecoder(num_input_features={self.num_input_features}) got "
                f"{len(last_features)} feature maps"
            )
        frames = self.num_frames_to_predict_for or self.num_input_features - 1
        squeeze = _torch_conv(256, 1, last_features[0].shape[-1], name="squeeze", conv=self.conv)
        x = jnp.concatenate([nn.relu(squeeze(f)) for f in last_features], axis=-1)
        x = nn.relu(_torch_conv(256, 3, x.shape[-1], name="pose_0", conv=self.conv)(x))
        x = nn.relu(_torch_conv(256, 3, 256, name="pose_1", conv=self.conv)(x))
        x = _torch_conv(6 * frames, 1, 256, name="pose_2", conv=self.conv)(x)
        return _split_pose(x, frames)


class PoseCNN(nn.Module):
    """``__call__(images (B,H,W,3N)) -> (axisangle, translation)`` each (B, N−1, 3)."""

    num_input_frames: int
    conv: ConvBackend = XLA

    @nn.compact
    def __call__(self, x):
        for i, (c, k) in enumerate(zip(POSECNN_CHANNELS, POSECNN_KERNELS)):
            x = nn.relu(_torch_conv(c, k, x.shape[-1], 2, f"conv_{i}", self.conv)(x))
        x = _torch_conv(
            6 * (self.num_input_frames - 1), 1, x.shape[-1], name="pose_conv", conv=self.conv
        )(x)
        return _split_pose(x, self.num_input_frames - 1)


class PoseNet(nn.Module):
    """Pose network of type ``pose_model_type`` over ``num_input_frames`` frames (see module doc)."""

    pose_model_type: str = "separate_resnet"
    num_layers: int = 18
    num_input_frames: int = 2
    num_frames_to_predict_for: int | None = None
    conv: ConvBackend = XLA

    def frames_out(self) -> int:
        """F: 2 for separate_resnet (Monodepth2 convention), N − 1 otherwise, unless given."""
        if self.num_frames_to_predict_for is not None:
            return self.num_frames_to_predict_for
        return 2 if self.pose_model_type == "separate_resnet" else self.num_input_frames - 1

    @nn.compact
    def __call__(self, inputs, train: bool = False):
        t = self.pose_model_type
        if t == "separate_resnet":
            feats = ResnetEncoder(
                self.num_layers, self.num_input_frames, self.conv, name="encoder"
            )(inputs, train)
            return PoseDecoder(1, self.frames_out(), self.conv, name="decoder")([feats[-1]])
        if t == "shared":
            last = [f[-1] if isinstance(f, (list, tuple)) else f for f in inputs]
            return PoseDecoder(self.num_input_frames, self.frames_out(), self.conv, name="decoder")(
                last
            )
        if t == "posecnn":
            if self.frames_out() != self.num_input_frames - 1:
                raise ValueError(
                    "posecnn predicts num_input_frames - 1 poses; "
                    f"num_frames_to_predict_for={self.num_frames_to_predict_for} is invalid"
                )
            return PoseCNN(self.num_input_frames, self.conv, name="posecnn")(inputs)
        raise ValueError(f"pose_model_type={t!r}; expected one of {POSE_MODEL_TYPES}")
