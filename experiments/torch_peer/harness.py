"""Differential harness: dnet_jax's trainer and loader against the PyTorch peer (``dnet_torch.py``).

Two processes, so that the jax and torch environments never mix: this file runs under the torch
interpreter for the user-facing modes and starts itself under the jax interpreter (``--jax_python``,
with the repository root on ``PYTHONPATH``) for the dnet_jax side; the two exchange ``.npz`` files
and, step by step, a memory-mapped file of dnet_jax's parameters. This module is the command line
and the plumbing both sides share; the modes live in ``harness_steps`` (torch side of ``steps``),
``harness_loader`` (torch side of ``loader``) and ``harness_jax`` (the dnet_jax halves).

Modes (torch interpreter):

``steps``
    dnet_jax's production step (``train_step.compile_train_step`` on a 1-device mesh, the Adam of
    ``train_state.make_optimizer``) and the peer's ``train_step`` start from the same weights
    (``Networks(cfg).init``, mapped to the peer's state dicts; the mapping is checked by converting
    it back with ``dnet_jax.convert``) and train on the same batches (``--steps`` batches of
    dnet_jax's loader on the synthetic set, saved once to ``batches.npz`` and read by both sides).
    The auto-mask tie-breaking noise is dnet_jax's own draw of each step (``fold_in(PRNGKey(seed),
    step)``, split per scale, as ``losses.total_loss`` does), handed to the peer as arrays
    (``--noise zero`` turns it off on both sides instead). Before the first step it compares the
    forward pass, the loss per scale and the gradient of every tensor; after every step, the loss
    and the distance between the two parameter sets. Prints one line per step and a summary, and
    writes the whole record as JSON (``--out``). With ``--f64`` a float64 copy of the peer trains
    alongside, as the float-drift yardstick: the distance of each float32 trainer from it.
``loader``
    dnet_jax's loader output for a few split lines against a loader written as the reference's is:
    PIL's antialiased Lanczos resize (scale 0 from the raw frame, scale s from scale s−1) and
    torchvision's colour jitter with dnet_jax's ``Jitter`` draw, applied in the same order with
    ``torchvision.transforms.functional`` on the PIL images. Prints and writes per scale the mean
    and max abs difference in 1/255 units, for the plain colours, the augmented ones and the
    jitter alone.

``jax-steps`` and ``jax-loader`` are the dnet_jax halves, started by the modes above.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SCALES = (0, 1, 2, 3)
FRAMES = (0, -1, 1)
PROTOCOL = "HARNESS "
JAX_SIDE = "experiments.torch_peer.harness"  # this module, run by the jax interpreter in REPO
SINGLE_THREAD_ENV = {
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "JAX_PLATFORMS": "cpu",
}


def default_jax_python() -> str:
    """``$DNET_JAX_PYTHON``, else the repository's ``.venv``, else this interpreter."""
    env = os.environ.get("DNET_JAX_PYTHON")
    if env:
        return env
    cand = REPO / ".venv" / "bin" / "python"
    return str(cand) if cand.is_file() else sys.executable


# ============================================================================ two-process plumbing


def _send(msg: dict) -> None:
    sys.stdout.write(PROTOCOL + json.dumps(msg) + "\n")
    sys.stdout.flush()


def _wait_go() -> bool:
    line = sys.stdin.readline()
    return line.strip() == "go"


class BatchFile:
    """``batches.npz``: one entry per array and step (``color_aug_007``), read a step at a time.

    ``meta`` (JSON) records the harness settings and the array names.
    """

    def __init__(self, path: Path):
        self.z = np.load(path)
        self.meta = json.loads(str(self.z["meta"]))

    def __len__(self) -> int:
        return int(self.meta["steps"])

    def __getitem__(self, k: int) -> dict[str, np.ndarray]:
        return {n: self.z[f"{n}_{k:03d}"] for n in self.meta["names"]}

    @staticmethod
    def write(path: Path, meta: dict, batches: list[dict]) -> None:
        names = sorted(batches[0])
        arrays = {f"{n}_{k:03d}": b[n] for k, b in enumerate(batches) for n in names}
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, meta=json.dumps({**meta, "names": names}), **arrays)
        tmp.replace(path)


# ============================================================================ CLI


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def parser() -> argparse.ArgumentParser:
    """Command-line flags of every mode."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--workdir",
        default="/tmp/dnet_harness",
        help="exchange folder (batches.npz, initial weights, per-step files)",
    )
    common.add_argument(
        "--data_path",
        default="",
        help="synthetic set root (default dnet_jax.config.DEFAULT_DATA_ROOT)",
    )
    common.add_argument("--seed", type=int, default=0)
    common.add_argument(
        "--resize_filter",
        choices=("area", "lanczos"),
        default="area",
        help="loader mode: dnet_jax's resize filter (lanczos is the reference's)",
    )
    step_flags = argparse.ArgumentParser(add_help=False)
    step_flags.add_argument("--steps", type=int, default=50)
    step_flags.add_argument("--height", type=int, default=64)
    step_flags.add_argument("--width", type=int, default=192)
    step_flags.add_argument("--batch_size", type=int, default=4)
    step_flags.add_argument("--lr", type=float, default=1e-4)
    step_flags.add_argument(
        "--automask_warmup_steps",
        type=int,
        default=0,
        help="dnet_jax's auto-mask warm-up, mirrored in the peer (default 0)",
    )
    step_flags.add_argument(
        "--noise",
        choices=("jax", "zero"),
        default="jax",
        help="auto-mask noise: dnet_jax's draw handed to both, or none",
    )
    p = sub.add_parser("steps", parents=[common, step_flags], help="train both, step by step")
    p.add_argument("--jax_python", default=default_jax_python())
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--f64", action="store_true", help="also train a float64 copy of the peer")
    p.add_argument(
        "--part_threshold",
        type=float,
        default=1e-3,
        help="relative L2 parameter distance counted as parting",
    )
    p.add_argument(
        "--drift_factor",
        type=float,
        default=2.0,
        help="with --f64: parting when dnet_jax is this many times further from the "
        "float64 peer than the float32 peer is",
    )
    p.add_argument("--out", default=str(HERE / "results" / "steps.json"))
    sub.add_parser("jax-steps", parents=[common, step_flags])
    p = sub.add_parser("loader", parents=[common], help="compare the loaders")
    p.add_argument("--jax_python", default=default_jax_python())
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--lines",
        type=int,
        nargs="+",
        default=[0, 150, 300, 450],
        help="indices into the synthetic train split",
    )
    p.add_argument(
        "--sizes", type=_size, nargs="+", default=[(64, 192), (192, 640)], help="HxW of scale 0"
    )
    p.add_argument("--out", default=str(HERE / "results" / "loader.json"))
    p = sub.add_parser("jax-loader", parents=[common])
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--lines", type=int, nargs="+", default=[0])
    return ap


def main(argv=None) -> int:
    """Dispatch to the mode named on the command line."""
    from experiments.torch_peer.harness_jax import jax_loader, jax_steps
    from experiments.torch_peer.harness_loader import run_loader
    from experiments.torch_peer.harness_steps import run_steps

    args = parser().parse_args(argv)
    return {
        "steps": run_steps,
        "jax-steps": jax_steps,
        "loader": run_loader,
        "jax-loader": jax_loader,
    }[args.mode](args)


if __name__ == "__main__":
    sys.exit(main())
