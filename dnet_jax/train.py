"""``python -m dnet_jax.train``: train DNet (depth + pose) self-supervised, data-parallel.

With no arguments it trains on the embedded synthetic KITTI-format dataset (generated on first
use). ``--dataset kitti --data_path <KITTI raw> --split eigen_zhou`` trains the real thing with
Monodepth2's flags. Rerunning the same command resumes from ``<log_dir>/<model_name>/models``:
step, optimiser state, RNG and data order are restored.

Multi-host: start one process per host with ``--num_processes N --process_id i
--coordinator_address host:port`` (or under SLURM with ``--num_processes N`` alone); every
process loads its own slice of each global batch, only process 0 writes checkpoints and logs.
"""

from __future__ import annotations

import json
import sys

from dnet_jax.cli import run_or_exit_2
from dnet_jax.config import Config, ConfigError
from dnet_jax.training.loop import run
from dnet_jax.training.start import TrainError


def main(argv=None) -> int:
    try:  # bad flags or data, a missing file, a full disk: one line, exit 2
        return run_or_exit_2(lambda: _train(argv), (ConfigError, TrainError, OSError, ValueError))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _train(argv) -> None:
    cfg = Config.from_args(argv)
    summary = run(cfg)
    if cfg.preset == "quickstart":
        # evaluation and matplotlib: imported only for this preset
        from dnet_jax import quickstart

        summary["quickstart"] = quickstart.report(cfg)
    print(json.dumps(summary))


if __name__ == "__main__":
    sys.exit(main())
