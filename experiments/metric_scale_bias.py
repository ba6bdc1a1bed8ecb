"""Where a learned metric scale comes to rest, and how far that is from the truth.

The DGC loss on a learned metric scale (``--dgc_loss_target scale``) cannot move the networks, so
for a trained model its scale s converges to ``median_i h_R / h_est,i`` over the training frames
that pass the ground gate (h_est: the loss's estimator). This script computes that rest point
offline for a trained model, for the paper's and the robust loss estimators and for DGC's own
per-frame scale (median height), on training frames whose true depth is known, and compares each
with the frames' true scale ``median(gt / D)``:

    python -m experiments.metric_scale_bias --load_weights_folder W [--data_path /tmp/syn16]

Prints one JSON object: per estimator, the rest point, its ratio to the median true scale, and the
median over frames of (estimated / true) scale.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--load_weights_folder", required=True)
    p.add_argument("--data_path", default="")
    p.add_argument("--frames", type=int, default=160, help="random training frames used")
    p.add_argument("--batch_size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import cv2
    import jax.numpy as jnp

    from dnet_jax import dgc
    from dnet_jax.weights.checked import load_weights_checked
    from dnet_jax.config import Config
    from dnet_jax.data import split_files
    from dnet_jax.inference.predictor import make_predictor
    from experiments.datasets import depth_frames

    weights = load_weights_checked(args.load_weights_folder)
    meta = weights["meta"]
    cfg = Config(data_path=args.data_path, height=meta["height"], width=meta["width"])
    cfg = cfg.validate()
    lines = split_files.read_split(cfg.resolved_splits_dir, cfg.resolved_split, "train")
    rng = np.random.default_rng(args.seed)
    lines = [lines[i] for i in rng.choice(len(lines), min(args.frames, len(lines)), replace=False)]
    ds = depth_frames(
        cfg.resolved_data_path,
        lines,
        cfg.height,
        cfg.width,
        resize_filter=cfg.resolved_resize_filter,
    )
    predict = make_predictor(weights)
    h_r = cfg.cam_height
    est = {k: [] for k in ("loss_paper", "loss_robust", "dgc_paper", "dgc_robust")}
    true = []
    for start in range(0, len(ds), args.batch_size):
        items = [ds[i] for i in range(start, min(start + args.batch_size, len(ds)))]
        x = np.stack([np.asarray(it["color_0"])[0] for it in items])
        K = np.stack([np.asarray(it["K_0"]) for it in items])
        depth = np.asarray(predict(x)["depth"])
        for it, d in zip(items, depth[..., 0]):
            gt = np.asarray(it["depth_gt"]).squeeze()
            pred = cv2.resize(d, gt.shape[::-1], interpolation=cv2.INTER_LINEAR)
            m = (gt > 1e-3) & (gt < 80)
            true.append(float(np.median(gt[m] / pred[m])))
        dj, Kj = jnp.asarray(depth), jnp.asarray(K)
        for method in ("paper", "robust"):
            _, aux = dgc.dgc_scale_loss(dj, Kj, h_r, method=method)
            h = np.where(np.asarray(aux.valid), np.asarray(aux.cam_height_est), np.nan)
            est[f"loss_{method}"] += list(h_r / h)
            res = dgc.dgc_scale(dj, Kj, h_r, method=method)
            est[f"dgc_{method}"] += list(
                np.where(np.asarray(res.valid), np.asarray(res.scale), np.nan)
            )
    true = np.asarray(true)
    out = {
        "weights": args.load_weights_folder,
        "frames": len(true),
        "learned_metric_scale": meta.get("metric_scale"),
        "true_scale_median": float(np.median(true)),
        "true_scale_iqr": [float(v) for v in np.percentile(true, [25, 75])],
    }
    for k, v in est.items():
        v = np.asarray(v, np.float64)
        ok = np.isfinite(v)
        out[k] = {
            "valid_frames": int(ok.sum()),
            "rest_point": float(np.median(v[ok])) if ok.any() else None,
            "rest_over_true_median": float(np.median(v[ok]) / np.median(true))
            if ok.any()
            else None,
            "median_est_over_true": float(np.median(v[ok] / true[ok])) if ok.any() else None,
        }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
