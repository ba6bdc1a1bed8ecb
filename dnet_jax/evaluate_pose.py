"""``python -m dnet_jax.evaluate_pose``: trajectory error of the pose network on 5-frame snippets.

Monodepth2's ``evaluate_pose.py`` (aligned snippet ATE), and with ``--dgc`` the metric ATE of
DGC-scaled translations. The protocol and the output files are described in
``docs/evaluation.md``; the library is :mod:`dnet_jax.evaluation.pose`.
"""

from __future__ import annotations

import sys

from dnet_jax.evaluation.config import PoseEvalConfig, run_command
from dnet_jax.evaluation.pose import evaluate_pose

PROG = "python -m dnet_jax.evaluate_pose"


def main(argv=None) -> int:
    return run_command(
        PROG, evaluate_pose, PoseEvalConfig.parse(PROG, __doc__.splitlines()[0], argv)
    )


if __name__ == "__main__":
    sys.exit(main())
