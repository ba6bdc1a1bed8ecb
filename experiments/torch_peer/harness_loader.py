"""The torch side of the harness's ``loader`` mode (see ``experiments.torch_peer.harness``):
``run_loader`` compares dnet_jax's loader samples with ``reference_sample``, a loader written
as the reference's is (PIL Lanczos resize, torchvision's colour jitter).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from experiments.torch_peer.harness import (
    FRAMES,
    JAX_SIDE,
    PROTOCOL,
    REPO,
    SCALES,
    SINGLE_THREAD_ENV,
)

# ============================================================================ torch side: loader


def _tv_jitter(img, p: dict, F):
    """torchvision's ColorJitter with fixed parameters: the four ops in ``p['order']``."""
    for op in p["order"]:
        if op == 0:
            img = F.adjust_brightness(img, p["brightness"])
        elif op == 1:
            img = F.adjust_contrast(img, p["contrast"])
        elif op == 2:
            img = F.adjust_saturation(img, p["saturation"])
        else:
            img = F.adjust_hue(img, p["hue"])
    return img


def reference_sample(raws: list, p: dict, height: int, width: int) -> dict:
    """The reference's colours for one sample: ``{('color'|'aug', s): (F, H_s, W_s, 3)}``.

    Each raw frame is flipped (if ``p['flip']``) as a PIL image, resized to scale 0 with Lanczos
    (``transforms.Resize``, PIL's antialiased filter), each further scale from the previous one;
    every scale is jittered with torchvision's functional ops on the PIL image, then
    ``to_tensor``.
    """
    import torchvision.transforms.functional as F
    from PIL import Image
    from torchvision import transforms

    out = {}
    lanczos = transforms.InterpolationMode.LANCZOS
    for raw in raws:
        first = Image.fromarray(raw)
        if p["flip"]:
            first = first.transpose(Image.FLIP_LEFT_RIGHT)
        img = first
        for s in SCALES:
            size = (height // 2**s, width // 2**s)
            img = transforms.Resize(size, interpolation=lanczos)(img)
            out.setdefault(("color", s), []).append(F.to_tensor(img).permute(1, 2, 0).numpy())
            out.setdefault(("aug", s), []).append(
                F.to_tensor(_tv_jitter(img, p, F)).permute(1, 2, 0).numpy()
            )
            direct = transforms.Resize(size, interpolation=lanczos)(first)
            out.setdefault(("lanczos_from_raw", s), []).append(
                F.to_tensor(direct).permute(1, 2, 0).numpy()
            )
    return {k: np.stack(v) for k, v in out.items()}


KINDS = ("color", "aug", "jitter_only", "filter_only", "chain_only", "pil_jitter")
LABELS = (
    "unaugmented",
    "augmented",
    "jitter alone",
    "vs lanczos from raw",
    "lanczos chain",
    "PIL vs float jitter",
)


def run_loader(args) -> int:
    """The ``loader`` mode (see ``harness``'s docstring). Rows, per scale s, in 1/255 units:

    * unaugmented: dnet_jax's ``color_s`` vs the reference's Lanczos chain;
    * augmented: dnet_jax's jitter (``color_aug`` at s = 0; ``apply_jitter`` of ``color_s``
      for s > 0, which its loader does not make) vs torchvision's jitter of the PIL chain;
    * jitter alone: ``apply_jitter`` vs torchvision's functional ops on the same float image;
    * vs lanczos from raw: dnet_jax's ``color_s`` vs Lanczos straight from the raw frame;
    * lanczos chain: Lanczos from the raw frame vs the chain (what the chaining alone changes);
    * PIL vs float jitter: torchvision's jitter of the reference's PIL image vs the same ops on
      its float tensor (the PIL path's uint8 rounding, integer contrast mean and hue steps).
    """
    import torch
    import torchvision.transforms.functional as F

    torch.set_num_threads(args.threads)
    env = dict(os.environ, PYTHONPATH=str(REPO), **SINGLE_THREAD_ENV)
    results = {}
    for height, width in args.sizes:
        cmd = [
            args.jax_python,
            "-m",
            JAX_SIDE,
            "jax-loader",
            "--workdir",
            args.workdir,
            "--height",
            str(height),
            "--width",
            str(width),
            "--seed",
            str(args.seed),
            "--resize_filter",
            args.resize_filter,
            "--lines",
            *[str(i) for i in args.lines],
        ]
        if args.data_path:
            cmd += ["--data_path", args.data_path]
        res = subprocess.run(
            cmd, check=False, capture_output=True, text=True, env=env, cwd=str(REPO)
        )
        line = next((x for x in res.stdout.splitlines() if x.startswith(PROTOCOL)), None)
        if res.returncode or line is None:
            sys.stderr.write(res.stderr)
            raise RuntimeError(f"jax-loader failed (exit {res.returncode})")
        z = np.load(json.loads(line[len(PROTOCOL) :])["path"])
        meta = json.loads(str(z["meta"]))
        acc = {(kind, s): [] for kind in KINDS for s in SCALES}
        per_line = []
        for j, p in enumerate(meta):
            raws = [z[f"raw_{j}_{i}"] for i in range(len(FRAMES))]
            ref = reference_sample(raws, p, height, width)
            line_res = {"line": p["line"], "flip": p["flip"]}
            for s in SCALES:
                mine = z[f"color_{j}_{s}"]
                d_col = (mine - ref[("color", s)]) * 255
                d_aug = (z[f"aug_{j}_{s}"] - ref[("aug", s)]) * 255
                tv = np.stack(
                    [
                        _tv_jitter(torch.from_numpy(c).permute(2, 0, 1), p, F)
                        .permute(1, 2, 0)
                        .numpy()
                        for c in mine
                    ]
                )
                d_jit = (z[f"aug_{j}_{s}"] - tv) * 255
                d_filter = (mine - ref[("lanczos_from_raw", s)]) * 255
                d_chain = (ref[("lanczos_from_raw", s)] - ref[("color", s)]) * 255
                tv_ref = np.stack(
                    [
                        _tv_jitter(torch.from_numpy(c).permute(2, 0, 1), p, F)
                        .permute(1, 2, 0)
                        .numpy()
                        for c in ref[("color", s)]
                    ]
                )
                d_pil = (ref[("aug", s)] - tv_ref) * 255
                for kind, d in zip(KINDS, (d_col, d_aug, d_jit, d_filter, d_chain, d_pil)):
                    acc[(kind, s)].append(d)
                line_res[f"scale_{s}"] = {
                    "color_mean": float(np.abs(d_col).mean()),
                    "aug_mean": float(np.abs(d_aug).mean()),
                }
            per_line.append(line_res)
        table = {}
        for (kind, s), ds in acc.items():
            signed = np.concatenate([x.ravel() for x in ds])
            d = np.abs(signed)
            table.setdefault(kind, {})[f"scale_{s}"] = {
                "mean": float(d.mean()),
                "max": float(d.max()),
                "p99": float(np.quantile(d, 0.99)),
                "mean_signed": float(signed.mean()),
            }
        key = f"{height}x{width}"
        results[key] = {"per_scale": table, "lines": per_line, "jitter": meta}
        print(
            f"{key}, dnet_jax --resize_filter {args.resize_filter} (1/255 units; "
            f"{len(meta)} lines x 3 frames; mean / p99 / max)"
        )
        for kind, label in zip(KINDS, LABELS):
            row = "  ".join(
                f"s{s} {table[kind][f'scale_{s}']['mean']:.3f} / "
                f"{table[kind][f'scale_{s}']['p99']:.1f} / "
                f"{table[kind][f'scale_{s}']['max']:.1f}"
                for s in SCALES
            )
            print(f"  {label:<19} {row}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "mode": "loader",
                "seed": args.seed,
                "lines": args.lines,
                "resize_filter": args.resize_filter,
                "results": results,
            },
            indent=1,
        )
    )
    print(f"wrote {out}")
    return 0
