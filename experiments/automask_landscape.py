"""DNet's loss near zero motion, with and without auto-masking's identity candidates.

    python -m experiments.automask_landscape [--samples 32] [--disp 0.5]

On ``--samples`` training triplets of the default synthetic set, at a uniform disparity (0.5 gives
depth 0.2, as a fresh depth net does), prints the total loss for a translation of size a along
forward / backward / sideways / up (T_{0→+1} = t, T_{0→−1} = t⁻¹), once with the identity
candidates and once without (``losses.total_loss(automask_on=False)``). With them every direction
lowers the loss at small a and a sideways one most: the cause of the monocular collapse that
``--automask_warmup_steps`` avoids (``docs/experiments.md``, 2026-12-15).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from dnet_jax import losses
from dnet_jax.config import Config
from dnet_jax.data import synthetic_kitti
from dnet_jax.geometry import disp_to_depth, transformation_from_parameters
from dnet_jax.training.step import loss_config
from experiments.datasets import triplets

DIRECTIONS = {"forward": (0, 0, -1), "backward": (0, 0, 1), "sideways": (1, 0, 0), "up": (0, 1, 0)}


def directional_loss(batch: dict, disp: float, config: losses.LossConfig):
    """A jitted ``loss(t (3,), identity_on) -> scalar``: DNet's total loss of ``batch`` (the
    pipeline's ``color_s`` (N, 3, H/2^s, W/2^s, 3) and ``K_s`` keys, frames 0 −1 1) at a uniform
    disparity ``disp`` with T_{0→+1} = [I | t] and T_{0→−1} its inverse for every sample."""
    n, h, w = batch["color_0"].shape[0], batch["color_0"].shape[2], batch["color_0"].shape[3]

    @jax.jit
    def loss(t, identity_on):
        disps = {s: jnp.full((n, h // 2**s, w // 2**s, 1), disp) for s in range(4)}
        aa, tt = jnp.zeros((n, 3)), jnp.tile(t[None], (n, 1))
        poses = jnp.stack(
            [
                transformation_from_parameters(aa, tt, invert=True),
                transformation_from_parameters(aa, tt),
            ],
            axis=1,
        )
        colors = {s: batch[f"color_{s}"] for s in range(4)}
        Ks = {s: batch[f"K_{s}"] for s in range(4)}
        return losses.total_loss(
            disps, colors, poses, Ks, jax.random.PRNGKey(0), config, automask_on=identity_on
        )[0]

    return loss


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--disp", type=float, default=0.5)
    args = ap.parse_args(argv)
    cfg = Config(height=64, width=192, weights_init="scratch").validate()
    root = synthetic_kitti.ensure_dataset(cfg.resolved_data_path)
    ds = triplets(root, cfg.height, cfg.width, load_depth=False)
    idx = np.random.default_rng(0).choice(len(ds), args.samples, replace=False)
    samples = [ds.get(int(i)) for i in idx]
    batch = {
        k: np.stack([s[k] for s in samples]) for k in samples[0] if k.startswith(("color_", "K_"))
    }
    loss = directional_loss(batch, args.disp, loss_config(cfg))

    depth = float(disp_to_depth(jnp.asarray(args.disp), cfg.min_depth, cfg.max_depth)[1])
    print(
        f"uniform disparity {args.disp} (depth {depth:.3f}); loss with / without identity "
        "candidates"
    )
    for a in (0.0, 0.002, 0.005, 0.01, 0.02, 0.05):
        row = []
        for name, d in DIRECTIONS.items():
            t = a * jnp.asarray(d, jnp.float32)
            row.append(f"{name} {float(loss(t, True)):.4f} / {float(loss(t, False)):.4f}")
        print(f"a={a:<6} " + "  ".join(row))


if __name__ == "__main__":
    main()
