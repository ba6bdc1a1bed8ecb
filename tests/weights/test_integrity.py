"""verify_readable: every damage to an OCDBT item that makes orbax's restore fail is found first,
synchronously, with the item named; an intact item passes and restores to the saved arrays."""

from __future__ import annotations

import os
import shutil

import numpy as np
import orbax.checkpoint as ocp
import pytest

from dnet_jax.weights.integrity import verify_readable

TREE = {"kernel": np.arange(300_000, dtype=np.float32).reshape(600, 500), "bias": {"b": np.ones(7)}}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ocdbt") / "item"
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(path, TREE)
    ckpt.wait_until_finished()
    return path


def _copy(saved, tmp_path):
    dst = tmp_path / "item"
    shutil.copytree(saved, dst)
    return dst


def _data_files(item):
    return sorted(
        (p for p in item.rglob("*") if p.is_file() and p.parent.name == "d"),
        key=lambda p: p.stat().st_size,
    )


def test_intact_item_passes_and_restores(saved, tmp_path):
    item = _copy(saved, tmp_path)
    verify_readable(item)
    out = ocp.StandardCheckpointer().restore(item)
    np.testing.assert_array_equal(out["kernel"], TREE["kernel"])


# orbax's own failing restore (the truth compared against) leaves abandoned tensorstore reads
# whose callbacks report "Event loop is closed" as unraisable exceptions: expected here
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("how", ["truncate", "empty"])
def test_every_damage_orbax_trips_on_is_found_first(saved, tmp_path, how):
    """Damage each data file in turn; wherever orbax's restore fails (the independent truth),
    verify_readable must have raised first, naming the item on one line."""
    names = [p.relative_to(saved) for p in _data_files(saved)]
    fatal = 0
    for i, rel in enumerate(names):
        item = _copy(saved, tmp_path / f"{i}")
        victim = item / rel
        os.truncate(victim, 0 if how == "empty" else victim.stat().st_size // 2)
        try:
            ocp.StandardCheckpointer().restore(item)
            continue  # a file orbax does not need (e.g. zarr metadata kept in _METADATA)
        except Exception:  # noqa: BLE001
            fatal += 1
        with pytest.raises(ValueError) as e:
            verify_readable(item)
        assert str(item) in str(e.value) and "truncated or corrupt" in str(e.value)
        assert "\n" not in str(e.value)
    assert fatal >= 1  # the array data file at least


def test_non_ocdbt_directory_is_left_to_orbax(tmp_path):
    (tmp_path / "x").mkdir()
    verify_readable(tmp_path / "x")  # nothing to check, no error; orbax reports what is missing
