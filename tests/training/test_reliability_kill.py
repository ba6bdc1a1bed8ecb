"""Kill and resume: ``python -m dnet_jax.train`` SIGKILLed at 10 random moments loses nothing.

One uninterrupted run (the reference) and one chain of runs of the same command: each run of the
chain is SIGKILLed at a moment drawn from a seeded RNG, then the command is rerun, 10 times; the
11th run finishes. Three kinds of moment:

* ``mid_write``: the run's 1st (or 2nd) checkpoint save has created orbax's temporary step
  directory (``<step>.orbax-checkpoint-tmp-*``); kill 0-20 ms later, while it is being written;
* ``after_commit``: the run's 1st save has been renamed into place; kill 0-0.5 s later (retiring
  an old step, exporting ``weights/``, or computing the next step);
* ``timed``: 5-90 % of the last measured start-up time (process start to first save) after the
  process started (importing, building the networks, restoring, loading the compiled step).

Modes that let a run commit steps are drawn only while enough steps remain for the kills still to
come, so the kills spread over the whole run and no run can finish before its kill.

After every kill each step directory on disk is loaded with orbax (nothing unreadable), the rerun
must resume from the newest committed step (nothing committed lost; at most the step being saved,
i.e. one save interval, is recomputed), and the final state (params, BatchNorm statistics, Adam
moments) must equal the reference run's to 1e-6. The kill points and losses are printed (``-s``)
and written to ``<tmp>/kill_report.json``.

The config is reduced to keep the test's wall time modest (posecnn pose network, scale 0 only,
frames 0 and 1, 64x192, batch 2): the checkpoint/resume machinery under test does not depend on
the architecture. A persistent XLA cache makes every run after the first skip compilation.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _train_helpers import POSECNN_S0, REPO, env_with_cache, tiny_train_args

pytestmark = pytest.mark.slow

H, W = 64, 192
STEPS = 8
SAVE_EVERY = 1
N_KILLS = 10
SEED = 20250607
TMP_MARK = ".orbax-checkpoint-tmp"
RUN_TIMEOUT = 600.0


def train_argv(data_root: Path, log_dir: Path, name: str) -> list[str]:
    return tiny_train_args(
        data_root,
        log_dir,
        height=H,
        width=W,
        steps=STEPS,
        save_step_frequency=SAVE_EVERY,
        model_name=name,
        log_frequency=1000,
        **POSECNN_S0,
    )


def committed_steps(models: Path) -> list[int]:
    if not models.is_dir():
        return []
    return sorted(int(p.name) for p in models.iterdir() if p.is_dir() and p.name.isdigit())


def tmp_steps(models: Path) -> set[str]:
    if not models.is_dir():
        return set()
    try:
        return {p.name for p in models.iterdir() if TMP_MARK in p.name}
    except FileNotFoundError:  # a directory renamed while listing
        return set()


def tmp_step_number(name: str) -> int:
    return int(name.split(".")[0])


def load_every_step(models: Path) -> dict[int, dict]:
    """Restore every committed step with the project's Checkpointer; fail naming any unreadable one."""
    import jax
    import orbax.checkpoint as ocp

    from dnet_jax.training.checkpoint import Checkpointer

    ckpt = Checkpointer(models)
    out = {}
    try:
        for step in ckpt.steps():
            try:
                r = ckpt.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()
                    ),
                )
            except Exception as e:  # noqa: BLE001 - the assertion names it
                pytest.fail(
                    f"checkpoint step {step} under {models} is unreadable: {type(e).__name__}: {e}"
                )
            state, meta = r["state"], dict(r["meta"])
            assert int(np.asarray(state["step"])) == step == meta["step"], (step, meta)
            leaves = jax.tree_util.tree_leaves(state)
            assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves), (
                f"step {step}: non-finite values"
            )
            out[step] = state
    finally:
        ckpt.close()
    return out


def flat(state) -> dict[str, np.ndarray]:
    import jax

    return {
        jax.tree_util.keystr(k): np.asarray(v)
        for k, v in jax.tree_util.tree_leaves_with_path(state)
    }


def resumed_from(log_text: str) -> int | None:
    """The step a run said it resumed from (None: it did not get that far, or started afresh)."""
    m = re.search(r"resuming from step (\d+)", log_text)
    return int(m.group(1)) if m else None


def xla_cache(tmp_path_factory) -> Path:
    """One persistent XLA cache for the session's reliability tests (the disk test reuses the
    same program); ``DNET_JAX_TEST_XLA_CACHE`` keeps one across sessions."""
    return Path(
        os.environ.get("DNET_JAX_TEST_XLA_CACHE")
        or tmp_path_factory.getbasetemp() / "reliability_xla_cache"
    )


class Run:
    """One ``python -m dnet_jax.train`` process with its output in a file (unbuffered)."""

    def __init__(self, argv, env, log_file: Path):
        self.log_file = log_file
        self.fh = open(log_file, "w")
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, *argv], env=env, stdout=self.fh, stderr=subprocess.STDOUT, cwd=REPO
        )

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def text(self) -> str:
        if not self.fh.closed:
            self.fh.flush()
        return self.log_file.read_text()

    def wait(self, timeout=RUN_TIMEOUT) -> int:
        rc = self.proc.wait(timeout=timeout)
        self.fh.close()
        return rc

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=60)
        self.fh.close()


def wait_for(run: Run, cond, what: str, poll=0.005):
    deadline = time.monotonic() + RUN_TIMEOUT
    while not cond():
        if run.proc.poll() is not None:
            pytest.fail(
                f"the run ended (rc {run.proc.returncode}) before {what}:\n{run.text()[-3000:]}"
            )
        if time.monotonic() > deadline:
            run.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(poll)


def choose(
    rng: np.random.Generator, remaining: int, kills_left: int, t_start: float | None
) -> dict:
    """The next kill moment, drawn from ``rng``. Modes that let the run commit a step are offered
    only while more than ~0.7 steps per kill still to come remain, so that the kills spread over
    the whole run instead of piling up at its end, and the run can never finish before the kill."""
    may_progress = remaining - 1 > 0.7 * kills_left
    modes = ["mid_write", "timed"] + (["mid_write_2nd", "after_commit"] if may_progress else [])
    if t_start is None:
        modes = ["mid_write"]  # the first kill also measures the start-up time 'timed' uses
    mode = str(rng.choice(modes))
    u = float(rng.uniform())
    if mode == "after_commit":  # the 1st commit of the run, then 0-0.5 s
        return {"mode": mode, "j": 1, "delay_s": round(0.5 * u, 3)}
    if mode == "timed":  # 5-90 % of the last measured start-up (to the first save)
        frac = 0.05 + 0.85 * u
        return {
            "mode": mode,
            "frac_of_startup": round(frac, 3),
            "delay_s": round(frac * t_start, 3),
        }
    j = 2 if mode == "mid_write_2nd" else 1  # the j-th save's temporary dir, then 0-20 ms
    return {"mode": "mid_write", "j": j, "delay_s": round(0.02 * u, 4)}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from dnet_jax.data import synthetic_kitti

    root = tmp_path_factory.mktemp("syn_kill")
    synthetic_kitti.generate(root, drives=3, frames=6, height=96, width=320, seed=3)
    return root


def test_sigkill_ten_times_loses_nothing(data_root, tmp_path_factory, tmp_path):
    t_test = time.monotonic()
    env = env_with_cache(xla_cache(tmp_path_factory), PYTHONUNBUFFERED="1")
    rng = np.random.default_rng(SEED)
    runs_dir = tmp_path / "runs"

    # The reference: uninterrupted. Once its first checkpoint exists the programs are in the
    # cache, and the chain starts beside it.
    ref = Run(train_argv(data_root, runs_dir, "reference"), env, tmp_path / "reference.log")
    ref_models = runs_dir / "reference" / "models"
    wait_for(ref, lambda: committed_steps(ref_models), "the reference's first checkpoint", poll=0.2)

    models = runs_dir / "chain" / "models"
    argv = train_argv(data_root, runs_dir, "chain")
    kills, t_start = [], None
    for i in range(N_KILLS + 1):
        before = committed_steps(models)
        newest = before[-1] if before else 0
        tmp_before = tmp_steps(models)
        run = Run(argv, env, tmp_path / f"chain_{i:02d}.log")
        if i == N_KILLS:  # the last run finishes
            rc = run.wait()
            text = run.text()
            assert rc == 0, text[-3000:]
            assert resumed_from(text) == (newest or None), (resumed_from(text), newest)
            break
        plan = choose(rng, STEPS - newest, N_KILLS - i - 1, t_start)
        seen_tmp: list[str] = []
        if plan["mode"] == "mid_write":

            def cond():
                new = sorted(tmp_steps(models) - tmp_before - set(seen_tmp))
                seen_tmp.extend(new)
                return len(seen_tmp) >= plan["j"]

            wait_for(run, cond, f"save {plan['j']} of run {i}")
            if plan["j"] == 1:
                t_start = run.elapsed()
            time.sleep(plan["delay_s"])
        elif plan["mode"] == "after_commit":
            first_tmp: list[float] = []

            def cond():
                if not first_tmp and tmp_steps(models) - tmp_before:
                    first_tmp.append(run.elapsed())
                return len(set(committed_steps(models)) - set(before)) >= plan["j"]

            wait_for(run, cond, f"commit {plan['j']} of run {i}")
            if first_tmp:
                t_start = first_tmp[0]
            time.sleep(plan["delay_s"])
        else:
            while run.elapsed() < plan["delay_s"]:
                assert run.proc.poll() is None, run.text()[-3000:]
                time.sleep(0.005)
        t_kill = run.elapsed()
        run.kill()
        assert run.proc.returncode == -signal.SIGKILL
        text = run.text()

        after = committed_steps(models)
        leftovers = sorted(tmp_steps(models) - tmp_before)
        in_flight = [tmp_step_number(n) for n in leftovers if tmp_step_number(n) not in after]
        newest_after = after[-1] if after else 0
        # the run itself resumed from the newest committed step of the previous kill
        got = resumed_from(text)
        if got is not None:
            assert got == newest, (
                f"run {i} resumed from {got}, the newest committed step was {newest}"
            )
        # every step on disk loads, and its content is the step it claims
        loaded = load_every_step(models)
        assert sorted(loaded) == after
        del loaded
        # the step that was being computed/saved when killed is the only work lost
        last_done = max([newest_after] + in_flight)
        lost = last_done - newest_after
        assert lost <= SAVE_EVERY, (lost, in_flight, after)
        phase = (
            "mid-checkpoint-write"
            if in_flight
            else "after a commit (retiring a step / exporting weights / next step)"
            if newest_after > newest
            else "start-up (import, init, restore, compile, first step)"
        )
        kills.append(
            {
                "kill": i + 1,
                **plan,
                "t_kill_s": round(t_kill, 2),
                "phase": phase,
                "resumed_from": got,
                "committed_before": newest,
                "committed_after_kill": after,
                "interrupted_save_of_step": in_flight or None,
                "steps_lost": lost,
            }
        )

    assert len(kills) == N_KILLS
    assert not tmp_steps(models), "temporary directories of interrupted saves were left behind"
    assert not any((models / "_deleted").glob("*")), "retired steps were left in _deleted/"
    resumes = [k for k in kills if k["committed_before"] > 0]
    assert sum(k["resumed_from"] is not None for k in resumes) >= len(resumes) // 2, (
        "too few reruns got as far as resuming: the kills are too early to test resumption"
    )

    rc = ref.wait()
    assert rc == 0, ref.text()[-3000:]
    summary_ref = json.loads(ref.text().strip().splitlines()[-1])
    summary_chain = json.loads(
        (tmp_path / f"chain_{N_KILLS:02d}.log").read_text().strip().splitlines()[-1]
    )
    assert summary_chain["step"] == summary_ref["step"] == STEPS

    final_ref = load_every_step(ref_models)[STEPS]
    final_chain = load_every_step(models)[STEPS]
    a, b = flat(final_ref), flat(final_chain)
    assert a.keys() == b.keys()
    worst = 0.0
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=0, atol=1e-6, err_msg=k)
        if a[k].dtype.kind == "f":
            worst = max(worst, float(np.max(np.abs(b[k] - a[k]), initial=0.0)))

    report = {
        "seed": SEED,
        "steps": STEPS,
        "save_every": SAVE_EVERY,
        "kills": kills,
        "mid_write_kills": sum(k["phase"] == "mid-checkpoint-write" for k in kills),
        "max_steps_lost": max(k["steps_lost"] for k in kills),
        "final_loss": {"reference": summary_ref["loss"], "killed_10x": summary_chain["loss"]},
        "max_abs_param_diff": worst,
        "unreadable_checkpoints": 0,
        "test_wall_s": round(time.monotonic() - t_test, 1),
    }
    assert report["mid_write_kills"] >= 1, "no kill landed mid-checkpoint-write"
    out = tmp_path / "kill_report.json"
    out.write_text(json.dumps(report, indent=1))
    print(f"\nkill report ({out}):")
    for k in kills:
        print(
            f"  kill {k['kill']:2d}: {k['mode']:12s} t={k['t_kill_s']:6.2f}s  {k['phase']:<66s} "
            f"committed {k['committed_before']}->{k['committed_after_kill'][-1:] or [0]}  "
            f"interrupted save {k['interrupted_save_of_step']}  steps lost {k['steps_lost']}"
        )
    print(
        f"  final loss reference {summary_ref['loss']:.6f}, killed 10x {summary_chain['loss']:.6f}; "
        f"max |param diff| {worst:.2e}; wall {report['test_wall_s']} s"
    )
