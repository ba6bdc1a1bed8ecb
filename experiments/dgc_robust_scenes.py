"""DGC's paper method against the robust ground plane on closed-form road scenes (JSON).

    python -m experiments.dgc_robust_scenes [--random 50] [--out FILE]

Scenes (``dnet_jax.data.planar_scene``) at 375x1242 with KITTI's K, the depth divided by an
unknown scale: the four of the paper-method study (level road 1 % noise; pitch 2° roll 1.5°
1 % noise; level road with walls 1 % noise; both), five harder ones (pitch and roll of a few
degrees, walls, 1-2 % noise, among them a high camera with pitch −3° and roll 2° whose walls
below the horizon outnumber the road), and ``--random`` scenes drawn as in the property test
(height 0.5-3 m, pitch and roll ±5°, walls 1.5-8 m or none, noise ≤ 2 %). For each: the true
ground ratio and each method's scale error (``f_t · c − 1``) and valid flag.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from dnet_jax import dgc
from dnet_jax.data import planar_scene as ps

NAMED = {
    "level, 1% noise": (1.65, 0.0, 0.0, None, 0.01),
    "pitch 2 roll 1.5, 1% noise": (1.65, 2.0, 1.5, None, 0.01),
    "level, walls, 1% noise": (1.65, 0.0, 0.0, (3.0, 3.0), 0.01),
    "pitch 2 roll 1.5, walls, 1% noise": (1.65, 2.0, 1.5, (3.0, 3.0), 0.01),
    "held-out A: pitch 3 roll -2, walls 4/5, 1.5% noise": (1.65, 3.0, -2.0, (4.0, 5.0), 0.015),
    "held-out B: pitch -2 roll 3, walls 3/6, 2% noise": (1.9, -2.0, 3.0, (3.0, 6.0), 0.02),
    "held-out C: pitch 4 roll 1, walls 5/2.5, 1% noise": (1.4, 4.0, 1.0, (5.0, 2.5), 0.01),
    "held-out D: pitch -1 roll -4, walls 3.5/3.5, 2% noise": (2.2, -1.0, -4.0, (3.5, 3.5), 0.02),
    "held-out E: high camera, pitch -3 roll 2, walls 2.5/2.5, 2% noise": (
        3.0,
        -3.0,
        2.0,
        (2.5, 2.5),
        0.02,
    ),
}


def score(cam_h, pitch, roll, walls, noise, seed=0, scale=0.037) -> dict:
    sc = ps.render(ps.KITTI_K, ps.KITTI_SIZE, cam_h, pitch, roll, walls)
    depth = (scale * ps.noisy(sc.depth, noise, seed)).astype(np.float32)[None]
    out = {"true_ground_ratio": round(sc.ground_ratio, 4)}
    for method in dgc.METHODS:
        r = dgc.dgc_scale(depth, ps.KITTI_K, cam_h, method=method)
        out[method] = {
            "error": round(float(r.scale[0]) * scale - 1.0, 5),
            "valid": bool(r.valid[0]),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=50, help="random scenes (seeded)")
    ap.add_argument("--out", default="", help="also write the JSON here")
    args = ap.parse_args(argv)
    res = {"named": {k: score(*v) for k, v in NAMED.items()}, "random": []}
    rng = np.random.default_rng(0)
    for i in range(args.random):
        walls = None if rng.random() < 0.3 else tuple(rng.uniform(1.5, 8.0, 2).round(2))
        p = dict(
            cam_h=round(rng.uniform(0.5, 3.0), 2),
            pitch=round(rng.uniform(-5, 5), 2),
            roll=round(rng.uniform(-5, 5), 2),
            walls=walls,
            noise=round(rng.uniform(0, 0.02), 4),
        )
        res["random"].append({**p, **score(**p, seed=i, scale=10 ** rng.uniform(-2, 1))})
    seen = [r for r in res["random"] if r["true_ground_ratio"] >= 0.05]
    res["random_summary"] = {
        "scenes_with_ground_ratio_over_5pct": len(seen),
        **{
            m: {
                "valid": sum(r[m]["valid"] for r in seen),
                "within_1pct": sum(r[m]["valid"] and abs(r[m]["error"]) < 0.01 for r in seen),
                "max_abs_error_valid": max(
                    (abs(r[m]["error"]) for r in seen if r[m]["valid"]), default=None
                ),
            }
            for m in dgc.METHODS
        },
    }
    text = json.dumps(res, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
