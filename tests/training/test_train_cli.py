"""``python -m dnet_jax.train`` end to end: checkpoint + TensorBoard events, SIGKILL and resume.

The runs share a persistent XLA compilation cache, so only the first one compiles.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from _train_helpers import env_with_cache, run_module, tiny_train_args

H, W = 64, 192


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from dnet_jax.data import synthetic_kitti

    root = tmp_path_factory.mktemp("syn")
    synthetic_kitti.generate(root, drives=3, frames=6, height=96, width=320, seed=3)
    return root


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    return env_with_cache(tmp_path_factory.mktemp("xla_cache"))


def train_args(data_root, log_dir, name, steps):
    return tiny_train_args(
        data_root,
        log_dir,
        height=H,
        width=W,
        steps=steps,
        save_step_frequency=2,
        model_name=name,
        log_frequency=1000,
    )


def leaves(path):
    from dnet_jax.weights.store import load_weights

    w = load_weights(path)
    return jax.tree_util.tree_leaves({"depth": w["depth"], "pose": w["pose"]})


@pytest.fixture(scope="module")
def uninterrupted(data_root, env, tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("runs")
    r = run_module(train_args(data_root, log_dir, "a", 4), env)
    assert r.returncode == 0, r.stderr[-3000:]
    return log_dir / "a"


@pytest.mark.slow  # trains in a child process
def test_end_to_end_writes_checkpoint_and_events(uninterrupted):
    run = uninterrupted
    assert sorted(p.name for p in (run / "models").iterdir() if p.name.isdigit()) == ["2", "4"]
    assert list((run / "train").glob("events.out.tfevents.*"))
    assert list((run / "val").glob("events.out.tfevents.*"))
    from tensorboardX.proto import event_pb2  # the event file holds our scalars
    import struct

    data = next((run / "train").glob("events.out.tfevents.*")).read_bytes()
    tags, off = set(), 0
    while off < len(data):
        (n,) = struct.unpack("<Q", data[off : off + 8])
        ev = event_pb2.Event.FromString(data[off + 12 : off + 12 + n])
        tags |= {v.tag for v in ev.summary.value}
        off += 12 + n + 4
    assert {"loss", "learning_rate", "loss/scale_0", "loss/scale_3"} <= tags
    assert (run / "metrics.jsonl").read_text().strip()
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves(run / "weights"))


@pytest.mark.slow  # trains, kills and resumes child processes
def test_sigkill_then_rerun_resumes_and_matches(uninterrupted, data_root, env, tmp_path):
    """SIGKILL after the step-2 checkpoint; the rerun resumes and ends equal to the uninterrupted run."""
    args = train_args(data_root, tmp_path, "b", 4)
    proc = subprocess.Popen(
        [sys.executable, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    ckpt = tmp_path / "b" / "models" / "2"
    deadline = time.time() + 900
    while (
        not (ckpt / "commit_success.txt").exists() and not (ckpt / "_CHECKPOINT_METADATA").exists()
    ):
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        assert time.time() < deadline, "no step-2 checkpoint in time"
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    r = run_module(args, env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming from step" in r.stdout + r.stderr
    resumed_from = int((r.stdout + r.stderr).split("resuming from step")[1].split()[0])
    assert resumed_from in (2, 4)
    diff = max(
        float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
        for a, b in zip(leaves(uninterrupted / "weights"), leaves(tmp_path / "b" / "weights"))
    )
    assert diff <= 1e-6, f"resumed from step {resumed_from}: max |Δparam| {diff}"


def test_bad_flag_one_line_error(env):
    r = run_module(["-m", "dnet_jax.train", "--height", "100"], env, timeout=120)
    assert r.returncode == 2
    assert (
        r.stderr.strip()
        .splitlines()[-1]
        .startswith("error: --height 100 is not a positive multiple of 32")
    )
    assert "Traceback" not in r.stderr


def test_unwritable_log_dir_fails_at_start(env, tmp_path, data_root):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = run_module(train_args(data_root, blocker, "x", 1), env, timeout=300)
    assert r.returncode == 2
    assert "--log_dir" in r.stderr and "Traceback" not in r.stderr


def test_dynamic_mask_dir_errors_name_the_flag_and_the_file(env, tmp_path, data_root):
    """A --dynamic_mask_dir that is no folder, or that lacks a training frame's mask: exit 2 with
    one line naming the flag or the missing file, before any step."""
    args = train_args(data_root, tmp_path / "runs", "m", 1)
    r = run_module(args + ["--dynamic_mask_dir", str(tmp_path / "none")], env, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: --dynamic_mask_dir")
    (tmp_path / "empty").mkdir()
    r = run_module(args + ["--dynamic_mask_dir", str(tmp_path / "empty")], env, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "missing files" in r.stderr and "image_02/0000000001.png" in r.stderr
