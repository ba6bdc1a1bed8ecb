"""KITTI split files: read them from a folder, or fetch them with pinned sha256 checks.

``python -m dnet_jax.splits --download DIR`` fetches Monodepth2's split files into ``DIR/<split>/``
and checks each against its sha256 pin; ``--verify DIR`` checks a local folder
(:mod:`dnet_jax.data.split_files`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Sequence

from dnet_jax.cli import flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.data.split_files import BASE_URL, SHA256, SPLITS, download, verify


@dataclasses.dataclass(frozen=True)
class SplitsConfig:
    """``python -m dnet_jax.splits``'s flags: exactly one of ``--download`` and ``--verify``."""

    download: str | None = flag(None, "fetch the split files into this folder")
    verify: str | None = flag(None, "check the split files in this folder against the pins")
    split: tuple | None = flag(None, f"only these splits ({', '.join(SPLITS)})", nargs="+")
    base_url: str = flag(BASE_URL, "where the split files are fetched from")
    overwrite: bool = flag(False, "replace files that are already there")


def main(argv: Sequence[str] | None = None) -> int:
    p = parser_from_dataclass(SplitsConfig, "python -m dnet_jax.splits", __doc__.split("\n")[0])
    a = parse_dataclass(SplitsConfig, p, argv)
    if (a.download is None) == (a.verify is None):
        p.error("give one of --download DIR and --verify DIR")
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
