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
import dataclasses
import json
import os
import sys

from dnet_jax.benchmarks.peer import PeerError
from dnet_jax.cli import check_ranges, flag, parse_dataclass, parser_from_dataclass
from dnet_jax.benchmarks.suite import SECTIONS, run
from dnet_jax.ops import conv


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """``python -m dnet_jax.bench``'s flags."""

    quick: bool = flag(False, "CI-sized run (smaller sizes, fewer repeats)")
    precision: str = flag(
        "f32",
        "compute precision of inference and train step (bf16: GPU)",
        choices=("f32", "bf16"),
    )
    conv_backend: str = flag(
        "xla",
        "convolutions by XLA or by oneDNN (CPU; pip install 'dnet_jax[onednn]')",
        choices=conv.BACKENDS,
    )
    train_batch: int | None = flag(
        None, "train batch (default 4 CPU / 12 GPU; quick 2)", type=int, ge=1
    )
    infer_batches: tuple | None = flag(
        None, "inference batch sizes (default 1 8, and 64 on a GPU)", nargs="+", type=int, ge=1
    )
    dgc_loss_weight: float = flag(0.1, "DGC loss weight of the 'with DGC' run (0: none)", ge=0)
    workers: int | None = flag(None, "loader threads (default: cpu count)", type=int, ge=1)
    only: tuple | None = flag(None, "run only these sections", nargs="+", choices=SECTIONS)
    cache: str = flag(
        os.path.join(os.environ.get("TMPDIR", "/tmp"), "dnet_jax_bench_data"),
        "folder of the cached synthetic 375x1242 drive for the pipeline section",
    )
    peer: str | None = flag(
        None,
        "also measure the PyTorch peer (experiments/torch_peer) with this interpreter, first, "
        "on the same sizes, and give the ratios (without it no peer figure is printed)",
    )


def parser() -> argparse.ArgumentParser:
    return parser_from_dataclass(BenchConfig, "python -m dnet_jax.bench", __doc__.split("\n")[0])


def parse(argv=None) -> BenchConfig:
    return parse_dataclass(BenchConfig, parser(), argv)


def main(argv=None) -> int:
    args = parse(argv)
    try:
        check_ranges(args)
        conv.parse_backend(args.conv_backend, os.environ)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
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
