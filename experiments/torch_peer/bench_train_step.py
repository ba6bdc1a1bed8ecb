"""Train-step throughput of the PyTorch peer (dnet_torch.py) on the CPU.

Random images in [0, 1] for frames 0, -1, 1 at scales 0..3 and a KITTI-like K; --warmup untimed
steps, then --repeats timed full steps (depth net on frame 0, pose net on (I-1, I0) and (I0, I1),
DNet multi-scale loss, backward, Adam lr 1e-4). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import torch

from experiments.torch_peer import dnet_torch

# Monodepth2's KITTI intrinsics, normalised by image width / height
K_NORMALISED = (
    (0.58, 0.0, 0.5, 0.0),
    (0.0, 1.92, 0.5, 0.0),
    (0.0, 0.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
)


def make_batch(b, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    colors = {
        (f, s): torch.rand(b, 3, h // 2**s, w // 2**s, generator=g)
        for f in (0, -1, 1)
        for s in dnet_torch.SCALES
    }
    K = torch.tensor(K_NORMALISED)
    K[0] *= w
    K[1] *= h
    return colors, K.unsqueeze(0).repeat(b, 1, 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--batch_size", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.height % 32 or args.width % 32:
        ap.error("--height and --width must be multiples of 32")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    model = dnet_torch.DNetPeer().train()
    opt = dnet_torch.make_optimizer(model, 1e-4)
    colors, K = make_batch(args.batch_size, args.height, args.width, args.seed)

    t0 = time.perf_counter()
    for _ in range(args.warmup):
        loss = dnet_torch.train_step(model, opt, colors, K)
    warmup_s = time.perf_counter() - t0
    times, losses = [], []
    for _ in range(args.repeats):
        t = time.perf_counter()
        loss = dnet_torch.train_step(model, opt, colors, K)
        times.append(time.perf_counter() - t)
        losses.append(float(loss))
    med = statistics.median(times)
    out = {
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "height": args.height,
        "width": args.width,
        "batch_size": args.batch_size,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "step_s_median": med,
        "step_s_min": min(times),
        "step_s_max": max(times),
        "samples_per_s": args.batch_size / med,
        "warmup_s": warmup_s,
        "loss_first": losses[0] if losses else None,
        "loss_last": losses[-1] if losses else None,
        "n_params": sum(p.numel() for p in model.parameters()),
        "machine": platform.machine(),
        "python": platform.python_version(),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
