"""``python -m dnet_jax.convert``: a Monodepth2/DNet ``.pth`` folder → an orbax checkpoint.

    python -m dnet_jax.convert --load_weights_folder DIR --out CKPT [--num_layers N]
        [--decoder dcp|baseline] [--overwrite]

writes the checkpoint :func:`dnet_jax.weights.store.load_weights` reads; the key mapping is
:mod:`dnet_jax.weights.from_torch`.
"""

from __future__ import annotations

import dataclasses
import sys

from dnet_jax.cli import flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.weights.from_torch import load_pth_folder
from dnet_jax.models.resnet import BLOCKS
from dnet_jax.weights.store import save_weights


@dataclasses.dataclass(frozen=True)
class ConvertConfig:
    """``python -m dnet_jax.convert``'s flags."""

    load_weights_folder: str | None = flag(
        None, "folder with encoder.pth, depth.pth[, pose*.pth]", required=True
    )
    out: str | None = flag(None, "output checkpoint directory", required=True)
    num_layers: int | None = flag(
        None,
        "ResNet depth (default: inferred from encoder.pth)",
        type=int,
        choices=sorted(BLOCKS),
    )
    decoder: str | None = flag(
        None, "depth decoder (default: inferred from depth.pth)", choices=("dcp", "baseline")
    )
    overwrite: bool = flag(False, "replace --out if it exists")


def main(argv: list[str] | None = None) -> int:
    p = parser_from_dataclass(
        ConvertConfig,
        "python -m dnet_jax.convert",
        "Convert a Monodepth2/DNet .pth weights folder to an orbax checkpoint.",
    )
    args = parse_dataclass(ConvertConfig, p, argv)
    return run_or_exit_2(lambda: _convert(args))


def _convert(args: ConvertConfig) -> None:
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
