"""KITTI split files: read them from a folder, or fetch them with pinned sha256 checks.

``python -m dnet_jax.splits --download DIR`` fetches Monodepth2's split files into ``DIR/<split>/``
and checks each against its sha256 pin; ``--verify DIR`` checks a local folder
(:mod:`dnet_jax.data.split_files`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from dnet_jax.cli import run_or_exit_2
from dnet_jax.data.split_files import BASE_URL, SHA256, SPLITS, download, verify


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m dnet_jax.splits", description=__doc__.split("\n")[0]
    )
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--download", metavar="DIR", help="fetch the split files into DIR")
    g.add_argument("--verify", metavar="DIR", help="check the split files in DIR against the pins")
    ap.add_argument(
        "--split", nargs="+", default=None, help=f"only these splits ({', '.join(SPLITS)})"
    )
    ap.add_argument("--base_url", default=BASE_URL)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    return run_or_exit_2(lambda: _download(a) if a.download else _verify(a))


def _download(a) -> int:
    paths = download(a.download, a.split, a.base_url, a.overwrite)
    print(f"{len(paths)} split files in {a.download} match their sha256 pins")
    return 0


def _verify(a) -> int:
    files = None if a.split is None else [k for k in SHA256 if k.split("/")[0] in a.split]
    status = verify(a.verify, files)
    bad = {k: v for k, v in status.items() if v != "ok"}
    for k, v in sorted(bad.items()):
        print(f"{v}: {Path(a.verify) / k}")
    print(f"{len(status) - len(bad)} of {len(status)} split files ok")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
