"""A whole ``python -m dnet_jax.bench`` run: its plan (sizes, batches, repeats), the sections in
order (the peer first, on an otherwise idle machine), and the headline figures beside the targets.

Every time is the median of ``repeats`` calls of an already compiled executable after warm-up
calls, inputs on the device and the result blocked on (``timing.timed``).
"""

from __future__ import annotations

import os
import time

import jax

from dnet_jax.benchmarks.depth_inference import depth_inference
from dnet_jax.benchmarks.dgc_latency import dgc_latency
from dnet_jax.benchmarks.input_pipeline import input_pipeline, pipeline_dataset
from dnet_jax.benchmarks.layout import layout_comparison, loss_path_census
from dnet_jax.benchmarks.machine import load_average, machine_info, matmul_peak
from dnet_jax.benchmarks.peer import PeerError, peer_ratios, run_peer
from dnet_jax.benchmarks.predict_video import predict_throughput
from dnet_jax.ops.conv import parse_backend
from dnet_jax.benchmarks.train_step import (
    TrainBench,
    alternated_with_peer,
    synthetic_batch,
    train_step_bench,
)

SECTIONS = ("matmul", "inference", "layout", "dgc", "predict", "train", "pipeline")
PEER_MEASURES = {"inference", "dgc", "train"}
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


def plan(args) -> dict:
    """Sizes, batches and repeats of this run (``--quick`` shrinks them)."""
    gpu = jax.default_backend() != "cpu"
    q = args.quick
    return {
        "quick": q,
        "precision": args.precision,
        "conv_backend": getattr(args, "conv_backend", "xla"),
        "matmul_n": 1024 if q else 2048,
        "matmul_repeats": 5 if q else 10,
        "inference_hw": (192, 640),
        "inference_batches": list(args.infer_batches or [1, 8] + ([64] if gpu else [])),
        "inference_repeats": 5 if q else 20,
        "layout_hw": (64, 192) if q else (192, 640),
        "layout_repeats": 5 if q else 20,
        "dgc_sizes": [(375, 1242), (192, 640)],
        "dgc_repeats": 10 if q else 30,
        "predict_frames": 16 if q else 48,
        "train_hw": (96, 320) if q else (192, 640),
        "train_batch": args.train_batch or (12 if gpu else (2 if q else 4)),
        "train_repeats": 3 if q else 8,
        "train_rounds": 2 if q else 3,
        "dgc_loss_weights": [0.0] + ([args.dgc_loss_weight] if args.dgc_loss_weight else []),
        "loss_census_hw": (64, 192) if q else (192, 640),
        "pipeline_workers": args.workers or os.cpu_count() or 1,
        "pipeline_batches": 4 if q else 20,
        "pipeline_train_steps": 3 if q else 8,
        "pipeline_frames": 6 if q else 20,
    }


def run(args) -> dict:
    """The result object of a run with the flags ``args`` (``--only`` picks the sections);
    ValueError (one line) when ``--conv_backend`` cannot run here."""
    p = plan(args)
    conv = parse_backend(p["conv_backend"], os.environ)
    res = {"benchmark": "dnet_jax", "machine": machine_info(), "config": p, "targets": TARGETS}
    t_all = time.perf_counter()
    sections = set(args.only or SECTIONS)
    if args.peer:  # first, on an otherwise idle machine, and on the sizes of this run
        if not sections & PEER_MEASURES:
            raise PeerError("--peer measures inference, dgc and train: --only names none of them")
        res["peer"] = run_peer(args.peer, p, sections)
    peak = None
    if sections & {"matmul", "inference"}:
        res["matmul_peak"] = matmul_peak(p["matmul_n"], p["matmul_repeats"])
        peak = res["matmul_peak"]["peak_gflops"]
    if "inference" in sections:
        res["depth_inference"] = depth_inference(
            *p["inference_hw"],
            p["inference_batches"],
            p["inference_repeats"],
            peak,
            args.precision,
            peer_round=(
                (lambda: run_peer(args.peer, p, {"inference"})["depth_inference"])
                if args.peer
                else None
            ),
            rounds=p["train_rounds"],
            conv=conv,
        )
    if "layout" in sections:
        res["layout"] = layout_comparison(*p["layout_hw"], p["layout_repeats"])
        res["layout"]["hlo_loss_and_warp_grad"] = loss_path_census(*p["loss_census_hw"], 2)
    if "dgc" in sections:
        res["dgc"] = dgc_latency(p["dgc_sizes"], p["dgc_repeats"])
        res["dgc_robust"] = dgc_latency(p["dgc_sizes"], p["dgc_repeats"], method="robust")
    if "predict" in sections:
        res["predict_video"] = predict_throughput(
            *p["inference_hw"], 8, p["predict_frames"], p["dgc_repeats"], conv
        )
    tb = None
    if "train" in sections:
        res["train_step"], tb = train_step_bench(
            *p["train_hw"],
            p["train_batch"],
            p["train_repeats"],
            tuple(p["dgc_loss_weights"]),
            args.precision,
            conv,
        )
        if args.peer:  # the two steps alternated, round by round, under the same load
            res["train_alternated"] = alternated_with_peer(
                tb,
                tb.shard(synthetic_batch(p["train_batch"], *p["train_hw"])),
                lambda: run_peer(args.peer, p, {"train"})["train_step"]["median_ms"],
                p["train_rounds"],
                p["train_repeats"],
            )
    if "pipeline" in sections:
        ds = pipeline_dataset(*p["train_hw"], args.cache, frames=p["pipeline_frames"])
        tb = tb or TrainBench(*p["train_hw"], p["train_batch"], 0.0, args.precision, conv)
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
    res["machine"]["load_average_after"] = load_average()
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
