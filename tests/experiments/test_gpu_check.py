"""``experiments/gpu_check.sh --dry_run``: the GPU check's steps on the CPU at CI sizes, its files
under ``$OUT`` and a summary whose pass/fail follow from the figures."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from _train_helpers import REPO, env_with_cache

pytestmark = pytest.mark.slow  # runs the GPU check's dry run (benchmarks in a child)

SCRIPT = REPO / "experiments" / "gpu_check.sh"
FILES = {"gpu_check.log", "nvidia-smi.txt", "bench_infer.json", "bench_train.json", "summary.json"}


def gpu_check(tmp_path, *args, timeout=900):
    env = env_with_cache(
        tmp_path / "xla", OUT=str(tmp_path / "out"), TMPDIR=str(tmp_path), PYTHON=sys.executable
    )
    return subprocess.run(
        ["bash", str(SCRIPT), *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gpu_check")
    return gpu_check(tmp, "--dry_run"), tmp / "out"


def test_dry_run_writes_what_the_device_tool_brings_back(dry_run):
    r, out = dry_run
    assert r.returncode == 0, r.stderr[-3000:]
    files = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert files == FILES
    # What comes back from $OUT: at most 8 files of 16 MiB, names of letters, digits and ._-
    for name in files:
        assert re.fullmatch(r"[A-Za-z0-9._-]+", name) and (out / name).stat().st_size < 16 << 20
    log = (out / "gpu_check.log").read_text()
    assert "pyproject dependencies missing here:" in log and "train: exit 0" in log


def test_dry_run_measures_each_section(dry_run):
    r, out = dry_run
    assert r.returncode == 0, r.stderr[-3000:]
    infer = json.loads((out / "bench_infer.json").read_text())
    train = json.loads((out / "bench_train.json").read_text())
    assert infer["config"]["quick"] and infer["config"]["inference_batches"] == [2]
    assert infer["machine"]["device_kind"] == "cpu"
    rec = infer["depth_inference"]["batches"]["2"]
    assert rec["images_per_s"] > 0 and infer["depth_inference"]["precision"] == "f32"
    assert list(train["train_step"]["runs"]) == ["dgc_loss_weight=0"]
    assert train["train_step"]["batch"] == 2
    assert train["train_step"]["runs"]["dgc_loss_weight=0"]["samples_per_s"] > 0
    ip = train["input_pipeline"]
    assert ip["samples_per_s"] > 0 and ip["loaded_over_cached"] > 0 and ip["batch"] == 2


def test_summary_follows_from_the_figures(dry_run):
    r, out = dry_run
    assert r.returncode == 0, r.stderr[-3000:]
    infer = json.loads((out / "bench_infer.json").read_text())
    train = json.loads((out / "bench_train.json").read_text())
    s = json.loads((out / "summary.json").read_text())
    targets = infer["targets"]
    train_sps = train["train_step"]["runs"]["dgc_loss_weight=0"]["samples_per_s"]
    want = {  # name: (figure, target, figure meets target)
        "inference_images_per_s": (
            infer["depth_inference"]["batches"]["2"]["images_per_s"],
            targets["gpu_images_per_s_b64_bf16"],
            lambda f, t: f >= t,
        ),
        "train_samples_per_s": (
            train_sps,
            targets["gpu_train_samples_per_s_b12"],
            lambda f, t: f >= t,
        ),
        "pipeline_samples_per_s": (
            train["input_pipeline"]["samples_per_s"],
            train_sps,
            lambda f, t: f >= t,
        ),
        "loaded_over_cached": (
            train["input_pipeline"]["loaded_over_cached"],
            targets["loaded_over_cached"],
            lambda f, t: f <= t,
        ),
    }
    assert targets["gpu_images_per_s_b64_bf16"] == 3000.0
    assert targets["gpu_train_samples_per_s_b12"] == 220.0
    rows = {row["name"]: row for row in s["checks"]}
    assert set(rows) == set(want)
    for name, (figure, target, meets) in want.items():
        row = rows[name]
        assert (row["figure"], row["target"]) == (figure, target), name
        assert row["pass"] is meets(figure, target), name
    assert s["all_pass"] is all(row["pass"] for row in rows.values())
    assert not rows["inference_images_per_s"]["pass"]  # 2-core CPU: far from 3000 images/s
    assert s["mode"] == "dry_run" and s["steps_ok"] is True
    assert s["inference"] == {"batch": 2, "hw": [192, 640]} and s["train"]["batch"] == 2


@pytest.mark.parametrize("args", [["--bogus"], ["--dry_run", "extra"]])
def test_bad_flag_is_one_line_and_exit_2(tmp_path, args):
    r = gpu_check(tmp_path, *args, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("error: unknown flag") and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "out").exists()
