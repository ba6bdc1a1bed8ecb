"""``python -m dnet_jax.predict``: metric depth for an image, a folder of images or a video.

Writes per frame ``<name>_disp.png`` and ``<name>_depth.npy`` (metres; ``_depth_rel.npy`` for a
frame with no scale), plus ``scales.csv`` and, for a sequence, ``<input>_metric.mp4``. The files,
the intrinsics and the scale over time are described in docs/inference.md.
"""

from __future__ import annotations

import argparse
import sys

from dnet_jax.cli import parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.inference.config import PredictConfig, PredictError
from dnet_jax.inference.files import predict_path


def parser() -> argparse.ArgumentParser:
    return parser_from_dataclass(
        PredictConfig, "python -m dnet_jax.predict", __doc__.split("\n")[0]
    )


def main(argv=None) -> int:
    args = parse_dataclass(PredictConfig, parser(), argv)
    return run_or_exit_2(lambda: predict_path(args), (PredictError, ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
