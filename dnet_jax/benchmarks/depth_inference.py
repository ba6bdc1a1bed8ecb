"""``depth_inference``: latency and achieved GFLOP/s of the depth network (ResNet-18 + DCP, all
four disparities, eval mode) per batch size, and the random-weight model every section uses."""

from __future__ import annotations

import statistics

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax.benchmarks.timing import compile_timed, timed
from dnet_jax.benchmarks.xla_analysis import flops_of
from dnet_jax.config import Config
from dnet_jax.models import DepthNet, cast_params, depth_forward
from dnet_jax.models.networks import Networks
from dnet_jax.ops.conv import XLA, ConvBackend


def scratch_config(**fields) -> Config:
    """``Config(weights_init="scratch", **fields)``: random weights, no download."""
    return Config(weights_init="scratch", **fields)


def depth_model(num_layers: int = 18, precision: str = "f32", conv: ConvBackend = XLA):
    """``(nets, variables)``: random-weight depth network of a scratch config, its convolutions
    computed by ``conv``."""
    nets = Networks(scratch_config(num_layers=num_layers, precision=precision).model, conv)
    return nets, jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))


def depth_variables(variables: dict) -> dict:
    """The DepthNet variables ``{'params', 'batch_stats'}`` of a ``Networks.init`` pytree."""
    return {k: variables[k]["depth"] for k in ("params", "batch_stats")}


def encoder_features(net: DepthNet, variables: dict, image):
    """The 5 encoder maps of ``depth_forward`` (under jit the unused decoder is compiled away)."""
    return depth_forward(net, variables, image)[1]


def depth_inference(
    height: int,
    width: int,
    batches,
    repeats: int,
    peak_gflops: float,
    precision: str = "f32",
    peer_round=None,
    rounds: int = 0,
    conv: ConvBackend = XLA,
) -> dict:
    """Latency and achieved GFLOP/s of ``Networks.depth`` (eval mode) per batch size.

    achieved_gflops = flops · B / t with XLA's flop count of the compiled batch-B program (with
    the oneDNN backend, of the same program with XLA's convolutions, lowered). The
    weights are cast to the compute dtype before timing, as :class:`Predictor` holds them.
    With ``peer_round`` (a call returning the peer's ``{"<precision>/<B>": {"median_ms"}}``,
    measured in its own process), ``rounds`` rounds then alternate the peer's forward passes and
    ours (``alternated``): per round and batch the speedup is the peer's median over ours, and
    ``speedup_median`` their median, so that both sides see every stretch of the machine's load.
    """
    nets, variables = depth_model(precision=precision, conv=conv)
    # the weights in the compute dtype once, as the Predictor holds them
    variables = jax.device_put(cast_params(variables, nets.compute_dtype))

    fwd = jax.jit(nets.depth)
    rng = np.random.default_rng(0)
    out = {
        "height": height,
        "width": width,
        "precision": precision,
        "model": "ResNet-18 DCP",
        "conv_backend": conv.name,
        "batches": {},
    }
    runs = {}
    for b in batches:
        x = jnp.asarray(rng.uniform(size=(b, height, width, 3)), jnp.float32)
        compiled, compile_s = compile_timed(fwd, variables, x)
        flops = flops_of(compiled)
        if conv.onednn:  # XLA counts no flops in a custom call: count its own convolutions
            xla_nets = Networks(nets.model)
            flops = flops_of(jax.jit(xla_nets.depth).lower(variables, x))
        runs[b] = (lambda c=compiled, x=x: c(variables, x)), max(3, repeats // max(1, b // 2))
        t = timed(*runs[b])
        rec = {
            **t,
            "compile_s": round(compile_s, 2),
            "ms_per_image": round(t["median_ms"] / b, 3),
            "images_per_s": round(b * 1e3 / t["median_ms"], 2),
            "flops_per_image": flops / b,
            "achieved_gflops": round(flops / t["median_ms"] / 1e6, 1),
        }
        if peak_gflops:
            rec["fraction_of_peak"] = round(rec["achieved_gflops"] / peak_gflops, 3)
        out["batches"][str(b)] = rec
    if peer_round is not None and rounds > 0:
        out["alternated"] = alternated_with_peer_inference(runs, precision, peer_round, rounds)
    return out


def alternated_with_peer_inference(runs: dict, precision: str, peer_round, rounds: int) -> dict:
    """Rounds of ``peer_round()`` then each batch's ``timed(*runs[B])``; speedup = theirs / ours."""
    out = []
    for _ in range(rounds):
        theirs = peer_round()
        rec = {"peer_median_ms": {}, "median_ms": {}, "speedup": {}}
        for b, run in runs.items():
            ours = timed(*run)["median_ms"]
            peer = theirs[f"{precision}/{b}"]["median_ms"]
            rec["peer_median_ms"][str(b)], rec["median_ms"][str(b)] = peer, ours
            rec["speedup"][str(b)] = round(peer / ours, 3)
        out.append(rec)
    med = {str(b): round(statistics.median(r["speedup"][str(b)] for r in out), 3) for b in runs}
    return {"rounds": out, "speedup_median": med}
