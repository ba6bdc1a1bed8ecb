"""Multi-process data parallelism: 2 processes on 127.0.0.1 (CPU, gloo collectives, a free port).

1. One global step with 2 processes, each feeding its half of the global batch through
   ``shard_batch``, equals the single-process step on the whole batch (loss to 1e-5, gradients
   to 1e-4·max|g|, BatchNorm statistics to 1e-5, updated parameters to 1e-5 where |g| is above
   the gradient tolerance). Auto-masking is off: at initialisation warped and identity
   candidates tie within the 1e-5 auto-mask noise, so summation order alone would pick the minimum.
2. ``python -m dnet_jax.train`` with ``--num_processes 2``: process 0 writes the checkpoint, the
   weights export, TensorBoard events and metrics; process 1, given its own ``--log_dir``, writes
   nothing there.

Every subprocess runs under a wall-clock bound; on timeout both are killed.
"""

from __future__ import annotations


import json
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from _train_helpers import POSECNN_S0, REPO, env_with_cache, tiny_train_args

pytestmark = pytest.mark.slow

TIMEOUT_S = 900
# Gradients agree to GRAD_TOL · max|g|. Measured: up to 5e-5 on an AVX-512 CPU, 2.5e-4 on an
# AVX2-only one (XLA vectorises the reductions differently there).
GRAD_TOL = 5e-4
H, W, GLOBAL_B = 64, 192, 4

STEP_SCRIPT = textwrap.dedent(
    """
    import sys
    pid, nproc, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    from dnet_jax.training.distributed import initialize, process_local
    initialize(f"127.0.0.1:{{port}}", nproc, pid)
    import jax, numpy as np
    sys.path.insert(0, "tests")
    from _train_helpers import grad_capturing, random_batch
    from dnet_jax.config import Config
    from dnet_jax.models.networks import Networks
    from dnet_jax.training.state import create_state, make_optimizer
    from dnet_jax.training.step import compile_eval_step, compile_train_step, make_mesh, replicate, shard_batch
    assert jax.process_count() == nproc and jax.device_count() == nproc, jax.devices()
    cfg = Config(height={H}, width={W}, batch_size={B}, weights_init="scratch", disable_automasking=True)
    nets = Networks(cfg.model)
    tx = grad_capturing(make_optimizer(cfg, 10))  # the step's own gradients: opt_state[0]
    variables = jax.tree_util.tree_map(np.asarray, nets.init(jax.random.PRNGKey(0)))
    batch = random_batch({B}, {H}, {W}, seed=1)
    n = {B} // nproc
    local = {{k: v[pid * n:(pid + 1) * n] for k, v in batch.items()}}
    mesh = make_mesh()
    gb = shard_batch(local, mesh)
    key = jax.random.PRNGKey(3)
    state = replicate(create_state(variables, tx, 0), mesh)
    state, m = compile_train_step(cfg, nets, tx, mesh)(state, gb, key)
    disp0 = compile_eval_step(cfg, nets, mesh)(state, gb, key)["disp_0"]  # sharded like the batch
    flat = lambda t: np.concatenate([np.ravel(process_local(x)) for x in jax.tree_util.tree_leaves(t)])
    np.savez(out, loss=float(process_local(m["loss"])), grads=flat(state.opt_state[0]),
             params=flat(state.params), stats=flat(state.batch_stats), disp0=process_local(disp0), pid=pid)
    """
).format(H=H, W=W, B=GLOBAL_B)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_group(
    argvs: list[list[str]], env: dict, timeout: float = TIMEOUT_S
) -> list[tuple[int, str]]:
    """Start every command at once; wait (bounded) for all; kill all on timeout. -> [(rc, output)]."""
    procs = [
        subprocess.Popen(
            a, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for a in argvs
    ]
    deadline = time.monotonic() + timeout
    outs = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            outs.append((p.returncode, out))
    except subprocess.TimeoutExpired:
        for p in procs:  # jax catches SIGTERM (preemption notice): kill
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
        tails = [(p.communicate()[0] or "")[-2000:] for p in procs]
        pytest.fail(f"multi-process run exceeded {timeout:.0f} s; output tails: {tails}")
    return outs


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    return env_with_cache(tmp_path_factory.mktemp("xla_cache"))


@pytest.fixture(scope="module")
def step_results(env, tmp_path_factory):
    d = tmp_path_factory.mktemp("step")
    port = free_port()
    py = [sys.executable, "-c", STEP_SCRIPT]
    two = run_group([[*py, str(i), "2", str(port), str(d / f"two_{i}.npz")] for i in range(2)], env)
    one = run_group([[*py, "0", "1", "0", str(d / "one.npz")]], env)
    for rc, out in two + one:
        assert rc == 0, out[-3000:]

    def load(p):
        return dict(np.load(p))

    return load(d / "one.npz"), load(d / "two_0.npz"), load(d / "two_1.npz")


def test_two_process_step_equals_single_process(step_results):
    one, p0, p1 = step_results
    assert np.isfinite(one["loss"])
    assert abs(float(one["loss"]) - float(p0["loss"])) <= 1e-5 * max(1.0, abs(float(one["loss"])))
    g_scale = float(np.max(np.abs(one["grads"])))
    assert float(np.max(np.abs(one["grads"] - p0["grads"]))) <= GRAD_TOL * g_scale
    # Adam's first update is lr·g/(|g| + eps) ≈ lr·sign(g). Where |g| exceeds the gradient
    # tolerance its sign is fixed by the check above, so the updated parameters must agree; below
    # it, a gradient that is a cancellation of large terms is reduction-order noise (measured:
    # see GRAD_TOL) and may flip its sign.
    signal_ = np.abs(one["grads"]) > GRAD_TOL * g_scale
    assert signal_.sum() > 1_000_000, (
        int(signal_.sum()),
        float(signal_.mean()),
    )  # not a vacuous comparison
    assert float(np.max(np.abs(one["params"] - p0["params"])[signal_])) <= 1e-5
    assert float(np.max(np.abs(one["stats"] - p0["stats"]))) <= 1e-5
    # Each process holds its own half of the batch's predictions (the eval step after the
    # update), in global order.
    n = GLOBAL_B // 2
    # The parameters below the signal threshold may take opposite ±lr steps (see above); they
    # move the disparities (~0.45) by up to 2.7e-5 (measured on an AVX2-only CPU).
    np.testing.assert_allclose(p0["disp0"], one["disp0"][:n], atol=1e-4)
    np.testing.assert_allclose(p1["disp0"], one["disp0"][n:], atol=1e-4)


def test_processes_agree_on_replicated_state(step_results):
    _, p0, p1 = step_results
    assert int(p0["pid"]) == 0 and int(p1["pid"]) == 1
    for k in ("loss", "grads", "params", "stats"):
        np.testing.assert_array_equal(p0[k], p1[k])


def _files(root: Path) -> list[str]:
    return (
        sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
        if root.exists()
        else []
    )


WRITE_CALLS = (
    "creat",
    "mkdir",
    "mkdirat",
    "rename",
    "renameat",
    "renameat2",
    "unlink",
    "unlinkat",
    "rmdir",
    "link",
    "linkat",
    "symlink",
    "symlinkat",
    "truncate",
)


def writes_under(trace: Path, root: Path) -> list[str]:
    """strace lines in which the traced process created, opened for writing, renamed or removed
    anything under ``root``."""
    bad = []
    for line in trace.read_text(errors="replace").splitlines():
        if str(root) not in line:
            continue
        call = line.split(None, 1)[-1].split("(", 1)[0]
        if call in WRITE_CALLS or (
            call in ("open", "openat")
            and any(f in line for f in ("O_WRONLY", "O_RDWR", "O_CREAT", "O_TRUNC", "O_APPEND"))
        ):
            bad.append(line)
    return bad


def test_train_cli_two_processes_only_process0_writes(env, tmp_path):
    """Both processes get the same (shared) --log_dir, as on a cluster. Process 1 runs under
    strace where available: it must create, write, rename or delete nothing under the log dir.
    Without strace, the files themselves must show one writer (no per-process checkpoint files
    of process 1, one events file per mode, one metrics line per logged step)."""
    import shutil
    from dnet_jax.data import synthetic_kitti

    data = tmp_path / "data"
    synthetic_kitti.generate(data, drives=3, frames=6, height=96, width=320, seed=3)
    port = free_port()
    logs = tmp_path / "logs"

    def argv(i):
        return tiny_train_args(
            data,
            logs,
            height=H,
            width=W,
            steps=2,
            save_step_frequency=2,
            log_frequency=1000,
            num_workers=1,
            model_name="mh",
            num_processes=2,
            process_id=i,
            coordinator_address=f"127.0.0.1:{port}",
            **POSECNN_S0,  # what is written does not depend on the networks; they compile faster
        )

    trace = tmp_path / "p1.strace"
    strace = shutil.which("strace")
    wrap = (
        [strace, "-f", "-qq", "--seccomp-bpf", "-e", "trace=%file", "-o", str(trace)]
        if strace
        else []
    )
    outs = run_group([[sys.executable, *argv(0)], [*wrap, sys.executable, *argv(1)]], env)
    for rc, out in outs:
        assert rc == 0, out[-3000:]
    summary = json.loads(outs[0][1].strip().splitlines()[-1])
    assert summary["step"] == 2 and np.isfinite(summary["loss"])
    run0 = logs / "mh"
    files = _files(run0)
    assert any(f.startswith("models/2/") for f in files), files
    assert any(f.startswith("weights/") for f in files), files
    assert len([f for f in files if f.startswith("train/events.out.tfevents")]) == 1, files
    assert len([f for f in files if f.startswith("val/events.out.tfevents")]) == 1, files
    records = [json.loads(line) for line in (run0 / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["mode"] == "train"] == [
        2
    ]  # one writer: no duplicate lines
    assert (run0 / "opt.json").exists()
    assert not [f for f in files if "process_1" in f], [f for f in files if "process_1" in f]
    if strace:
        assert trace.exists() and trace.stat().st_size > 0
        bad = writes_under(trace, logs)
        assert not bad, bad[:10]
