"""``dnet_jax.bench`` and ``dnet_jax.benchmarks``: the pieces at tiny sizes, the peer's command,
and the CLI's one-JSON-object contract."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _train_helpers import REPO, env_with_cache
from dnet_jax.bench import main, parse
from dnet_jax.benchmarks import peer
from dnet_jax.benchmarks.depth_inference import depth_model
from dnet_jax.benchmarks.dgc_latency import road_depth
from dnet_jax.benchmarks.layout import naive_decoder
from dnet_jax.benchmarks.machine import cpu_simd
from dnet_jax.benchmarks.peer import peer_ratios
from dnet_jax.benchmarks.suite import plan
from dnet_jax.benchmarks.xla_analysis import flops_of, hlo_census, memory_of

pytestmark = pytest.mark.slow  # runs the benchmark suite at CI sizes in child processes

HLO = """HloModule m

%fused_computation (p: f32[2,2]) -> f32[4,2] {
  %p = f32[2,2]{1,0} parameter(0)
  %transpose.0 = f32[2,2]{0,1} transpose(%p), dimensions={1,0}
  %pad.1 = f32[4,2]{1,0} pad(%p, %c), padding=1_1x0_0
  ROOT %concatenate.0 = f32[4,2]{1,0} concatenate(%transpose.0, %p), dimensions={0}
}

ENTRY %main.2 (x.1: f32[2,2]) -> f32[4,2] {
  %x.1 = f32[2,2]{1,0} parameter(0)
  %copy.3 = f32[2,2]{0,1} copy(%x.1)
  %transpose.9 = f32[2,2]{1,0} transpose(%copy.3), dimensions={1,0}
  ROOT %f = f32[4,2]{1,0} fusion(%transpose.9), kind=kLoop, calls=%fused_computation
}
"""


def test_cpu_simd_reads_the_flags_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nmodel name\t: AMD EPYC\n"
        "flags\t\t: fpu sse avx2 fma avx512f avx512_bf16 sha_ni\n"
        "processor\t: 1\nflags\t\t: fpu avx\n"
    )
    assert cpu_simd(str(info)) == ["fma", "avx2", "avx512f", "avx512_bf16"]
    info.write_text("flags\t\t: fpu sse avx avx2 fma\n")
    assert cpu_simd(str(info)) == ["fma", "avx2"]
    assert cpu_simd(str(tmp_path / "absent")) == []


def test_hlo_census_counts_fused_and_unfused():
    c = hlo_census(HLO)
    assert c["total"] == {"transpose": 2, "pad": 1, "concatenate": 1, "copy": 1, "fusion": 1}
    assert c["unfused"] == {"transpose": 1, "copy": 1, "fusion": 1}


def test_naive_decoder_equals_shipped_decoder():
    """The literal reference form (materialised up2 + concat + reflect pad + VALID conv) and the
    shipped polyphase / border-corrected decoder agree on the same weights."""
    nets, variables = depth_model()
    x = jnp.asarray(np.random.default_rng(0).uniform(size=(1, 64, 96, 3)), jnp.float32)
    enc = {
        "params": variables["params"]["depth"]["encoder"],
        "batch_stats": variables["batch_stats"]["depth"]["encoder"],
    }
    feats = nets.encoder.apply(enc, x, train=False)
    dec = variables["params"]["depth"]["decoder"]
    shipped = jax.jit(lambda p, f: nets.decoder.apply({"params": p}, f))(dec, feats)
    naive = jax.jit(naive_decoder)(dec, feats)
    for s, (a, b) in enumerate(zip(shipped, naive)):
        assert a.shape == b.shape == (1, 64 >> s, 96 >> s, 1)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)


def test_memory_and_flops_of_a_matmul():
    n = 256
    a = jnp.ones((n, n), jnp.float32)
    compiled = jax.jit(jnp.matmul).lower(a, a).compile()
    assert flops_of(compiled) == pytest.approx(2 * n**3, rel=0.01)
    mem = memory_of(compiled)
    assert mem["argument_mib"] == pytest.approx(2 * n * n * 4 / 2**20, rel=0.01)
    assert mem["output_mib"] == pytest.approx(n * n * 4 / 2**20, rel=0.01)
    assert mem["buffers_mib"] >= mem["argument_mib"] + mem["output_mib"] - 0.01
    assert mem["peak_mib"] >= mem["buffers_mib"]


def test_road_depth_puts_the_ground_165m_below():
    d, K = road_depth(48, 160, seed=0)
    v = 40  # a row below the horizon (cy = 24): depth · (v − cy) / fy is the camera height
    y = d[0, v] * (v - K[1, 2]) / K[1, 1]
    y = y[d[0, v] < 40.0]
    assert y.size and np.allclose(y, 1.65, rtol=0.03)


def run_bench(tmp_path, *args, **env):
    """``python -m dnet_jax.bench ARGS`` in a subprocess with its own compile cache."""
    return subprocess.run(
        [sys.executable, "-m", "dnet_jax.bench", *args],
        cwd=REPO,
        env=env_with_cache(tmp_path / "xla", **env),
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_cli_quick_dgc_prints_one_json_object(tmp_path):
    r = run_bench(tmp_path, "--quick", "--only", "dgc", MALLOC_ARENA_MAX="2")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert res["machine"]["jax"] == jax.__version__ and res["machine"]["device_kind"]
    assert res["machine"]["allocator_env"]["MALLOC_ARENA_MAX"] == "2"
    assert res["config"]["quick"] is True
    for size in ("375x1242", "192x640"):
        for key in ("dgc", "dgc_robust"):
            rec = res[key][size]
            assert rec["median_ms"] > 0 and rec["runs"] == res["config"]["dgc_repeats"]
            assert abs(rec["scale"] - 1.0) < 0.05  # the scene's camera is 1.65 m up: f_t ≈ 1
        # Pitched, rolled, walled and noisy: the robust method within 1 %, the paper's not.
        hard = res["dgc_robust"][size]["tilted_walls_noise"]
        assert hard["valid"] and abs(hard["scale"] - 1.0) < 0.01
    assert res["summary"]["dgc_375x1242_ms"] == res["dgc"]["375x1242"]["median_ms"]
    assert res["summary"]["dgc_robust_375x1242_ms"] == res["dgc_robust"]["375x1242"]["median_ms"]


def test_cli_bad_flag_is_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "dnet_jax.bench", "--workers", "-1"],
        cwd=REPO,
        env=env_with_cache(tmp_path / "xla"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "--workers -1" in r.stderr


def test_cli_quick_predict_reports_video_throughput(tmp_path):
    r = run_bench(tmp_path, "--quick", "--only", "predict")
    assert r.returncode == 0, r.stderr[-2000:]
    rec = json.loads(r.stdout)["predict_video"]
    assert rec["input"].startswith(f"{json.loads(r.stdout)['config']['predict_frames']} frames")
    assert rec["frames_per_s"] > 0
    split = rec["per_batch_ms"]
    assert split["encoder"] > 0 and split["dgc"] > 0


def test_peer_ratios_are_measured_against_the_peer():
    res = {
        "config": {"precision": "f32"},
        "depth_inference": {"batches": {"1": {"median_ms": 50.0}, "8": {"median_ms": 400.0}}},
        "dgc": {"375x1242": {"median_ms": 5.0}},
        "train_step": {"runs": {"dgc_loss_weight=0": {"samples_per_s": 0.9}}},
        "peer": {
            "depth_inference": {"f32/1": {"median_ms": 100.0}, "bf16/1": {"median_ms": 1.0}},
            "dgc": {"375x1242": {"median_ms": 700.0}},
            "train_step": {"samples_per_s": 1.2},
        },
    }
    assert peer_ratios(res) == {
        "depth_f32_b1_speedup": 2.0,  # 100 ms against 50: dnet_jax twice as fast
        "dgc_375x1242_speedup": 140.0,
        "train_step_speedup": 0.75,  # 0.9 against 1.2 samples/s: slower
    }
    res["train_alternated"] = {"speedup_median": 1.1}  # the steps alternated, round by round
    ratios = peer_ratios(res)
    assert ratios["train_step_speedup"] == 1.1
    assert ratios["train_step_speedup_first"] == 0.75
    res["depth_inference"]["alternated"] = {"speedup_median": {"1": 1.5}}  # inference too
    ratios = peer_ratios(res)
    assert ratios["depth_f32_b1_speedup"] == 1.5
    assert ratios["depth_f32_b1_speedup_first"] == 2.0


class _Clock:
    """A stand-in for the ``time`` module of ``dnet_jax.benchmarks.timing``: ``advance(s)`` is the
    only thing that moves it, so a timed call lasts exactly what the test says, whatever the load
    of the machine running the test."""

    def __init__(self):
        self.now = 0.0

    def advance(self, seconds):
        self.now += seconds

    def perf_counter(self):
        return self.now

    def process_time(self):
        return self.now


@pytest.fixture()
def clock(monkeypatch):
    from dnet_jax.benchmarks import timing

    c = _Clock()
    monkeypatch.setattr(timing, "time", c)
    return c


class _FakeBench:
    """A ``TrainBench`` stand-in whose step takes the next of the given durations on ``clock``."""

    def __init__(self, seconds, clock):
        self.seconds, self.clock = iter(seconds), clock

    def step(self, gb):
        self.clock.advance(next(self.seconds))
        return jnp.zeros(())


def test_alternated_rounds_take_each_rounds_ratio_then_the_median(clock):
    """Each round: the peer once, then warm-up + 2 of our steps; the load 'drifts' between
    rounds (both sides slower in round 2), which the per-round ratio cancels."""
    from dnet_jax.benchmarks.train_step import alternated_with_peer

    ours = [0.0, 0.05, 0.05] + [0.0, 0.15, 0.15] + [0.0, 0.05, 0.05]
    peer = iter([100.0, 300.0, 150.0])  # ms: ratios 2, 2, 3
    rec = alternated_with_peer(_FakeBench(ours, clock), {}, lambda: next(peer), rounds=3, repeats=2)
    assert [r["peer_median_ms"] for r in rec["rounds"]] == [100.0, 300.0, 150.0]
    speedups = [r["speedup"] for r in rec["rounds"]]
    assert speedups == pytest.approx([2.0, 2.0, 3.0], rel=1e-6)
    assert rec["speedup_median"] == pytest.approx(2.0, rel=1e-6)


def test_alternated_inference_rounds_per_batch(clock):
    """Forward passes alternated with the peer's: each round's ratio per batch size, then the
    median; the 'load' slows both sides threefold in round 2."""
    from dnet_jax.benchmarks.depth_inference import alternated_with_peer_inference

    slow = iter([1] * 6 + [3] * 6 + [1] * 6)  # 3 calls (2 warm-up + 1) per batch per round

    def run(seconds):
        return lambda: clock.advance(seconds * next(slow)) or jnp.zeros(())

    runs = {1: (run(0.02), 1), 8: (run(0.04), 1)}
    peer = iter(
        [{"bf16/1": {"median_ms": 40.0 * k}, "bf16/8": {"median_ms": 40.0 * k}} for k in (1, 3, 1)]
    )
    rec = alternated_with_peer_inference(runs, "bf16", lambda: next(peer), rounds=3)
    assert [r["peer_median_ms"]["8"] for r in rec["rounds"]] == [40.0, 120.0, 40.0]
    assert [r["median_ms"]["1"] for r in rec["rounds"]] == pytest.approx([20.0, 60.0, 20.0])
    for r in rec["rounds"]:
        assert r["speedup"]["1"] == pytest.approx(2.0, rel=1e-6)
        assert r["speedup"]["8"] == pytest.approx(1.0, rel=1e-6)
    assert rec["speedup_median"] == pytest.approx({"1": 2.0, "8": 1.0}, rel=1e-6)


@pytest.mark.parametrize("python", ["/nonexistent/python", sys.executable])
def test_peer_that_cannot_run_is_one_line(python, tmp_path):
    """A missing interpreter, or one without torch (this venv has none), fails in one line."""
    import importlib.util

    if python == sys.executable and importlib.util.find_spec("torch") is not None:
        pytest.skip("this interpreter has torch")
    r = run_bench(tmp_path, "--quick", "--only", "dgc", "--peer", python)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("error: --peer") and r.stderr.count("\n") == 1, r.stderr


def test_peer_measured_in_the_same_run(tmp_path):
    """``bench --peer`` with a real torch interpreter (``DNET_JAX_PEER_PYTHON``), at CI sizes:
    the peer's DGC and train figures come first in the same JSON, then the two train steps
    alternated, and each ratio is the peer's time over ours, recomputed here."""
    python = os.environ.get("DNET_JAX_PEER_PYTHON", "")
    if not python:
        pytest.skip(
            "no torch interpreter given (set DNET_JAX_PEER_PYTHON to a torch venv's python)"
        )
    r = run_bench(tmp_path, "--quick", "--only", "dgc", "train", "--peer", python)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    keys = list(res)
    assert keys.index("peer") < keys.index("dgc") < keys.index("train_step")
    assert keys.index("train_step") < keys.index("train_alternated")
    ratios = res["peer_ratios"]
    assert {k for k in ratios if not k.startswith("dgc_")} == {
        "train_step_speedup",
        "train_step_speedup_first",
    }
    for size, mine in res["dgc"].items():
        theirs = res["peer"]["dgc"][size]["median_ms"]
        assert ratios[f"dgc_{size}_speedup"] == pytest.approx(theirs / mine["median_ms"], rel=0.01)
    ours = res["train_step"]["runs"]["dgc_loss_weight=0"]["samples_per_s"]
    first = res["peer"]["train_step"]["samples_per_s"]
    assert ratios["train_step_speedup_first"] == pytest.approx(ours / first, rel=0.01)
    rounds = res["train_alternated"]["rounds"]
    assert len(rounds) == res["config"]["train_rounds"]
    each = sorted(r["peer_median_ms"] / r["median_ms"] for r in rounds)
    assert ratios["train_step_speedup"] == pytest.approx(
        (each[(len(each) - 1) // 2] + each[len(each) // 2]) / 2, rel=0.01
    )


def test_peer_runs_as_a_module_from_the_repository_root(monkeypatch):
    """The peer is ``python -m experiments.torch_peer.bench_peer …`` with cwd = the repository."""
    calls = []

    def fake_run(cmd, **kw):
        calls.append((cmd, kw))
        return subprocess.CompletedProcess(cmd, 0, stdout='log\n{"dgc": {}}\n', stderr="")

    monkeypatch.setattr(peer.subprocess, "run", fake_run)
    p = {
        "inference_hw": (192, 640),
        "inference_batches": [1, 8],
        "inference_repeats": 5,
        "precision": "bf16",
        "dgc_sizes": [(375, 1242)],
        "train_hw": (96, 320),
        "train_batch": 2,
        "train_repeats": 3,
    }
    assert peer.run_peer("/torch/python", p, {"dgc", "train", "layout"}) == {"dgc": {}}
    ((cmd, kw),) = calls
    assert cmd[:3] == ["/torch/python", "-m", "experiments.torch_peer.bench_peer"]
    assert kw["cwd"] == REPO and (REPO / "experiments" / "torch_peer" / "bench_peer.py").is_file()
    args = " ".join(cmd[3:])
    assert "--height 192 --width 640 --batches 1 8 --precisions bf16 --repeats 5" in args
    assert "--dgc_sizes 375x1242" in args
    assert args.endswith("--train_hw 96x320 --train_batch 2 --train_repeats 3 --sections dgc train")


def test_infer_batches_and_no_dgc_run(capsys):
    assert plan(parse(["--infer_batches", "2", "64"]))["inference_batches"] == [2, 64]
    default = plan(parse([]))["inference_batches"]
    assert default == [1, 8] + ([64] if jax.default_backend() != "cpu" else [])
    assert plan(parse([]))["dgc_loss_weights"] == [0.0, 0.1]
    assert plan(parse(["--dgc_loss_weight", "0"]))["dgc_loss_weights"] == [0.0]
    assert main(["--infer_batches", "4", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: --infer_batches 0 must be >= 1")
