"""Split files: the real eigen split, sha256 pins, the fetcher (against a local mirror)."""

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dnet_jax.data import split_files
from dnet_jax.data.kitti import parse_split_line


def test_eigen_test_split_has_697_samples_and_matches_its_pin(splits_dir):
    lines = split_files.read_split(splits_dir, "eigen", "test")
    assert len(lines) == 697
    parsed = [parse_split_line(ln) for ln in lines]
    assert parsed[0] == ("2011_09_26/2011_09_26_drive_0002_sync", 69, "l")
    assert all(side == "l" for _, _, side in parsed)
    digest = hashlib.sha256((splits_dir / "eigen/test_files.txt").read_bytes()).hexdigest()
    assert digest == split_files.SHA256["eigen/test_files.txt"]


def test_every_pinned_file_matches(splits_dir):
    status = split_files.verify(splits_dir)
    assert set(status) == set(split_files.SHA256) and set(status.values()) == {"ok"}
    assert len(split_files.read_split(splits_dir, "eigen_zhou", "train")) == 39810
    assert len(split_files.read_split(splits_dir, "odom", "test_09")) == 1590


def test_download_from_a_mirror_checks_pins(splits_dir, tmp_path):
    got = split_files.download(tmp_path / "out", ["eigen", "odom"], base_url=splits_dir.as_uri())
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in got) == sorted(
        k for k in split_files.SHA256 if k.split("/")[0] in ("eigen", "odom")
    )
    assert split_files.read_split(tmp_path / "out", "eigen") == split_files.read_split(
        splits_dir, "eigen"
    )
    # a tampered mirror is refused and nothing is written for that file
    mirror = tmp_path / "mirror"
    shutil.copytree(splits_dir / "eigen_benchmark", mirror / "eigen_benchmark")
    p = mirror / "eigen_benchmark/test_files.txt"
    p.write_text(p.read_text().replace(" 69 l", " 70 l", 1))
    with pytest.raises(ValueError, match="sha256 .* does not match the pinned"):
        split_files.download(tmp_path / "out2", ["eigen_benchmark"], base_url=mirror.as_uri())
    assert not (tmp_path / "out2/eigen_benchmark/test_files.txt").exists()
    with pytest.raises(ValueError, match="unknown split"):
        split_files.download(tmp_path / "out3", ["eigenn"])
    with pytest.raises(OSError, match="could not fetch"):
        split_files.download(tmp_path / "out4", ["eigen"], base_url=(tmp_path / "empty").as_uri())


def test_read_split_errors(tmp_path):
    with pytest.raises(
        FileNotFoundError, match=r"eigen/test_files.txt does not exist .*--download"
    ):
        split_files.read_split(tmp_path, "eigen")


def test_cli(splits_dir, tmp_path):
    ok = subprocess.run(
        [sys.executable, "-m", "dnet_jax.splits", "--verify", str(splits_dir)],
        capture_output=True,
        text=True,
    )
    assert (
        ok.returncode == 0
        and f"{len(split_files.SHA256)} of {len(split_files.SHA256)} split files ok" in ok.stdout
    )
    dl = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.splits",
            "--download",
            str(tmp_path / "d"),
            "--split",
            "eigen",
            "--base_url",
            splits_dir.as_uri(),
        ],
        capture_output=True,
        text=True,
    )
    assert dl.returncode == 0, dl.stderr
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.splits",
            "--download",
            str(tmp_path / "e"),
            "--split",
            "nope",
        ],
        capture_output=True,
        text=True,
    )
    assert (
        bad.returncode == 2
        and bad.stderr.startswith("error: unknown split")
        and "Traceback" not in bad.stderr
    )
    missing = subprocess.run(
        [sys.executable, "-m", "dnet_jax.splits", "--verify", str(tmp_path / "d")],
        capture_output=True,
        text=True,
    )
    assert missing.returncode == 1 and "missing:" in missing.stdout


def test_eval_split_file_and_splits_dir_rules(tmp_path):
    from dnet_jax.data.split_files import eval_split_file, resolve_splits_dir

    assert eval_split_file("S", "odom_9") == Path("S/odom/test_files_09.txt")
    assert eval_split_file("S", "odom_10") == Path("S/odom/test_files_10.txt")
    assert eval_split_file("S", "eigen") == Path("S/eigen/test_files.txt")
    assert resolve_splits_dir("", True, tmp_path) == tmp_path / "splits"  # the set's own
    assert resolve_splits_dir("", False, tmp_path) == Path("splits")  # KITTI: ./splits
    assert resolve_splits_dir("~/x", False, tmp_path) == Path.home() / "x"
