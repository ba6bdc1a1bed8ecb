"""Shared pytest fixtures.

``../shared`` (design notes, reference fixtures, KITTI split files) sits beside the checkout on
developer machines and in CI. A user's fresh clone may not have it: tests that need it skip there
with a clear reason, but under ``CI=true`` its absence is a failure.
"""

import os
from pathlib import Path

import pytest

SHARED = Path(
    os.environ.get("DNET_JAX_SHARED", Path(__file__).resolve().parents[1].parent / "shared")
)


def _need(path: Path) -> Path:
    if path.exists():
        return path
    msg = f"{path} is absent (it holds the reference fixtures / split files beside the checkout)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(msg + "; under CI=true it must be there")
    pytest.skip(msg)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _need(SHARED)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return _need(SHARED / "fixtures")


@pytest.fixture(scope="session")
def splits_dir() -> Path:
    return _need(SHARED / "splits")


# The modules that take minutes (compilations in subprocesses), longest first. They are collected
# first, so that under pytest-xdist (``-n 2 --dist loadfile`` in pyproject.toml) the two workers
# start on them and finish together, instead of one worker taking the last long module alone.
# ``--no-loadscope-reorder`` keeps this order: by default xdist (since 3.5) hands out the files
# with the most tests first, which sent the one-test kill module (~3 min) near the end.
LONG_MODULES = (  # their seconds in a full run on the 2-core AVX2 CPU, 2026-12-22
    "test_train_step.py",  # 492
    "test_multihost.py",  # 279
    "test_reliability_kill.py",  # 239
    "test_metric_scale.py",  # 229
    "test_onednn_conv.py",  # 214
    "test_bench.py",  # 179
    "test_precision.py",  # 168
    "test_inference.py",  # 155
    "test_posecnn_scale.py",  # 146
    "test_train_cli.py",  # 142
    "test_gpu_check.py",  # 133
    "test_export.py",  # 117
    "test_quickstart.py",  # 99
    "test_reliability_disk.py",  # 81
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONG_MODULES)}
    items.sort(
        key=lambda item: rank.get(item.path.name, len(LONG_MODULES))
    )  # stable: order kept within
