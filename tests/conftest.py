"""Shared pytest fixtures.

``../shared`` (design notes, reference fixtures, KITTI split files) sits beside the checkout on
developer machines and in CI. A user's fresh clone may not have it: tests that need it skip there
with a clear reason, but under ``CI=true`` its absence is a failure.
"""
import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("DNET_JAX_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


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
