"""ResNet encoder (He et al. 2016, torchvision layout) returning Monodepth2's five feature maps.

Input ``x``: (B, H, W, 3·n) in [0, 1], n = ``num_input_images``, normalised as (x − 0.45) / 0.225:

    f0 = ReLU(BN(conv7x7/2(x)))                         (B, H/2,  W/2,  64)
    f1 = layer1(maxpool3x3/2(f0))                       (B, H/4,  W/4,  c1)
    f2 = layer2(f1), f3 = layer3(f2), f4 = layer4(f3)   strides 8, 16, 32

with (c0..c4) = :func:`num_ch_enc`. Paddings, BatchNorm and the Flax names (torch's):
docs/models.md.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from dnet_jax.models.batch_norm import BatchNorm
from dnet_jax.ops.conv import XLA, ConvBackend
from dnet_jax.ops.max_pool import max_pool_3x3_s2
from dnet_jax.models.torch_init import resnet_conv_kernel

__all__ = ["ResnetEncoder", "num_ch_enc", "BLOCKS", "BOTTLENECK"]

# Blocks per stage (layer1..layer4) for each supported depth.
BLOCKS = {
    18: (2, 2, 2, 2),
    34: (3, 4, 6, 3),
    50: (3, 4, 6, 3),
    101: (3, 4, 23, 3),
    152: (3, 8, 36, 3),
}
BOTTLENECK = {18: False, 34: False, 50: True, 101: True, 152: True}
IMAGE_MEAN, IMAGE_STD = 0.45, 0.225


def num_ch_enc(num_layers: int) -> tuple[int, ...]:
    """Channels of the five encoder features: (64, 64, 128, 256, 512), ×4 after f0 for ResNet-50+."""
    _check_layers(num_layers)
    mult = 4 if BOTTLENECK[num_layers] else 1
    return (64,) + tuple(c * mult for c in (64, 128, 256, 512))


def _check_layers(num_layers: int) -> None:
    if num_layers not in BLOCKS:
        raise ValueError(
            f"num_layers={num_layers} is not a valid ResNet depth; choose one of {sorted(BLOCKS)}"
        )


def conv_kxk(
    features: int,
    k: int,
    stride: int = 1,
    name: str | None = None,
    conv: ConvBackend = XLA,
    **init,
) -> nn.Conv:
    """torch's ``Conv2d(·, features, k, stride, padding=k // 2)``: a k×k convolution, zero-padded
    by k // 2 (NHWC), computed by ``conv``. ``init``: nn.Conv's initialisers (default: ResNet's,
    no bias)."""
    init = init or dict(use_bias=False, kernel_init=resnet_conv_kernel)
    p = k // 2
    return nn.Conv(features, (k, k), strides=(stride, stride), padding=((p, p), (p, p)),
                   conv_general_dilated=conv.conv_general_dilated, name=name, **init)  # fmt: skip


def _bn(train: bool, name: str) -> BatchNorm:
    return BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


def _shortcut(x, out: int, stride: int, train: bool, conv: ConvBackend):
    """The residual branch: x, or BN(conv1x1/stride(x)) when the shape changes."""
    if stride == 1 and x.shape[-1] == out:
        return x
    return _bn(train, "downsample_bn")(conv_kxk(out, 1, stride, "downsample_conv", conv)(x))


class ResidualBlock(nn.Module):
    """torchvision's residual block, y = ReLU(F(x) + shortcut(x)), shortcut(x) = x or
    BN(conv1x1/s(x)) when the shape changes. Basic: F = BN(conv3x3(ReLU(BN(conv3x3/s(x))))).
    Bottleneck (v1.5, stride on the 3x3): 1x1 → 3x3/s → 1x1 with 4·planes output channels."""

    planes: int
    stride: int = 1
    bottleneck: bool = False
    conv: ConvBackend = XLA

    @nn.compact
    def __call__(self, x, train: bool):
        if self.bottleneck:
            layers = ((1, self.planes, 1), (3, self.planes, self.stride), (1, 4 * self.planes, 1))
        else:
            layers = ((3, self.planes, self.stride), (3, self.planes, 1))
        y = x
        for i, (k, c, s) in enumerate(layers, 1):
            y = _bn(train, f"bn{i}")(conv_kxk(c, k, s, f"conv{i}", self.conv)(y))
            y = nn.relu(y) if i < len(layers) else y
        return nn.relu(y + _shortcut(x, layers[-1][1], self.stride, train, self.conv))


class ResnetEncoder(nn.Module):
    """ResNet-{18,34,50,101,152} feature pyramid for depth (n=1) or pose (n frames) input.

    ``__call__(x: (B,H,W,3n), train) -> [f0, f1, f2, f3, f4]`` (see module docstring);
    ``conv``: the library that computes the convolutions.
    """

    num_layers: int = 18
    num_input_images: int = 1
    conv: ConvBackend = XLA

    @nn.compact
    def __call__(self, x, train: bool = False) -> list[jnp.ndarray]:
        _check_layers(self.num_layers)
        if x.shape[-1] != 3 * self.num_input_images:
            raise ValueError(
                f"ResnetEncoder(num_input_images={self.num_input_images}) expects "
                f"{3 * self.num_input_images} input channels, got input shape {x.shape}"
            )
        bottleneck = BOTTLENECK[self.num_layers]
        x = (x - IMAGE_MEAN) / IMAGE_STD
        x = nn.relu(_bn(train, "bn1")(conv_kxk(64, 7, 2, "conv1", self.conv)(x)))
        features = [x]
        x = max_pool_3x3_s2(x)
        for stage, (n_blocks, planes) in enumerate(
            zip(BLOCKS[self.num_layers], (64, 128, 256, 512))
        ):
            for b in range(n_blocks):
                stride = 2 if (stage > 0 and b == 0) else 1
                block = ResidualBlock(
                    planes, stride, bottleneck, self.conv, name=f"layer{stage + 1}_{b}"
                )
                x = block(x, train)
            features.append(x)
        return features
