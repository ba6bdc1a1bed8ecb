"""The PyTorch peer's figures for ``python -m dnet_jax.bench --peer PYTHON`` (one JSON object).

Measured on the same inputs as dnet_jax's bench (random images, Monodepth2's K, the closed-form
road of ``dnet_jax.benchmarks.dgc_latency.road_depth`` rebuilt here in torch):

* depth net (``dnet_torch`` ResNet-18 encoder + DCP decoder, eval mode) at each ``--batches``,
  in each ``--precisions``: float32, ``torch.autocast("cpu", torch.bfloat16)`` (torch's own
  ``cpu_capability`` is recorded: on an AVX2-only CPU its bf16 convolutions run outside oneDNN,
  ~16 s an image);
* DGC at each ``--dgc_sizes`` (this file's own torch version of the paper's pipeline: 8-neighbour
  normals in 4 pairs, |N_y| > cos 5° and Y > 0, heights |N·P|, ``torch.median``);
* the train step (``dnet_torch.train_step``: depth and pose nets, DNet's loss, backward, Adam)
  at ``--train_hw`` and ``--train_batch``.

Run with the peer's interpreter (torch installed), not dnet_jax's: this file imports no JAX.
From the repository root: ``python -m experiments.torch_peer.bench_peer --help``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import torch
import torch.nn.functional as F

from experiments.torch_peer import dnet_torch
from experiments.torch_peer.bench_train_step import K_NORMALISED, make_batch
from experiments.wall_clock import timed


def K_of(h: int, w: int) -> torch.Tensor:
    K = torch.tensor(K_NORMALISED, dtype=torch.float64)[:3, :3]
    K[0] *= w
    K[1] *= h
    return K.float()


def road_depth(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """The ground 1.65 m below the camera, a wall at 40 m, noise N(1, 0.005): (1, H, W)."""
    K = K_of(h, w).double()
    v = torch.arange(h, dtype=torch.float64)[:, None].expand(h, w)
    ray = (v - K[1, 2]) / K[1, 1]
    depth = torch.where(ray > 0, 1.65 / ray.clamp(min=1e-9), torch.full_like(ray, math.inf))
    depth = depth.clamp(max=40.0)
    g = torch.Generator().manual_seed(seed)
    return (depth * (1 + 0.005 * torch.randn(h, w, generator=g, dtype=torch.float64)))[None].float()


def dgc_scale(depth: torch.Tensor, K: torch.Tensor, h_real: float = 1.65, s_max_deg: float = 5.0):
    """The paper's DGC for (B, H, W) depth: f_t = h_R / median{|N·P| : P ground}."""
    b, h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij"
    )
    rays = torch.linalg.inv(K) @ torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    P = depth.reshape(b, 1, -1) * rays[None]  # (B, 3, H·W)
    P = P.reshape(b, 3, h, w)
    c = P[:, :, 1:-1, 1:-1]

    def nb(dv, du):
        return P[:, :, 1 + dv : h - 1 + dv, 1 + du : w - 1 + du] - c

    pairs = (((0, -1), (-1, 0)), ((0, 1), (1, 0)), ((-1, -1), (1, -1)), ((-1, 1), (1, 1)))
    n = sum(F.normalize(torch.cross(nb(*a), nb(*bb), dim=1), dim=1) for a, bb in pairs)
    n = F.pad(F.normalize(n, dim=1), (1, 1, 1, 1), mode="reflect")
    ground = (n[:, 1].abs() > math.cos(math.radians(s_max_deg))) & (P[:, 1] > 0)
    heights = (n * P).sum(1).abs()
    out = []
    for i in range(b):
        hs = heights[i][ground[i]]
        out.append(h_real / hs.median() if hs.numel() else torch.tensor(1.0))
    return torch.stack(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument(
        "--precisions",
        nargs="+",
        default=["f32", "bf16"],
        choices=["f32", "bf16"],
        help="depth net precisions (bf16: autocast; ~16 s an image on a CPU without bf16 units)",
    )
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--dgc_sizes", nargs="+", default=["375x1242", "192x640"])
    ap.add_argument("--train_hw", default="192x640")
    ap.add_argument("--train_batch", type=int, default=4)
    ap.add_argument("--train_repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--sections",
        nargs="+",
        default=["depth", "dgc", "train"],
        choices=["depth", "dgc", "train"],
    )
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    res = {"peer": "experiments/torch_peer (PyTorch)", "torch": torch.__version__}
    res["threads"] = torch.get_num_threads()
    res["cpu_capability"] = torch.backends.cpu.get_cpu_capability()

    enc, dec = dnet_torch.ResnetEncoder(1).eval(), dnet_torch.DepthDecoder().eval()
    res["depth_inference"] = {}
    for precision in args.precisions if "depth" in args.sections else ():
        for b in args.batches:
            x = torch.rand(b, 3, args.height, args.width)

            def fwd():
                with (
                    torch.no_grad(),
                    torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"),
                ):
                    return dec(enc(x))

            t = timed(fwd, max(3, args.repeats // max(1, b // 2)))
            t["images_per_s"] = round(b * 1e3 / t["median_ms"], 2)
            res["depth_inference"][f"{precision}/{b}"] = t

    res["dgc"] = {}
    for size in args.dgc_sizes if "dgc" in args.sections else ():
        h, w = (int(v) for v in size.split("x"))
        d, K = road_depth(h, w), K_of(h, w)
        scale = float(dgc_scale(d, K)[0])
        res["dgc"][size] = {
            **timed(lambda: dgc_scale(d, K), args.repeats),
            "scale": round(scale, 5),
        }

    if "train" not in args.sections:
        print(json.dumps(res))
        return 0
    th, tw = (int(v) for v in args.train_hw.split("x"))
    model = dnet_torch.DNetPeer().train()
    opt = dnet_torch.make_optimizer(model, 1e-4)
    colors, K = make_batch(args.train_batch, th, tw)
    t = timed(lambda: dnet_torch.train_step(model, opt, colors, K), args.train_repeats)
    t["samples_per_s"] = round(args.train_batch * 1e3 / t["median_ms"], 3)
    res["train_step"] = {"hw": args.train_hw, "batch": args.train_batch, **t}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
