"""``peer`` / ``peer_ratios``: the PyTorch peer (``experiments.torch_peer.bench_peer``) measured in
a subprocess with its own interpreter on this run's sizes, and dnet_jax's speed against it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import dnet_jax

PEER_MODULE = "experiments.torch_peer.bench_peer"
REPO_ROOT = Path(dnet_jax.__file__).resolve().parents[1]
# Our section names → the peer's ``--sections`` names.
PEER_SECTIONS = (("inference", "depth"), ("dgc", "dgc"), ("train", "train"))


class PeerError(RuntimeError):
    """``--peer``: the peer could not be run (one line)."""


def peer_command(python: str, p: dict, sections: set) -> list[str]:
    """``[python, -m, PEER_MODULE, …]`` on the sizes and the precision of the plan ``p`` for
    ``sections``: the peer's depth net runs in this run's precision alone, as dnet_jax's does."""
    th, tw = p["train_hw"]
    return [
        python,
        "-m",
        PEER_MODULE,
        "--height",
        str(p["inference_hw"][0]),
        "--width",
        str(p["inference_hw"][1]),
        "--batches",
        *[str(b) for b in p["inference_batches"]],
        "--precisions",
        p["precision"],
        "--repeats",
        str(p["inference_repeats"]),
        "--dgc_sizes",
        *[f"{h}x{w}" for h, w in p["dgc_sizes"]],
        "--train_hw",
        f"{th}x{tw}",
        "--train_batch",
        str(p["train_batch"]),
        "--train_repeats",
        str(p["train_repeats"]),
        "--sections",
        *[peer for ours, peer in PEER_SECTIONS if ours in sections],
    ]


def run_peer(python: str, p: dict, sections: set, timeout_s: float = 3600.0) -> dict:
    """The peer's JSON object (its last stdout line): ``peer_command`` run from the repository
    root with the given interpreter (torch installed there)."""
    script = REPO_ROOT.joinpath(*PEER_MODULE.split(".")).with_suffix(".py")
    if not script.is_file():
        raise PeerError(f"--peer needs the repository's {script} (not in an installed wheel)")
    cmd = peer_command(python, p, sections)
    try:
        r = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise PeerError(f"--peer {python}: cannot run the peer ({e})") from None
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise PeerError(f"--peer {python}: the peer failed (exit {r.returncode}): {last}")
    try:
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        raise PeerError(f"--peer {python}: the peer printed no JSON") from None


def peer_ratios(res: dict) -> dict:
    """dnet_jax against the peer, measured in this run: > 1 means dnet_jax is faster.

    The run takes minutes, long enough for this machine's load to drift. Where the two sides were
    alternated (``train_alternated``, ``depth_inference.alternated``), ``train_step_speedup`` and
    ``depth_<precision>_b<B>_speedup`` are the medians of the rounds' ratios and the ``_first``
    keys the ratios of the first, separate measurements (the peer's at the start of the run);
    otherwise they are the latter."""
    peer, out = res["peer"], {}
    prec = res["config"]["precision"]
    inf = res.get("depth_inference", {})
    alternated = inf.get("alternated", {}).get("speedup_median", {})
    for b, rec in inf.get("batches", {}).items():
        pr = peer.get("depth_inference", {}).get(f"{prec}/{b}")
        if pr:
            first = round(pr["median_ms"] / rec["median_ms"], 3)
            key = f"depth_{prec}_b{b}_speedup"
            if b in alternated:
                out[key], out[key + "_first"] = alternated[b], first
            else:
                out[key] = first
    for size, rec in res.get("dgc", {}).items():
        if size in peer.get("dgc", {}):
            out[f"dgc_{size}_speedup"] = round(peer["dgc"][size]["median_ms"] / rec["median_ms"], 2)
    runs = res.get("train_step", {}).get("runs", {})
    if "dgc_loss_weight=0" in runs and "train_step" in peer:
        first = round(
            runs["dgc_loss_weight=0"]["samples_per_s"] / peer["train_step"]["samples_per_s"], 3
        )
        if "train_alternated" in res:
            out["train_step_speedup"] = res["train_alternated"]["speedup_median"]
            out["train_step_speedup_first"] = first
        else:
            out["train_step_speedup"] = first
    return out
