"""KITTI split files: read them from a folder, or fetch them with pinned sha256 checks.

The split files are data from the Monodepth2 repository; this project does not ship copies.
``python -m dnet_jax.splits --download DIR`` fetches them from
``https://raw.githubusercontent.com/nianticlabs/monodepth2/master/splits/`` into ``DIR/<split>/``
and checks each file against :data:`SHA256`; ``--verify DIR`` checks a local folder.

A folder holds ``<split>/{train,val,test}_files.txt`` (odom: ``test_files_09/10.txt``); each
line is ``folder frame side`` (``benchmark/test_files.txt`` has ``image N``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from dnet_jax.data.download import fetch, sha256_file

BASE_URL = "https://raw.githubusercontent.com/nianticlabs/monodepth2/master/splits/"

# sha256 of the upstream files (computed from the published files).
SHA256 = {
    "benchmark/eigen_to_benchmark_ids.npy": "1c1ac4ea84c938622f228a4438661fdb66ec07a2380a54bd21cd28b6eeb1a4e8",
    "benchmark/test_files.txt": "b9b0746d2e5263d975fd082d6e82d592971adc9e6a2fdf370a8cf78519161d28",
    "benchmark/train_files.txt": "060fdce26c5cd0681b6cc7620a856c697caa78fd23ab7a9ba41fb39c70ae3860",
    "benchmark/val_files.txt": "5c65577de234037bec0c792d7bf44c60b7fb367449266054eb4612a5e92bfa08",
    "eigen/test_files.txt": "e226d4ca16e0e6e9695435014347dcf973588531330536fd8a68d298ef091a6b",
    "eigen_benchmark/test_files.txt": "d56e5e509e6960a01fb93795f85028ac6e4a82ad40e64b6e968988e4db95b9be",
    "eigen_full/train_files.txt": "1b491141d87b7af9e6706609b7ce858c198c3a4ca61d180c7dc90815d5f2a986",
    "eigen_full/val_files.txt": "9c4446772ec58aaa60acbeef0fa6d1e8ef1b346ad4f78272d056d10cf1993af9",
    "eigen_zhou/train_files.txt": "00173a231642151c4693274e701ddd4cae7916520a757c7a94eae8e1173f7b0c",
    "eigen_zhou/val_files.txt": "64a868b8d2c66c3979a2d74c22ea2e9146850d5b9f5786ed8e5f92201ba1ad04",
    "kitti_archives_to_download.txt": "9899630a856ea2661a06d223440561395792e15538ebe97f3b719a04b91e4386",
    "odom/test_files_09.txt": "8b999b6f974041663ba2f8aa6456ea338089a272119b7edd702f352278f43d26",
    "odom/test_files_10.txt": "f39c47e0c21f65d4503476375f2a786def34f54bd5d1cabf28c7e68f002986a1",
    "odom/train_files.txt": "ced6c5fd1b0b76e2a28d68e046421c1f0df08de8fb713ca305684d263af6d0e2",
    "odom/val_files.txt": "9cf46e1b873d6f9883015b1f77fcace51db424a1f0a765324957f46399b6db99",
}
SPLITS = sorted({k.split("/")[0] for k in SHA256 if "/" in k})


def readlines(path: str | os.PathLike) -> list[str]:
    """Non-empty, stripped lines of a split file.

    Raises:
      FileNotFoundError: naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"split file {path} does not exist")
    with open(path) as f:
        return [ln.strip() for ln in f if ln.strip()]


def split_file(splits_dir: str | os.PathLike, split: str, name: str = "test") -> Path:
    """``<splits_dir>/<split>/<name>_files.txt`` for name = train, val, test; the odometry
    files ``test_files_09.txt`` are ``name="test_09"`` (or the stem ``"test_files_09"``)."""
    d = Path(splits_dir) / split
    candidates = [d / f"{name}_files.txt", d / f"{name}.txt"]
    if name.startswith("test_") and name[5:].isdigit():
        candidates.insert(1, d / f"test_files_{name[5:]}.txt")
    return next((c for c in candidates if c.is_file()), candidates[0])


def resolve_splits_dir(splits_dir: str, synthetic: bool, data_root: Path) -> Path:
    """``--splits_dir``, else ``<data root>/splits`` for the synthetic set (it carries its own)
    and ``./splits`` for KITTI (where ``python -m dnet_jax.splits --download`` puts them)."""
    if splits_dir:
        return Path(splits_dir).expanduser()
    return Path(data_root) / "splits" if synthetic else Path("splits")


def eval_split_file(splits_dir: str | os.PathLike, eval_split: str) -> Path:
    """The test list of an evaluation split: ``odom_9`` / ``odom_10`` →
    ``odom/test_files_09.txt`` / ``_10.txt``, any other split → ``<split>/test_files.txt``."""
    if eval_split in ("odom_9", "odom_10"):
        return Path(splits_dir) / "odom" / f"test_files_{int(eval_split.split('_')[1]):02d}.txt"
    return Path(splits_dir) / eval_split / "test_files.txt"


def read_split(splits_dir: str | os.PathLike, split: str, name: str = "test") -> list[str]:
    """Lines of ``<splits_dir>/<split>/<name>_files.txt``; the error names the missing file
    and the splits available in the folder."""
    p = split_file(splits_dir, split, name)
    if not p.is_file():
        have = (
            sorted(q.name for q in Path(splits_dir).iterdir() if q.is_dir())
            if Path(splits_dir).is_dir()
            else []
        )
        raise FileNotFoundError(
            f"split file {p} does not exist (splits in {splits_dir}: {have or 'none'}; "
            f"fetch them with python -m dnet_jax.splits --download {splits_dir})"
        )
    return readlines(p)


def verify(splits_dir: str | os.PathLike, files: Sequence[str] | None = None) -> dict[str, str]:
    """Check local split files against the pins; returns {relative path: status} with status
    ``ok``, ``missing`` or ``mismatch``."""
    out = {}
    for rel in files or sorted(SHA256):
        p = Path(splits_dir) / rel
        if not p.is_file():
            out[rel] = "missing"
        else:
            out[rel] = "ok" if sha256_file(p) == SHA256[rel] else "mismatch"
    return out


def download(
    dest: str | os.PathLike,
    splits: Sequence[str] | None = None,
    base_url: str = BASE_URL,
    overwrite: bool = False,
    timeout: float = 60.0,
) -> list[Path]:
    """Fetch split files into ``dest`` and check their sha256 pins.

    Args:
      splits: split names (default all, plus kitti_archives_to_download.txt).
      base_url: where the files live (``file://`` URLs work, for mirrors and tests).
      overwrite: refetch files that are already present and correct.
    Returns:
      The paths written or found valid.
    Raises:
      ValueError: unknown split name, or a file whose sha256 does not match (named, with
        expected and actual digests; :class:`dnet_jax.data.download.ChecksumError`); nothing is
        left for it.
      OSError: the URL could not be fetched (named; :class:`dnet_jax.data.download.DownloadError`).
    """
    if splits is None:
        wanted = sorted(SHA256)
    else:
        unknown = sorted(set(splits) - set(SPLITS))
        if unknown:
            raise ValueError(f"unknown split(s) {unknown}; known: {SPLITS}")
        wanted = sorted(k for k in SHA256 if k.split("/")[0] in splits)
    dest = Path(dest)
    done = []
    for rel in wanted:
        target = dest / rel
        if target.is_file() and not overwrite and sha256_file(target) == SHA256[rel]:
            done.append(target)
            continue
        done.append(fetch(base_url.rstrip("/") + "/" + rel, target, SHA256[rel], timeout=timeout))
    return done
