"""Is the true depth the minimiser of DNet's objective on this data? The loss of compressed and
stretched versions of the truth.

    python -m experiments.depth_landscape [--data_path DIR] [--split synthetic] [--samples 48]
        [--alphas 0.5 0.75 1 1.25 1.5] [--gains 0.5 0.7 0.85 1 1.2 1.5 2] [--out FILE.json]

On ``--samples`` training triplets (frames 0, −1, +1) of a synthetic split, at 64×192, with the
rendered depth D* of frame 0 (the sky at ``max_depth``) and the true camera motion T*:

    D_a = m · (D* / m)^a,  m = median(D*)          (a < 1: the far too near against the near)
    L(a) = min_k  L_DNet(σ⁻¹(D_a), T*_k)            T*_k: T* with its translation × k

where L_DNet is the training objective (``losses.total_loss``, DNet's per-scale form with
auto-masking, every scale given D_a resized to it) and σ⁻¹(D) the sigmoid output whose depth is
D. a = 1 is the truth; if L(1) is the smallest, a model whose depth is compressed (a < 1) is
short of the objective's minimum, not at it. Prints and writes ``{a: {loss, photometric, k}}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax import losses
from dnet_jax.config import Config, resolve_data_path
from dnet_jax.data import split_files, synthetic_kitti
from dnet_jax.training.step import loss_config
from experiments.datasets import triplets

ALPHAS = (0.5, 0.75, 1.0, 1.25, 1.5)
GAINS = (0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0)


def sigmoid_for_depth(depth: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    """σ with ``disp_to_depth(σ) = depth``: σ = (1/D − 1/max) / (1/min − 1/max), D clipped."""
    d = np.clip(depth, min_depth, max_depth)
    return (1.0 / d - 1.0 / max_depth) / (1.0 / min_depth - 1.0 / max_depth)


def landscape(
    batch: dict,
    depth: np.ndarray,
    poses: np.ndarray,
    config: losses.LossConfig,
    alphas: Sequence[float] = ALPHAS,
    gains: Sequence[float] = GAINS,
) -> dict:
    """``{a: {"loss", "photometric", "k"}}`` for depth (N, H, W) and poses (N, 2, 4, 4) (T_{0→−1},
    T_{0→+1}): the total and scale-0 photometric loss at the gain k that minimises the total."""
    n, h, w = depth.shape
    colors = {s: jnp.asarray(batch[f"color_{s}"]) for s in config.scales}
    Ks = {s: jnp.asarray(batch[f"K_{s}"]) for s in config.scales}
    key = jax.random.PRNGKey(0)

    @jax.jit
    def loss(disps, poses):
        total, aux = losses.total_loss(disps, colors, poses, Ks, key, config)
        return total, aux["photometric"][0]

    m = np.median(depth.reshape(n, -1), axis=1)[:, None, None]
    out = {}
    for a in alphas:
        d_a = m * (depth / m) ** a
        disps = {}
        for s in config.scales:
            size = (w // 2**s, h // 2**s)
            d_s = np.stack([cv2.resize(x, size, interpolation=cv2.INTER_NEAREST) for x in d_a])
            sig = sigmoid_for_depth(d_s, config.min_depth, config.max_depth)
            disps[s] = jnp.asarray(sig[..., None], jnp.float32)
        best = None
        for k in gains:
            p = poses.copy()
            p[..., :3, 3] *= k
            total, photo = (float(v) for v in loss(disps, jnp.asarray(p, jnp.float32)))
            if best is None or total < best["loss"]:
                best = {"loss": total, "photometric": photo, "k": k}
        out[a] = best
    return out


def truth_batch(root: Path, lines: Sequence[str], height: int, width: int, max_depth: float):
    """The loader's batch of ``lines`` (unaugmented), frame 0's true depth resized to
    (height, width) with the sky at ``max_depth``, and T*_{0→−1}, T*_{0→+1} from the poses."""
    ds = triplets(root, height, width, list(lines), load_depth=False)
    samples = [ds.get(i) for i in range(len(ds))]
    batch = {
        k: np.stack([s[k] for s in samples]) for k in samples[0] if k.startswith(("color_", "K_"))
    }
    depth, poses = [], []
    for line in lines:
        folder, frame, side = line.split()
        t = {d: synthetic_kitti.load_truth(root, folder, int(frame) + d, side) for d in (0, -1, 1)}
        d0 = np.where(t[0]["depth"] > 0, t[0]["depth"], max_depth).astype(np.float32)
        depth.append(cv2.resize(d0, (width, height), interpolation=cv2.INTER_NEAREST))
        poses.append(np.stack([np.linalg.inv(t[d]["pose"]) @ t[0]["pose"] for d in (-1, 1)]))
    return batch, np.stack(depth), np.stack(poses)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data_path", default="", help="synthetic set (default: the embedded one)")
    ap.add_argument("--split", default="synthetic", help="split whose train_files.txt is sampled")
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS))
    ap.add_argument("--gains", type=float, nargs="+", default=list(GAINS))
    ap.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    cfg = Config(height=64, width=192, weights_init="scratch").validate()
    root = synthetic_kitti.ensure_dataset(resolve_data_path(args.data_path))
    lines = split_files.read_split(root / "splits", args.split, "train")
    # frames with both neighbours in the drive (the loader's triplets)
    frames = {(ln.split()[0], int(ln.split()[1])) for ln in lines}
    ok = [
        ln for ln in lines if {(ln.split()[0], int(ln.split()[1]) + d) for d in (-1, 1)} <= frames
    ]
    pick = np.random.default_rng(0).choice(len(ok), min(args.samples, len(ok)), replace=False)
    batch, depth, poses = truth_batch(
        root, [ok[i] for i in sorted(pick)], cfg.height, cfg.width, cfg.max_depth
    )
    res = landscape(batch, depth, poses, loss_config(cfg), args.alphas, args.gains)
    for a, r in res.items():
        print(
            f"a={a:<5} loss {r['loss']:.5f}  photometric (scale 0) {r['photometric']:.5f}  k {r['k']}"
        )
    if args.out is not None:
        args.out.write_text(json.dumps({str(a): r for a, r in res.items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
