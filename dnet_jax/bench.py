"""``python -m dnet_jax.bench [--quick]``: speed as a measured property; prints ONE JSON object.

Every time is the median of ``repeats`` calls of an already compiled executable after warm-up
calls, inputs on the device and the result blocked on. Sections (keys of the JSON object):

* ``machine``: backend, device kind, jax version, CPU model, cores, load average before/after.
* ``matmul_peak``: an f32 (n×n)@(n×n) rate, 2n³ / t, measured in this run (best and median).
* ``depth_inference``: the depth network (ResNet-18 + DCP, all four disparities) at H×W for each
  batch size: latency, ms/image, images/s; ``flops_per_image`` from XLA's cost analysis of the
  compiled batch-1 program and ``achieved_gflops`` = flops·B / t, with ``fraction_of_peak``.
* ``layout``: the same network with a *naive* decoder (materialised up2, skip concatenation,
  reflection pad, VALID convolution: the literal reference form) against the shipped decoder
  (``models.depth_decoder.ReflectConv3x3``), same weights, in this run: latency of both, max
  |Δdisp|, and an HLO census (transpose / pad / concatenate / copy / … counts) of both decoders,
  of the photometric-loss + warping path (forward + backward) and of the whole train step.
* ``dgc``: ``dgc.dgc_scale`` on a synthetic road scene at 375×1242 and 192×640.
* ``train_step``: samples/s of one jitted optimisation step (forward, loss, backward, Adam) on a
  cached batch, with and without the DGC loss (``dgc_loss_weight``), and the compiled memory
  analysis (arguments, outputs, temporaries, peak) of each.
* ``input_pipeline``: samples/s of ``data.pipeline.Loader`` over KITTI-layout jpgs at KITTI's native
  375×1242 (a cached synthetic drive) with the worker count used, and the train-step time fed by
  that loader against the cached-batch time (``loaded_over_cached``; the target is 1.10).

``--quick`` shrinks sizes and repeats (stated in ``config``) so it runs in a few minutes on a
2-core CPU. On a GPU the train batch defaults to 12 (4 on CPU) and inference adds batch 64.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

from dnet_jax.camera import intrinsics

# Targets on this project's 2-core CPU. No peer figure is printed: a PyTorch peer is measured
# only in the same run, by experiments/torch_peer (see the README's speed section).
TARGETS = {
    "depth_b1_192x640_ms": 93.0,
    "fraction_of_peak": 0.75,
    "dgc_375x1242_ms": 10.0,
    "loaded_over_cached": 1.10,
    "gpu_images_per_s_b64_bf16": 3000.0,
    "gpu_train_samples_per_s_b12": 220.0,
}
HLO_OPS = (
    "transpose",
    "pad",
    "concatenate",
    "copy",
    "reverse",
    "slice",
    "dynamic-slice",
    "dynamic-update-slice",
    "gather",
    "scatter",
    "sort",
    "convolution",
    "dot",
    "fusion",
)


# ----------------------------------------------------------------------------------------------
# Timing and machine


def timed(fn, repeats: int, warmup: int = 2) -> dict:
    """Wall time (ms) of ``fn()`` (blocked on) over ``repeats`` calls after ``warmup``: median, min,
    90th percentile, and the median process CPU time (all threads; on a shared machine
    ``cpu_ms / cores`` estimates the unloaded latency better than wall time)."""
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts, cs = [], []
    for _ in range(max(1, repeats)):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    ms = np.asarray(ts) * 1e3
    return {
        "median_ms": round(float(np.median(ms)), 3),
        "min_ms": round(float(ms.min()), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "cpu_ms": round(float(np.median(cs)) * 1e3, 3),
        "runs": len(ts),
    }


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    import jax

    d = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device_kind": d.device_kind,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average_before": [round(v, 2) for v in os.getloadavg()],
    }


def matmul_peak(n: int = 2048, repeats: int = 10) -> dict:
    """f32 (n×n)@(n×n) GFLOP/s = 2n³ / t; ``peak_gflops`` from the fastest call."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((n, n)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((n, n)), jnp.float32)
    f = jax.jit(jnp.matmul).lower(a, b).compile()
    t = timed(lambda: f(a, b), repeats)
    flops = 2.0 * n**3
    return {
        "n": n,
        "peak_gflops": round(flops / t["min_ms"] / 1e6, 1),
        "median_gflops": round(flops / t["median_ms"] / 1e6, 1),
        **t,
    }


def flops_of(compiled) -> float:
    """XLA's cost-analysis flop count of a compiled executable (nan when unavailable)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


def memory_of(compiled) -> dict:
    """``compiled.memory_analysis()`` in MiB.

    ``buffers_mib`` = arguments + outputs − aliased (donated) + temporaries: every buffer the
    executable holds at once in the worst case. ``xla_peak_mib`` is XLA's own ``peak_memory``
    (on CPU it reports only the arguments). ``peak_mib`` is the larger of the two.
    """
    m = compiled.memory_analysis()
    if m is None:
        return {}

    def mib(v):
        return round(v / 2**20, 2)

    fields = (
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "alias_size_in_bytes",
        "temp_size_in_bytes",
        "generated_code_size_in_bytes",
    )
    out = {f.replace("_size_in_bytes", "_mib"): mib(getattr(m, f, 0)) for f in fields}
    buffers = (
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        - m.alias_size_in_bytes
        + m.temp_size_in_bytes
    )
    xla_peak = getattr(m, "peak_memory_in_bytes", 0) or 0
    out.update(
        buffers_mib=mib(buffers), xla_peak_mib=mib(xla_peak), peak_mib=mib(max(buffers, xla_peak))
    )
    return out


def hlo_census(text: str) -> dict:
    """Counts of the ops in ``HLO_OPS`` in an HLO module's text.

    ``total`` counts every instruction; ``unfused`` only those outside fused computations (each
    one its own kernel: a standalone transpose / pad / concatenate / copy is a full pass over
    memory, while inside a loop fusion it is folded into the consumer's indexing).
    """
    total = {op: 0 for op in HLO_OPS}
    unfused = {op: 0 for op in HLO_OPS}
    pat = re.compile(
        r"=\s+[^=]*?\s("
        + "|".join(re.escape(o) for o in sorted(HLO_OPS, key=len, reverse=True))
        + r")\("
    )
    fused = False
    for line in text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            name = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
            fused = "fused" in name or "fusion" in name.split(".")[0]
            continue
        m = pat.search(line)
        if m:
            total[m.group(1)] += 1
            if not fused:
                unfused[m.group(1)] += 1
    return {
        "total": {k: v for k, v in total.items() if v},
        "unfused": {k: v for k, v in unfused.items() if v},
    }


# ----------------------------------------------------------------------------------------------
# Depth network


def depth_model(num_layers: int = 18, precision: str = "f32"):
    """``(nets, variables)``: random-weight depth network of a scratch config."""
    import jax
    from dnet_jax.config import Config
    from dnet_jax.models.networks import Networks

    cfg = Config(num_layers=num_layers, weights_init="scratch", precision=precision)
    nets = Networks(cfg)
    return nets, jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))


def depth_inference(
    height: int, width: int, batches, repeats: int, peak_gflops: float, precision: str = "f32"
) -> dict:
    """Latency and achieved GFLOP/s of ``Networks.depth`` (eval mode) per batch size."""
    import jax
    import jax.numpy as jnp

    nets, variables = depth_model(precision=precision)
    variables = jax.device_put(variables)
    fwd = jax.jit(lambda v, x: nets.depth(v, x))
    rng = np.random.default_rng(0)
    out = {
        "height": height,
        "width": width,
        "precision": precision,
        "model": "ResNet-18 DCP",
        "batches": {},
    }
    for b in batches:
        x = jnp.asarray(rng.uniform(size=(b, height, width, 3)), jnp.float32)
        t0 = time.perf_counter()
        compiled = fwd.lower(variables, x).compile()
        compile_s = time.perf_counter() - t0
        flops = flops_of(compiled)
        t = timed(lambda: compiled(variables, x), max(3, repeats // max(1, b // 2)))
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
    return out


def up2(x):
    """Nearest ×2 of (B, H, W, C) by repeat (materialised)."""
    import jax.numpy as jnp

    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def naive_decoder(dec_params: dict, feats, dcp: bool = True):
    """The DCP / baseline decoder in its literal form (the layout "before"), same parameters.

    conv_s(x) = conv3x3_VALID(reflect_pad1(x)) + b; trunk x_i = elu(conv(concat(up2(elu(conv(x))),
    f_{i−1}))); DCP c_s = concat(up2(c_{s+1}), r_s), disp_s = σ(conv(c_s)) (see depth_decoder).
    """
    import jax
    import jax.numpy as jnp
    from jax import lax

    from dnet_jax.layers import reflect_pad1  # imports jax: after main has set the XLA flags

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
    import jax
    import jax.numpy as jnp

    nets, variables = depth_model()
    variables = jax.device_put(variables)
    x = jnp.asarray(np.random.default_rng(1).uniform(size=(1, height, width, 3)), jnp.float32)
    enc = jax.jit(
        lambda v, x: nets.encoder.apply(
            {
                "params": v["params"]["depth"]["encoder"],
                "batch_stats": v["batch_stats"]["depth"]["encoder"],
            },
            x,
            train=False,
        )
    )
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


# ----------------------------------------------------------------------------------------------
# DGC


def road_depth(height: int, width: int, seed: int = 0, batch: int = 1):
    """KITTI-like K at (height, width) and ``batch`` noisy depth maps (B, H, W): ground 1.65 m
    below the camera, a wall at 40 m, multiplicative noise N(1, 0.005)."""
    K = intrinsics(height, width)
    v = np.arange(height, dtype=np.float64)[:, None] * np.ones((1, width))
    ray = (v - K[1, 2]) / K[1, 1]
    depth = np.minimum(np.where(ray > 0, 1.65 / np.maximum(ray, 1e-9), np.inf), 40.0)
    noise = np.random.default_rng(seed).normal(1.0, 0.005, (batch, height, width))
    return (depth[None] * noise).astype(np.float32), K


def dgc_latency(sizes, repeats: int, method: str = "paper") -> dict:
    """``dgc.dgc_scale(method=…)`` latency (batch 1) per size on ``road_depth`` (the recovered
    scale should be ≈ 1), and the scale each method recovers on a harder closed-form scene
    (``data.planar_scene``: pitch 2°, roll 1.5°, walls 3 m either side, 1 % depth noise)."""
    import jax
    from dnet_jax import dgc
    from dnet_jax.data import planar_scene

    out = {}
    for h, w in sizes:
        d, K = road_depth(h, w)
        d = jax.device_put(d)
        t0 = time.perf_counter()
        r = jax.block_until_ready(dgc.dgc_scale(d, K, 1.65, method=method))
        compile_s = time.perf_counter() - t0
        hard = planar_scene.render(K.astype(np.float64), (h, w), 1.65, 2.0, 1.5, (3.0, 3.0))
        hard_d = planar_scene.noisy(hard.depth, 0.01, 0).astype(np.float32)[None]
        rh = dgc.dgc_scale(hard_d, K, 1.65, method=method)
        rec = {
            "compile_s": round(compile_s, 2),
            **timed(lambda: dgc.dgc_scale(d, K, 1.65, method=method), repeats),
            "scale": round(float(r.scale[0]), 5),
            "ground_ratio": round(float(r.ground_ratio[0]), 4),
            "tilted_walls_noise": {
                "scale": round(float(rh.scale[0]), 5),
                "valid": bool(rh.valid[0]),
                "true_ground_ratio": round(hard.ground_ratio, 4),
            },
        }
        out[f"{h}x{w}"] = rec
    return out


def predict_throughput(height: int, width: int, batch: int, frames: int, repeats: int) -> dict:
    """``predict`` on a video: frames/s of ``video.predict_sequence`` (network, robust DGC, the
    scale filter, resizing and every output written) on a ``frames``-frame 375×1242 mp4, and
    the per-batch split of encoder, decoder (network − encoder) and DGC."""
    import tempfile

    import cv2
    import jax

    from dnet_jax import dgc

    from dnet_jax.inference import video
    from dnet_jax.camera import intrinsics
    from dnet_jax.inference.predictor import make_predictor
    from dnet_jax.models.resnet import ResnetEncoder

    _, variables = depth_model()
    depth_vars = {k: variables[k]["depth"] for k in ("params", "batch_stats")}
    pred = make_predictor({"depth": depth_vars, "meta": {"num_layers": 18, "dcp": True}})
    rng = np.random.default_rng(0)
    h0, w0 = 375, 1242
    base = cv2.resize(rng.integers(0, 255, (24, 80, 3), dtype=np.uint8), (w0, h0))
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in.mp4"
        vw = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w0, h0))
        for i in range(frames):
            vw.write(np.roll(base, 4 * i, axis=1))
        vw.release()
        cap = cv2.VideoCapture(str(src))
        rgb = []
        while True:
            ok, fr = cap.read()
            if not ok:
                break
            rgb.append(fr[..., ::-1].copy())
        items = [(f"f{i:04d}", im) for i, im in enumerate(rgb)]

        def depth_fn(x):
            o = pred(x)
            return o["disp"], o["depth"]

        def run(out):
            out.mkdir()
            return video.predict_sequence(
                items,
                depth_fn,
                intrinsics,
                out,
                height=height,
                width=width,
                batch_size=batch,
                dgc_method="robust",
                video_path=out / "out.mp4",
            )

        run(Path(tmp) / "warm")  # compiles
        t0 = time.perf_counter()
        run(Path(tmp) / "timed")
        wall = time.perf_counter() - t0
    x = jax.device_put(rng.uniform(size=(batch, height, width, 3)).astype(np.float32))
    v = pred.variables
    enc_vars = {"params": v["params"]["encoder"], "batch_stats": v["batch_stats"]["encoder"]}
    enc = jax.jit(lambda e, x: ResnetEncoder(18, 1).apply(e, x, False))
    net = jax.jit(lambda x: pred._relative_impl(v, x))
    K = np.stack([intrinsics(height, width)] * batch)
    depth = jax.block_until_ready(net(x)[1])
    t_enc = timed(lambda: enc(enc_vars, x), repeats)["median_ms"]
    t_net = timed(lambda: net(x), repeats)["median_ms"]
    t_dgc = timed(lambda: dgc.dgc_scale(depth, K, 1.65, method="robust"), repeats)["median_ms"]
    return {
        "input": f"{len(items)} frames of {h0}x{w0} mp4",
        "network": f"{height}x{width}, batch {batch}",
        "dgc_method": "robust",
        "frames_per_s": round(len(items) / wall, 2),
        "per_batch_ms": {
            "encoder": t_enc,
            "decoder": round(t_net - t_enc, 3),
            "dgc": t_dgc,
            "rest (resize, scale filter, writing)": round(
                wall * 1e3 * batch / len(items) - t_net - t_dgc, 1
            ),
        },
    }


# ----------------------------------------------------------------------------------------------
# Train step


def synthetic_batch(batch: int, height: int, width: int, frames: int = 3, seed: int = 0) -> dict:
    """A pipeline-shaped batch: smooth random frames, 4-scale pyramids, average KITTI K per scale."""
    import cv2

    rng = np.random.default_rng(seed)
    out = {}
    full = np.empty((batch, frames, height, width, 3), np.float32)
    for b in range(batch):
        for f in range(frames):
            full[b, f] = cv2.resize(
                rng.random((height // 8, width // 8, 3), np.float32), (width, height)
            )
    out["color_aug"] = full
    for s in range(4):
        h, w = height // 2**s, width // 2**s
        out[f"color_{s}"] = np.stack(
            [
                [
                    cv2.resize(full[b, f], (w, h), interpolation=cv2.INTER_AREA)
                    for f in range(frames)
                ]
                for b in range(batch)
            ]
        )
        K = intrinsics(h, w, homogeneous=True)
        out[f"K_{s}"] = np.broadcast_to(K, (batch, 4, 4)).copy()
    out["stereo_T"] = np.broadcast_to(np.eye(4, dtype=np.float32), (batch, 4, 4)).copy()
    return out


class TrainBench:
    """A compiled train step of a scratch config at (height, width, batch) and its state."""

    def __init__(
        self,
        height: int,
        width: int,
        batch: int,
        dgc_loss_weight: float = 0.0,
        precision: str = "f32",
    ):
        import jax
        from dnet_jax.config import Config
        from dnet_jax.models.networks import Networks
        from dnet_jax.training.state import create_state, make_optimizer
        from dnet_jax.training.step import compile_train_step, make_mesh, replicate

        self.cfg = Config(
            height=height,
            width=width,
            batch_size=batch,
            weights_init="scratch",
            dgc_loss_weight=dgc_loss_weight,
            precision=precision,
        )
        self.nets = Networks(self.cfg)
        self.tx = make_optimizer(self.cfg, 1000)
        devices = jax.devices()
        n = max(d for d in range(1, len(devices) + 1) if batch % d == 0)
        self.mesh = make_mesh(devices[:n])
        variables = jax.tree_util.tree_map(np.asarray, self.nets.init(jax.random.PRNGKey(0)))
        self.state = replicate(create_state(variables, self.tx, 0), self.mesh)
        self.fn = compile_train_step(self.nets, self.tx, self.mesh)
        self.key = jax.random.PRNGKey(1)
        self.compiled = None

    def shard(self, batch: dict) -> dict:
        from dnet_jax.training.step import shard_batch

        return shard_batch(batch, self.mesh)

    def compile(self, gb: dict) -> float:
        t0 = time.perf_counter()
        self.compiled = self.fn.lower(self.state, gb, self.key).compile()
        return time.perf_counter() - t0

    def step(self, gb: dict):
        self.state, self.metrics = self.compiled(self.state, gb, self.key)
        return self.metrics["loss"]


def train_step_bench(
    height: int,
    width: int,
    batch: int,
    repeats: int,
    dgc_weights=(0.0, 0.1),
    precision: str = "f32",
) -> tuple[dict, TrainBench]:
    """samples/s of the train step on a cached batch, per DGC loss weight, with memory analysis.

    Returns the result and the compiled bench of the first weight (reused by the pipeline section).
    """
    host = synthetic_batch(batch, height, width)
    out = {"height": height, "width": width, "batch": batch, "precision": precision, "runs": {}}
    first = None
    for w in dgc_weights:
        tb = TrainBench(height, width, batch, w, precision)
        gb = tb.shard(host)
        compile_s = tb.compile(gb)
        t = timed(lambda: tb.step(gb), repeats, warmup=2)
        rec = {
            **t,
            "compile_s": round(compile_s, 2),
            "samples_per_s": round(batch * 1e3 / t["median_ms"], 3),
            "memory": memory_of(tb.compiled),
            "loss": float(tb.step(gb)),
        }
        if "dgc_loss" in tb.metrics:  # 0 while the network sees no ground (e.g. at random init)
            rec["dgc_loss"] = float(tb.metrics["dgc_loss"])
        out["runs"][f"dgc_loss_weight={w:g}"] = rec
        if first is None:
            out["hlo_train_step"] = hlo_census(tb.compiled.as_text())
            first = tb
    return out, first


def loss_path_census(height: int, width: int, batch: int) -> dict:
    """HLO census of the photometric loss + warping path alone (value and grad w.r.t. disps, poses)."""
    import jax
    import jax.numpy as jnp
    from dnet_jax import losses
    from dnet_jax.config import Config
    from dnet_jax.training.step import loss_config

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


# ----------------------------------------------------------------------------------------------
# Input pipeline


def pipeline_dataset(height: int, width: int, cache: str, native=(375, 1242), frames: int = 8):
    """KITTIRAWDataset (training augmentation, frames 0 −1 1, 4 scales) over a cached synthetic drive
    rendered at KITTI's native ``native`` size as jpgs (so decoding and resizing cost what KITTI's do)."""
    from dnet_jax.data.kitti import KITTIRAWDataset
    from dnet_jax.data.splits import read_split
    from dnet_jax.data.synthetic import ensure_dataset

    root = ensure_dataset(cache, drives=2, frames=frames, height=native[0], width=native[1], seed=0)
    lines = read_split(Path(root) / "splits", "synthetic", "train")
    return KITTIRAWDataset(
        root,
        lines,
        height,
        width,
        frame_ids=(0, -1, 1),
        num_scales=4,
        is_train=True,
        img_ext=".jpg",
        load_depth=False,
        skip_bad=True,
    )


def loader_batches(ds, batch: int, workers: int):
    """Endless batches of a shuffled ``Loader`` over ``ds`` (epochs chained)."""
    from dnet_jax.data.pipeline import Loader

    loader = Loader(
        ds, batch, shuffle=True, seed=0, num_workers=workers, prefetch=max(2, workers // 2)
    )
    epoch = 0
    while True:
        loader.set_epoch(epoch)
        yield from loader
        epoch += 1


def loader_samples_per_s(ds, batch: int, workers: int, batches: int, warmup: int = 2) -> float:
    """Samples per second of the loader over ``batches`` batches after ``warmup`` batches."""
    it = loader_batches(ds, batch, workers)
    for _ in range(warmup):
        next(it)
    t = time.perf_counter()
    n = sum(len(next(it)["index"]) for _ in range(batches))
    return n / (time.perf_counter() - t)


def cpu_ms_per_sample(ds, n: int = 24) -> float:
    """Single-thread CPU milliseconds per sample (robust to other load on the machine)."""
    t = time.process_time()
    for i in range(n):
        ds.__getitem__(i % len(ds), np.random.default_rng(i))
    return 1000 * (time.process_time() - t) / n


def input_pipeline(
    ds, batch: int, workers: int, batches: int, train: TrainBench | None, steps: int
) -> dict:
    """Loader samples/s alone, and train-step time fed by the loader vs on a cached batch."""
    out = {
        "num_workers": workers,
        "batch": batch,
        "samples": len(ds),
        "batches": batches,
        "source": "synthetic KITTI-layout jpg 375x1242",
        "samples_per_s": round(loader_samples_per_s(ds, batch, workers, batches), 2),
        "cpu_ms_per_sample": round(cpu_ms_per_sample(ds, 8), 2),
    }
    if train is None:
        return out
    it = loader_batches(ds, batch, workers)
    cached = train.shard(next(it))
    if train.compiled is None:
        train.compile(cached)
    t_cached = timed(lambda: train.step(cached), steps, warmup=1)

    def loaded():
        return train.step(train.shard(next(it)))

    t_loaded = timed(loaded, steps, warmup=1)
    out.update(
        {
            "train_step_cached_ms": t_cached["median_ms"],
            "train_step_loaded_ms": t_loaded["median_ms"],
            "loaded_over_cached": round(t_loaded["median_ms"] / t_cached["median_ms"], 3),
            "train_steps": steps,
        }
    )
    return out


# ----------------------------------------------------------------------------------------------


PEER_SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "torch_peer" / "bench_peer.py"


class PeerError(RuntimeError):
    """``--peer``: the peer could not be run (one line)."""


def run_peer(python: str, p: dict, sections: set, timeout_s: float = 3600.0) -> dict:
    """The PyTorch peer's figures on this run's sizes: ``python experiments/torch_peer/
    bench_peer.py`` in a subprocess with the given interpreter (torch installed there)."""
    import subprocess

    if not PEER_SCRIPT.is_file():
        raise PeerError(f"--peer needs the repository's {PEER_SCRIPT} (not in an installed wheel)")
    th, tw = p["train_hw"]
    cmd = [
        python,
        str(PEER_SCRIPT),
        "--height",
        str(p["inference_hw"][0]),
        "--width",
        str(p["inference_hw"][1]),
        "--batches",
        *[str(b) for b in p["inference_batches"]],
        "--repeats",
        str(p["inference_repeats"]),
        "--dgc_sizes",
        *[f"{h}x{w}" for h, w in p["dgc_sizes"]],
        "--train_hw",
        f"{th}x{tw}",
        "--train_batch",
        str(p["train_batch"]),
        "--train_repeats",
        str(p["train_repeats"]),
        "--sections",
        *[
            peer
            for ours, peer in (("inference", "depth"), ("dgc", "dgc"), ("train", "train"))
            if ours in sections
        ],
    ]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise PeerError(f"--peer {python}: cannot run the peer ({e})") from None
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise PeerError(f"--peer {python}: the peer failed (exit {r.returncode}): {last}")
    try:
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        raise PeerError(f"--peer {python}: the peer printed no JSON") from None


def peer_ratios(res: dict) -> dict:
    """dnet_jax against the peer, measured in this run: > 1 means dnet_jax is faster."""
    peer, out = res["peer"], {}
    prec = res["config"]["precision"]
    for b, rec in res.get("depth_inference", {}).get("batches", {}).items():
        pr = peer.get("depth_inference", {}).get(f"{prec}/{b}")
        if pr:
            out[f"depth_{prec}_b{b}_speedup"] = round(pr["median_ms"] / rec["median_ms"], 3)
    for size, rec in res.get("dgc", {}).items():
        if size in peer.get("dgc", {}):
            out[f"dgc_{size}_speedup"] = round(peer["dgc"][size]["median_ms"] / rec["median_ms"], 2)
    runs = res.get("train_step", {}).get("runs", {})
    if "dgc_loss_weight=0" in runs and "train_step" in peer:
        out["train_step_speedup"] = round(
            runs["dgc_loss_weight=0"]["samples_per_s"] / peer["train_step"]["samples_per_s"], 3
        )
    return out


def plan(args) -> dict:
    """Sizes, batches and repeats of this run (``--quick`` shrinks them)."""
    import jax

    gpu = jax.default_backend() != "cpu"
    q = args.quick
    return {
        "quick": q,
        "precision": args.precision,
        "matmul_n": 1024 if q else 2048,
        "matmul_repeats": 5 if q else 10,
        "inference_hw": (192, 640),
        "inference_batches": [1, 8] + ([64] if gpu else []),
        "inference_repeats": 5 if q else 20,
        "layout_hw": (64, 192) if q else (192, 640),
        "layout_repeats": 5 if q else 20,
        "dgc_sizes": [(375, 1242), (192, 640)],
        "dgc_repeats": 10 if q else 30,
        "predict_frames": 16 if q else 48,
        "train_hw": (96, 320) if q else (192, 640),
        "train_batch": args.train_batch or (12 if gpu else (2 if q else 4)),
        "train_repeats": 3 if q else 8,
        "dgc_loss_weights": [0.0, args.dgc_loss_weight],
        "loss_census_hw": (64, 192) if q else (192, 640),
        "pipeline_workers": args.workers or os.cpu_count() or 1,
        "pipeline_batches": 4 if q else 20,
        "pipeline_train_steps": 3 if q else 8,
        "pipeline_frames": 6 if q else 20,
    }


def run(args) -> dict:
    p = plan(args)
    res = {"benchmark": "dnet_jax", "machine": machine_info(), "config": p, "targets": TARGETS}
    t_all = time.perf_counter()
    sections = set(
        args.only or ["matmul", "inference", "layout", "dgc", "predict", "train", "pipeline"]
    )
    if args.peer:  # first, on an otherwise idle machine, and on the sizes of this run
        if not sections & {"inference", "dgc", "train"}:
            raise PeerError("--peer measures inference, dgc and train: --only names none of them")
        res["peer"] = run_peer(args.peer, p, sections)
    peak = None
    if sections & {"matmul", "inference"}:
        res["matmul_peak"] = matmul_peak(p["matmul_n"], p["matmul_repeats"])
        peak = res["matmul_peak"]["peak_gflops"]
    if "inference" in sections:
        res["depth_inference"] = depth_inference(
            *p["inference_hw"], p["inference_batches"], p["inference_repeats"], peak, args.precision
        )
    if "layout" in sections:
        res["layout"] = layout_comparison(*p["layout_hw"], p["layout_repeats"])
        res["layout"]["hlo_loss_and_warp_grad"] = loss_path_census(*p["loss_census_hw"], 2)
    if "dgc" in sections:
        res["dgc"] = dgc_latency(p["dgc_sizes"], p["dgc_repeats"])
        res["dgc_robust"] = dgc_latency(p["dgc_sizes"], p["dgc_repeats"], method="robust")
    if "predict" in sections:
        res["predict_video"] = predict_throughput(
            *p["inference_hw"], 8, p["predict_frames"], p["dgc_repeats"]
        )
    tb = None
    if "train" in sections:
        res["train_step"], tb = train_step_bench(
            *p["train_hw"],
            p["train_batch"],
            p["train_repeats"],
            tuple(p["dgc_loss_weights"]),
            args.precision,
        )
    if "pipeline" in sections:
        ds = pipeline_dataset(*p["train_hw"], args.cache, frames=p["pipeline_frames"])
        tb = tb or TrainBench(*p["train_hw"], p["train_batch"], 0.0, args.precision)
        res["input_pipeline"] = input_pipeline(
            ds,
            p["train_batch"],
            p["pipeline_workers"],
            p["pipeline_batches"],
            tb,
            p["pipeline_train_steps"],
        )
    if args.peer:
        res["peer_ratios"] = peer_ratios(res)
    res["summary"] = summary(res)
    res["machine"]["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    res["wall_s"] = round(time.perf_counter() - t_all, 1)
    return res


def summary(res: dict) -> dict:
    """The headline figures beside their targets."""
    s = {}
    inf = res.get("depth_inference", {}).get("batches", {})
    if "1" in inf:
        s["depth_b1_ms"] = inf["1"]["median_ms"]
        s["depth_b1_fraction_of_peak"] = inf["1"].get("fraction_of_peak")
    if "64" in inf:
        s["depth_b64_images_per_s"] = inf["64"]["images_per_s"]
    d = res.get("dgc", {})
    if "375x1242" in d:
        s["dgc_375x1242_ms"] = d["375x1242"]["median_ms"]
    if "predict_video" in res:
        s["predict_video_frames_per_s"] = res["predict_video"]["frames_per_s"]
    d = res.get("dgc_robust", {})
    if "375x1242" in d:
        s["dgc_robust_375x1242_ms"] = d["375x1242"]["median_ms"]
    tr = res.get("train_step", {}).get("runs", {})
    for k, v in tr.items():
        s[f"train_samples_per_s[{k}]"] = v["samples_per_s"]
        s[f"train_peak_mib[{k}]"] = v["memory"].get("peak_mib")
    ip = res.get("input_pipeline", {})
    if "loaded_over_cached" in ip:
        s["loaded_over_cached"] = ip["loaded_over_cached"]
        s["pipeline_samples_per_s"] = ip["samples_per_s"]
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m dnet_jax.bench", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--quick", action="store_true", help="CI-sized run (smaller sizes, fewer repeats)"
    )
    ap.add_argument(
        "--precision",
        default="f32",
        choices=["f32", "bf16"],
        help="compute precision of inference and train step (bf16: GPU)",
    )
    ap.add_argument(
        "--train_batch", type=int, default=0, help="train batch (default 4 CPU / 12 GPU; quick 2)"
    )
    ap.add_argument(
        "--dgc_loss_weight", type=float, default=0.1, help="DGC loss weight of the 'with DGC' run"
    )
    ap.add_argument("--workers", type=int, default=0, help="loader threads (default: cpu count)")
    ap.add_argument(
        "--only",
        nargs="+",
        choices=["matmul", "inference", "layout", "dgc", "predict", "train", "pipeline"],
        help="run only these sections",
    )
    ap.add_argument(
        "--cache",
        default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "dnet_jax_bench_data"),
        help="folder of the cached synthetic 375x1242 drive for the pipeline section",
    )
    ap.add_argument(
        "--peer",
        default="",
        metavar="PYTHON",
        help="also measure the PyTorch peer (experiments/torch_peer) with this interpreter, "
        "first, on the same sizes, and give the ratios (without it no peer figure is printed)",
    )
    args = ap.parse_args(argv)
    for flag, ok in (
        ("train_batch", args.train_batch >= 0),
        ("workers", args.workers >= 0),
        ("dgc_loss_weight", args.dgc_loss_weight > 0),
    ):
        if not ok:
            need = "> 0" if flag == "dgc_loss_weight" else ">= 0 (0 = default)"
            print(f"error: --{flag} {getattr(args, flag)} must be {need}", file=sys.stderr)
            return 2
    try:
        res = run(args)
    except PeerError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
