"""PyTorch's initialisers, so a ``--weights_init scratch`` run starts where the reference's does.

The reference builds its decoders from ``nn.Conv2d`` with torch's default initialisation and its
encoders from torchvision's ResNet, which re-initialises every convolution. With
``fan_in = k_h·k_w·C_in`` and ``fan_out = k_h·k_w·C_out`` (flax HWIO kernels):

* ``nn.Conv2d`` default, ``kaiming_uniform_(a=√5)``: W ~ U(−1/√fan_in, 1/√fan_in)
  (variance 1/(3·fan_in)), and bias b ~ U(−1/√fan_in, 1/√fan_in);
* torchvision ResNet, ``kaiming_normal_(mode="fan_out", nonlinearity="relu")``:
  W ~ N(0, 2/fan_out), no bias; BatchNorm γ = 1, β = 0 (flax's defaults).

Flax's own defaults (LeCun normal, zero bias) differ by √3 in the decoder's weight scale and by
√2 in the encoder's, which changes how far each Adam step moves a from-scratch network.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import linen as nn

__all__ = ["torch_conv_kernel", "torch_conv_bias", "resnet_conv_kernel"]

torch_conv_kernel = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
"""``nn.Conv2d``'s default weight: U(±1/√fan_in) (variance scaling 1/3, fan_in, uniform)."""

resnet_conv_kernel = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
"""torchvision ResNet convolutions: N(0, 2/fan_out)."""


def torch_conv_bias(fan_in: int):
    """``nn.Conv2d``'s default bias for a convolution of ``fan_in`` inputs: U(±1/√fan_in)."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init
