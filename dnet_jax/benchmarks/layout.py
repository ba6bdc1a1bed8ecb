"""``layout``: the shipped decoder (``models.depth_decoder.ReflectConv3x3``) against its literal
form (materialised up2, skip concatenation, reflection pad, VALID convolution), same weights:
latency of both, max |Δdisp|, and HLO censuses of both decoders and of the photometric-loss +
warping path (forward + backward)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dnet_jax import losses
from dnet_jax.benchmarks.depth_inference import depth_model, depth_variables, encoder_features
from dnet_jax.benchmarks.timing import timed
from dnet_jax.benchmarks.train_step import synthetic_batch
from dnet_jax.benchmarks.xla_analysis import hlo_census
from dnet_jax.config import Config
from dnet_jax.layers import reflect_pad1
from dnet_jax.training.step import loss_config


def up2(x):
    """Nearest ×2 of (B, H, W, C) by repeat (materialised)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def naive_decoder(dec_params: dict, feats, dcp: bool = True):
    """The DCP / baseline decoder in its literal form (the layout "before"), same parameters.

    conv_s(x) = conv3x3_VALID(reflect_pad1(x)) + b; trunk x_i = elu(conv(concat(up2(elu(conv(x))),
    f_{i−1}))); DCP c_s = concat(up2(c_{s+1}), r_s), disp_s = σ(conv(c_s)) (see depth_decoder).
    """

    def conv(name, x):
        p = dec_params[name]
        k = p["kernel"].astype(x.dtype)
        y = lax.conv_general_dilated(
            reflect_pad1(x), k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        return y + p["bias"].astype(x.dtype)

    x, trunk = feats[-1], {}
    for i in range(4, -1, -1):
        x = up2(jax.nn.elu(conv(f"upconv_{i}_0", x)))
        if i > 0:
            x = jnp.concatenate([x, feats[i - 1]], axis=-1)
        x = jax.nn.elu(conv(f"upconv_{i}_1", x))
        trunk[i] = x
    disps, stack = {}, None
    for s in (3, 2, 1, 0):
        if dcp:
            r = conv(f"dcpconv_{s}", trunk[s])
            stack = r if stack is None else jnp.concatenate([up2(stack), r], axis=-1)
            disps[s] = jax.nn.sigmoid(conv(f"dispconv_{s}", stack))
        else:
            disps[s] = jax.nn.sigmoid(conv(f"dispconv_{s}", trunk[s]))
    return tuple(disps[s].astype(jnp.float32) for s in range(4))


def layout_comparison(height: int, width: int, repeats: int) -> dict:
    """Shipped decoder vs the naive form, batch 1, same weights: latency, agreement, HLO census."""
    nets, variables = depth_model()
    variables = jax.device_put(variables)
    x = jnp.asarray(np.random.default_rng(1).uniform(size=(1, height, width, 3)), jnp.float32)
    enc = jax.jit(lambda v, x: encoder_features(nets.depth_net, depth_variables(v), x))
    feats = jax.block_until_ready(enc(variables, x))
    dec_p = variables["params"]["depth"]["decoder"]
    shipped = (
        jax.jit(lambda p, f: nets.decoder.apply({"params": p}, f)).lower(dec_p, feats).compile()
    )
    naive = jax.jit(naive_decoder).lower(dec_p, feats).compile()
    full_new = jax.jit(lambda v, x: nets.depth(v, x)).lower(variables, x).compile()
    full_old = (
        jax.jit(lambda v, x: naive_decoder(v["params"]["depth"]["decoder"], enc(v, x)))
        .lower(variables, x)
        .compile()
    )
    a, b = shipped(dec_p, feats), naive(dec_p, feats)
    diff = max(float(jnp.max(jnp.abs(p - q))) for p, q in zip(a, b))
    return {
        "height": height,
        "width": width,
        "batch": 1,
        "decoder_naive": timed(lambda: naive(dec_p, feats), repeats),
        "decoder_shipped": timed(lambda: shipped(dec_p, feats), repeats),
        "depth_net_naive_decoder": timed(lambda: full_old(variables, x), repeats),
        "depth_net_shipped": timed(lambda: full_new(variables, x), repeats),
        "max_abs_disp_diff": diff,
        "hlo_decoder_naive": hlo_census(naive.as_text()),
        "hlo_decoder_shipped": hlo_census(shipped.as_text()),
    }


def loss_path_census(height: int, width: int, batch: int) -> dict:
    """HLO census of the photometric loss + warping path alone (value and grad w.r.t. disps, poses)."""
    host = synthetic_batch(batch, height, width)
    cfg = loss_config(Config(height=height, width=width))
    disps = [jnp.full((batch, height >> s, width >> s, 1), 0.1, jnp.float32) for s in range(4)]
    poses = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (batch, 2, 4, 4))
    colors = [jnp.asarray(host[f"color_{s}"]) for s in range(4)]
    Ks = [jnp.asarray(host[f"K_{s}"]) for s in range(4)]
    f = jax.jit(
        jax.value_and_grad(
            lambda d, p: losses.total_loss(d, colors, p, Ks, jax.random.PRNGKey(0), cfg)[0],
            argnums=(0, 1),
        )
    )
    compiled = f.lower(disps, poses).compile()
    return {"height": height, "width": width, "batch": batch, "hlo": hlo_census(compiled.as_text())}
