"""Disk faults: an unwritable log dir fails at start-up; a save that fails (disk full, I/O error at
the commit, a crash while retiring an old step) keeps the previous checkpoint loadable.

The tests run as root, for whom ``chmod`` blocks nothing and no read-only mount is at hand, so the
faults are made otherwise: the log dir is a path under a regular file, and the write failures are
injected where orbax writes (its JSON item writer raising ``ENOSPC`` half-way through a step, its
atomic commit rename raising ``EIO``, the clean-up of a retired step stopping half-way).
"""

from __future__ import annotations

import errno
import json
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from dnet_jax import train
from dnet_jax.training.checkpoint import TRASH_SUBDIR, Checkpointer, CheckpointError

from _train_helpers import POSECNN_S0, cli_args, env_with_cache, run_module, tiny_train_args


def state_at(step: int) -> dict:
    """A small TrainState-like pytree whose values encode the step."""
    return {
        "step": np.int32(step),
        "params": {
            "w": np.full((64, 32), float(step), np.float32),
            "b": np.arange(32, dtype=np.float32) * step,
        },
    }


def restore(ckpt: Checkpointer):
    return ckpt.restore_latest(
        jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), state_at(0)
        )
    )


def assert_only_step(directory: Path, step: int, steps=None):
    ckpt = Checkpointer(directory)  # a fresh process's view (also removes interrupted saves)
    try:
        assert ckpt.steps() == (steps or [step])
        state, meta, got = restore(ckpt)
        assert got == step == meta["step"]
        np.testing.assert_array_equal(state["params"]["w"], state_at(step)["params"]["w"])
        assert not [p for p in directory.iterdir() if ".orbax-checkpoint-tmp" in p.name]
    finally:
        ckpt.close()


def settle(directory: Path, quiet_s: float = 1.0, timeout: float = 30.0) -> None:
    """Wait until nothing under ``directory`` changes for ``quiet_s``: the writes a failed save
    left in flight (tensorstore's own threads) would otherwise race the next Checkpointer's
    clean-up in this process; a dying process takes them with it."""
    import time

    def snapshot():
        out = []
        for p in directory.rglob("*"):
            try:
                out.append((str(p), p.stat().st_size))
            except FileNotFoundError:
                pass
        return sorted(out)

    deadline = time.monotonic() + timeout
    last, since = snapshot(), time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.1)
        now = snapshot()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return


def one_line(msg: str) -> str:
    assert "\n" not in msg.strip(), msg
    return msg


def fail_at_start(log_dir: Path, data: Path) -> int:
    """``train.main`` with ``--log_dir log_dir`` (model ``m``) on ``data``, which it never reads."""
    return train.main(
        cli_args(
            log_dir=log_dir,
            model_name="m",
            data_path=data,
            height=64,
            width=192,
            weights_init="scratch",
        )
    )


# ------------------------------------------------------------------------------------------
# Unwritable log dir: at start-up, before any data is read or network built.


def test_log_dir_under_a_file_fails_at_start(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    rc = fail_at_start(blocker / "logs", tmp_path / "nodata")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("error: --log_dir: cannot write to ") and str(blocker) in err[-1], err
    assert "Traceback" not in "\n".join(err)
    assert not (tmp_path / "nodata").exists()  # it stopped before touching the dataset


def test_read_only_log_dir_fails_at_start(tmp_path, capsys, monkeypatch):
    real = Path.write_text

    def read_only(self, *a, **k):
        if self.name.startswith(".write_probe"):
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", read_only)
    rc = fail_at_start(tmp_path / "ro", tmp_path / "nodata")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert (
        err[-1]
        == f"error: --log_dir: cannot write to {tmp_path / 'ro' / 'm'} (Read-only file system)"
    ), err


# ------------------------------------------------------------------------------------------
# A save that fails keeps the previous checkpoint.


def test_disk_full_mid_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    ckpt = Checkpointer(tmp_path / "models", keep=3)
    ckpt.save(1, state_at(1), {"step": 1})

    async def full(self, x, directory):
        raise OSError(errno.ENOSPC, "No space left on device", str(directory))

    with monkeypatch.context() as m:  # the meta item's writer runs beside the arrays' writes
        m.setattr(ocp.handlers.JsonCheckpointHandler, "_save_fn", full)
        with pytest.raises(CheckpointError) as ei:
            ckpt.save(2, state_at(2), {"step": 2})
        settle(tmp_path / "models")
    msg = one_line(str(ei.value))
    assert "step 2" in msg and str(tmp_path / "models") in msg and "No space left on device" in msg
    assert [p.name for p in (tmp_path / "models").iterdir() if ".orbax-checkpoint-tmp" in p.name], (
        "the failed save should have left its temporary directory (what a crash leaves)"
    )
    ckpt.close()
    assert_only_step(tmp_path / "models", 1)
    # space is back: the next save works and retires nothing it should keep
    ckpt = Checkpointer(tmp_path / "models", keep=3)
    ckpt.save(2, state_at(2), {"step": 2})
    ckpt.close()
    assert_only_step(tmp_path / "models", 2, steps=[1, 2])


def test_io_error_at_commit_keeps_previous_checkpoint(tmp_path, monkeypatch):
    from orbax.checkpoint._src.path import atomicity

    ckpt = Checkpointer(tmp_path / "models", keep=3)
    ckpt.save(1, state_at(1), {"step": 1})

    async def broken_rename(src, dst):
        raise OSError(errno.EIO, "Input/output error", str(dst))

    with monkeypatch.context() as m:  # everything written, the atomic rename fails
        m.setattr(atomicity.async_path, "rename", broken_rename)
        with pytest.raises(CheckpointError) as ei:
            ckpt.save(2, state_at(2), {"step": 2})
        settle(tmp_path / "models")
    assert "Input/output error" in one_line(str(ei.value))
    ckpt.close()
    assert_only_step(tmp_path / "models", 1)


def test_crash_while_retiring_an_old_step_leaves_no_half_step(tmp_path, monkeypatch):
    """keep=2: saving step 3 retires step 1. A crash half-way through deleting it must not leave a
    half-deleted directory that still reads as step 1 (it is renamed out of the step list first)."""
    from dnet_jax.training import checkpoint as C

    ckpt = Checkpointer(tmp_path / "models", keep=2)
    ckpt.save(1, state_at(1), {"step": 1})
    ckpt.save(2, state_at(2), {"step": 2})

    class Crash(BaseException):
        pass

    def rmtree_then_crash(path, ignore_errors=False):
        files = sorted(p for p in Path(path).rglob("*") if p.is_file())
        assert files, "nothing to delete: the retired step was not moved to the trash"
        for p in files[: len(files) // 2]:
            p.unlink()
        raise Crash  # the process dies here

    with monkeypatch.context() as m:
        m.setattr(C.shutil, "rmtree", rmtree_then_crash)
        with pytest.raises(Crash):
            ckpt.save(3, state_at(3), {"step": 3})
    assert (
        tmp_path / "models" / TRASH_SUBDIR
    ).is_dir()  # the half-deleted remains are in the trash
    assert_only_step(tmp_path / "models", 3, steps=[2, 3])
    fresh = Checkpointer(tmp_path / "models", keep=2)
    for step in (2, 3):  # each listed step loads completely
        r = fresh.manager.restore(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()),
        )
        np.testing.assert_array_equal(r["state"]["params"]["b"], state_at(step)["params"]["b"])
    fresh.save(4, state_at(4), {"step": 4})  # the next save empties the trash
    fresh.close()
    assert not (tmp_path / "models" / TRASH_SUBDIR).exists()


def test_interrupted_saves_do_not_pile_up(tmp_path):
    """Temporary directories of killed saves are removed when the next run opens the directory."""
    ckpt = Checkpointer(tmp_path / "models")
    ckpt.save(1, state_at(1), {"step": 1})
    ckpt.close()
    for i in range(3):
        junk = tmp_path / "models" / f"2.orbax-checkpoint-tmp-{i}"
        (junk / "state").mkdir(parents=True)
        (junk / "state" / "blob").write_bytes(b"\0" * 1024)
    assert_only_step(tmp_path / "models", 1)


# ------------------------------------------------------------------------------------------
# The training command with a disk that fills at its second save (slow: trains).

FAULT = """
import errno, sys
import orbax.checkpoint as ocp
calls = {"n": 0}
real = ocp.handlers.JsonCheckpointHandler._save_fn
async def fill_up(self, x, directory):
    calls["n"] += 1
    if calls["n"] == 2:
        raise OSError(errno.ENOSPC, "No space left on device", str(directory))
    return await real(self, x, directory)
ocp.handlers.JsonCheckpointHandler._save_fn = fill_up
from dnet_jax.train import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_train_disk_full_one_line_then_resume(tmp_path, tmp_path_factory):
    import os
    from dnet_jax.data import synthetic_kitti

    data = tmp_path / "syn"
    synthetic_kitti.generate(data, drives=3, frames=6, height=96, width=320, seed=3)
    cache = (
        os.environ.get("DNET_JAX_TEST_XLA_CACHE")
        or tmp_path_factory.getbasetemp() / "reliability_xla_cache"
    )
    env = env_with_cache(Path(cache))
    args = tiny_train_args(
        data,
        tmp_path / "runs",
        module=False,
        model_name="full",
        steps=4,
        save_step_frequency=2,
        log_frequency=1000,
        **POSECNN_S0,
    )
    p = run_module(["-c", FAULT, *args], env)
    assert p.returncode == 2, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    models = tmp_path / "runs" / "full" / "models"
    assert (
        last.startswith(f"error: saving checkpoint step 4 under {models} failed: OSError: ")
        and "No space left on device" in last
        and last.endswith("(the previous checkpoint is kept)")
    ), last
    ckpt = Checkpointer(models)
    assert ckpt.steps() == [2]
    r = ckpt.manager.restore(
        2, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore())
    )
    assert int(r["state"]["step"]) == 2 and r["meta"]["step"] == 2
    ckpt.close()
    # space is back: the same command resumes from step 2 and finishes
    p = run_module(["-m", "dnet_jax.train", *args], env)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resuming from step 2" in p.stdout
    assert json.loads(p.stdout.strip().splitlines()[-1])["step"] == 4
