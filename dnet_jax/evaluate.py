"""``python -m dnet_jax.evaluate``: depth evaluation with GT median scaling or DGC metric scaling.

Flags keep the names of Monodepth2/DNet ``evaluate_depth.py`` (new ones say "new" in their help).
The protocol, the scales and the output files are described in ``docs/evaluation.md``; the
library is :mod:`dnet_jax.evaluation.depth`.
"""

from __future__ import annotations

import sys

from dnet_jax.evaluation.config import EvalConfig, run_command
from dnet_jax.evaluation.depth import evaluate

PROG = "python -m dnet_jax.evaluate"


def main(argv=None) -> int:
    return run_command(PROG, evaluate, EvalConfig.parse(PROG, __doc__.splitlines()[0], argv))


if __name__ == "__main__":
    sys.exit(main())
