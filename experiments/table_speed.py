"""Table "Speed performance of DNet": depth-network inference and DGC scale-recovery time.

    python -m experiments.table_speed [--load_weights_folder W] [--height H --width W]
        [--dgc_sizes 192x640,375x1242] [--repeats 10] [--out_dir DIR]

Calls the project's benchmarks ``experiments.bench_inference`` (compiled DepthNet forward,
batch 1) and ``experiments.bench_dgc`` (``dgc_scale``), each through its ``main(argv)`` (they print one
JSON object, captured here). A benchmark that is absent or fails is reported as such, not
guessed. The network size defaults to the weights' training size (else 192x640, the paper's);
DGC is timed at that size and at the KITTI ground-truth size 375x1242 at which the evaluation
runs it. The paper's times were measured on an RTX 2080 Ti; ours are on this JAX backend.
Writes ``table_speed.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import os
import platform
import sys
from pathlib import Path

from experiments import paper_eval as PE
from experiments import paper_tables as PT

NAME = "table_speed"


def call_benchmark(module: str, argv: list[str]) -> dict:
    """The JSON output of ``module``'s ``main(argv)`` (``experiments.bench_dgc``, …), or
    ``{"error": …}`` naming its file."""
    path = module.replace(".", "/") + ".py"
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        return {"error": f"{path} is not available ({exc}); no timing"}
    if not hasattr(mod, "main"):
        return {"error": f"{path} has no main(argv); no timing"}
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            rc = mod.main(argv)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - a broken benchmark is reported, not fatal
        return {"error": f"{path} failed: {type(exc).__name__}: {exc}"}
    text = buf.getvalue()
    try:
        out = json.loads(text[text.index("{") :])
    except ValueError:
        return {"error": f"{path} (exit {rc}) printed no JSON object"}
    return out


def _network_size(args) -> tuple[int, int, str]:
    if args.height and args.width:
        return args.height, args.width, ""
    weights = args.load_weights_folder or (
        str(PE.DEFAULT_WEIGHTS) if PE.DEFAULT_WEIGHTS.exists() else ""
    )
    h = w = None
    if weights:
        from dnet_jax.weights.store import load_weights

        meta = load_weights(weights)["meta"]
        h, w = meta.get("height"), meta.get("width")
    return args.height or h or 192, args.width or w or 640, weights


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--load_weights_folder",
        default="",
        help=f"the model (default: {PE.DEFAULT_WEIGHTS} "
        "when present, else random ResNet-18 DCP; latency does not depend on the values)",
    )
    p.add_argument(
        "--height",
        type=int,
        default=0,
        help="network input height (default: the weights', else 192)",
    )
    p.add_argument(
        "--width", type=int, default=0, help="network input width (default: the weights', else 640)"
    )
    p.add_argument(
        "--dgc_sizes", default="", help="HxW list for DGC (default: the network size and 375x1242)"
    )
    p.add_argument("--repeats", type=int, default=10, help="timed runs per benchmark")
    p.add_argument("--out_dir", type=Path, default=PE.results_dir(NAME))
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.repeats < 1:
        raise PE.ExperimentError(f"--repeats {args.repeats} must be >= 1")
    if args.load_weights_folder and not Path(args.load_weights_folder).expanduser().exists():
        raise PE.ExperimentError(f"--load_weights_folder {args.load_weights_folder} does not exist")
    h, w, weights = _network_size(args)
    inf_argv = [
        "--height",
        str(h),
        "--width",
        str(w),
        "--batches",
        "1",
        "--repeats",
        str(args.repeats),
    ]
    if weights:
        inf_argv += ["--load_weights_folder", weights]
    sizes = args.dgc_sizes or ",".join(dict.fromkeys([f"{h}x{w}", "375x1242"]))
    inference = call_benchmark("experiments.bench_inference", inf_argv)
    dgc = call_benchmark("experiments.bench_dgc", ["--runs", str(args.repeats), "--sizes", sizes])

    import jax

    ours = {"inference_ms": None, "dgc_ms": {}}
    if "error" not in inference:
        lat = inference.get("latency_ms", {})
        ours["inference_ms"] = lat.get("1", lat.get(1))
    for r in dgc.get("results", []):
        ours["dgc_ms"][r["size"]] = r["dgc_scale"]["median_ms"]
    out = {
        "script": NAME,
        "paper": {"ms": PT.SPEED_MS, "hardware": PT.SPEED_HARDWARE},
        "ours": ours,
        "network_size": f"{h}x{w}",
        "weights": weights or "random",
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "bench_inference": inference,
        "bench_dgc": dgc,
    }
    path = PE.write_json(args.out_dir / f"{NAME}.json", out)
    print(f"Speed (ours: JAX {jax.default_backend()}, {out['device']}; paper: {PT.SPEED_HARDWARE})")
    print(f"{'stage':<28} | {'paper':>8} | {'ours':>10}")
    inf = "n/a" if ours["inference_ms"] is None else f"{ours['inference_ms']:.1f} ms"
    print(
        f"{'inference ' + f'{h}x{w}, batch 1':<28} | {PT.SPEED_MS['inference']:6.1f}ms | {inf:>10}"
    )
    for size, ms in ours["dgc_ms"].items():
        print(f"{'DGC scale recovery ' + size:<28} | {PT.SPEED_MS['dgc']:6.1f}ms | {ms:8.2f}ms")
    for name, res in (("bench_inference", inference), ("bench_dgc", dgc)):
        if "error" in res:
            print(f"  {name}: {res['error']}")
    print(f"-> Wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
