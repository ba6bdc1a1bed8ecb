"""``python -m dnet_jax.convert``: a Monodepth2/DNet ``.pth`` folder → an orbax checkpoint.

    python -m dnet_jax.convert --load_weights_folder DIR --out CKPT [--num_layers N]
        [--decoder dcp|baseline] [--overwrite]

writes the checkpoint :func:`dnet_jax.weights.store.load_weights` reads; the key mapping is
:mod:`dnet_jax.weights.from_torch`.
"""

from __future__ import annotations

import argparse
import sys

from dnet_jax.cli import run_or_exit_2
from dnet_jax.weights.from_torch import load_pth_folder
from dnet_jax.models.resnet import BLOCKS
from dnet_jax.weights.store import save_weights


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m dnet_jax.convert",
        description="Convert a Monodepth2/DNet .pth weights folder to an orbax checkpoint.",
    )
    ap.add_argument(
        "--load_weights_folder",
        required=True,
        help="folder with encoder.pth, depth.pth[, pose*.pth]",
    )
    ap.add_argument("--out", required=True, help="output checkpoint directory")
    ap.add_argument(
        "--num_layers",
        type=int,
        default=None,
        choices=sorted(BLOCKS),
        help="ResNet depth (default: inferred from encoder.pth)",
    )
    ap.add_argument(
        "--decoder",
        choices=("dcp", "baseline"),
        default=None,
        help="depth decoder (default: inferred from depth.pth)",
    )
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_or_exit_2(lambda: _convert(args))


def _convert(args) -> None:
    dcp = None if args.decoder is None else args.decoder == "dcp"
    weights = load_pth_folder(args.load_weights_folder, args.num_layers, dcp)
    save_weights(args.out, weights, overwrite=args.overwrite)
    m = weights["meta"]
    pose = m["pose"]["pose_model_type"] if m["pose"] else "none (no pose.pth in the folder)"
    print(
        f"wrote {args.out}: ResNet-{m['num_layers']} {'DCP' if m['dcp'] else 'baseline'} decoder, "
        f"trained at {m['height']}x{m['width']} (use_stereo={m['use_stereo']}), pose: {pose}"
    )


if __name__ == "__main__":
    sys.exit(main())
