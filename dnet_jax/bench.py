"""``python -m dnet_jax.bench [--quick]``: speed as a measured property; prints ONE JSON object.

Sections (keys of the object): ``machine``, ``matmul_peak``, ``depth_inference``, ``layout``,
``dgc`` / ``dgc_robust``, ``predict_video``, ``train_step``, ``input_pipeline``, with ``--peer``
``peer`` and ``peer_ratios``, then ``summary`` beside ``targets``. Each is measured by a module
of :mod:`dnet_jax.benchmarks`, whose docstrings say what it times and how.

``--quick`` shrinks sizes and repeats (stated in ``config``) so it runs in a few minutes on a
2-core CPU. On a GPU the train batch defaults to 12 (4 on CPU) and inference adds batch 64.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from dnet_jax.benchmarks.peer import PeerError
from dnet_jax.benchmarks.suite import SECTIONS, run
from dnet_jax.ops import conv


def parser() -> argparse.ArgumentParser:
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
        "--conv_backend",
        default="xla",
        choices=["xla", "onednn"],
        help="convolutions by XLA or by oneDNN (CPU; pip install 'dnet_jax[onednn]')",
    )
    ap.add_argument(
        "--train_batch", type=int, default=0, help="train batch (default 4 CPU / 12 GPU; quick 2)"
    )
    ap.add_argument(
        "--infer_batches",
        type=int,
        nargs="+",
        help="inference batch sizes (default 1 8, and 64 on a GPU)",
    )
    ap.add_argument(
        "--dgc_loss_weight",
        type=float,
        default=0.1,
        help="DGC loss weight of the 'with DGC' run (0: none)",
    )
    ap.add_argument("--workers", type=int, default=0, help="loader threads (default: cpu count)")
    ap.add_argument("--only", nargs="+", choices=list(SECTIONS), help="run only these sections")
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
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    for flag, ok, need in (
        ("train_batch", args.train_batch >= 0, ">= 0 (0 = default)"),
        ("workers", args.workers >= 0, ">= 0 (0 = default)"),
        ("dgc_loss_weight", args.dgc_loss_weight >= 0, ">= 0 (0 = no run with DGC)"),
        ("infer_batches", min(args.infer_batches or [1]) > 0, "> 0"),
    ):
        if not ok:
            print(f"error: --{flag} {getattr(args, flag)} must be {need}", file=sys.stderr)
            return 2
    try:
        conv.parse_backend(args.conv_backend, os.environ)
    except ValueError as e:
        print(f"error: --conv_backend {args.conv_backend}: {e}", file=sys.stderr)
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
