"""``python -m dnet_jax.export``: the metric-depth function as a portable StableHLO file.

    python -m dnet_jax.export --load_weights_folder W --out model.stablehlo \\
        [--height 192 --width 640] [--dgc_method robust] [--platforms cpu,cuda] [--batch 0]
        [--relative_only | --learned_metric]

The artefact (:mod:`dnet_jax.inference.exported`) holds the network, disp → depth, DGC and the metric
depth: ``load_exported(open(F, "rb").read())(images, K, cam_height)``. ``--batch 0`` (the
default) exports a symbolic batch dimension; ``--relative_only`` exports images → (disp, D_rel);
``--learned_metric`` exports images → (disp, D_rel, s · D_rel) with the weights' learned metric
scale s (no K or camera height needed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnet_jax.cli import run_or_exit_2
from dnet_jax.weights.checked import load_weights_checked
from dnet_jax.inference.exported import export_predictor
from dnet_jax.inference.predictor import make_predictor


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m dnet_jax.export", description=__doc__.splitlines()[0]
    )
    p.add_argument("--load_weights_folder", required=True, help="DNet checkpoint or .pth folder")
    p.add_argument("--out", required=True, help="the artefact's file")
    p.add_argument("--height", type=int, default=0, help="input height (default: the weights')")
    p.add_argument("--width", type=int, default=0, help="input width (default: the weights')")
    p.add_argument("--batch", type=int, default=0, help="fixed batch size (0: symbolic)")
    p.add_argument("--dgc_method", default="paper", choices=["paper", "robust"])
    p.add_argument("--s_max_deg", type=float, default=5.0)
    p.add_argument("--min_depth", type=float, default=0.1)
    p.add_argument("--max_depth", type=float, default=100.0)
    p.add_argument("--platforms", default="cpu,cuda", help="comma-separated: cpu, cuda, rocm, tpu")
    p.add_argument("--relative_only", action="store_true", help="images -> (disp, D_rel) only")
    p.add_argument(
        "--learned_metric",
        action="store_true",
        help="images -> (disp, D_rel, s*D_rel) with the weights' learned metric scale s",
    )
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    return run_or_exit_2(lambda: _export(args))


def _export(args) -> None:
    if args.batch < 0:
        raise ValueError(f"--batch {args.batch} must be >= 0 (0: symbolic)")
    if args.relative_only and args.learned_metric:
        raise ValueError("--relative_only and --learned_metric are exclusive: choose one")
    weights = load_weights_checked(args.load_weights_folder)
    meta = weights.get("meta", {})
    height = args.height or meta.get("height") or 192
    width = args.width or meta.get("width") or 640
    predictor = make_predictor(
        weights,
        min_depth=args.min_depth,
        max_depth=args.max_depth,
        s_max_deg=args.s_max_deg,
        dgc_method=args.dgc_method,
    )
    if args.learned_metric and predictor.metric_scale is None:
        raise ValueError(
            f"--learned_metric: {args.load_weights_folder} has no learned metric scale "
            "(train with --dgc_loss_target scale)"
        )
    blob = export_predictor(
        predictor,
        args.batch or None,
        height,
        width,
        metric=not (args.relative_only or args.learned_metric),
        learned_metric=args.learned_metric,
        platforms=[s.strip() for s in args.platforms.split(",") if s.strip()],
    )
    out = Path(args.out).expanduser()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(blob)
    if args.learned_metric:
        kind = f"metric (learned scale {predictor.metric_scale:.4g})"
    else:
        kind = "relative" if args.relative_only else f"metric ({args.dgc_method} DGC)"
    print(f"wrote {out} ({len(blob)} bytes): {kind}, {height}x{width}, platforms {args.platforms}")


if __name__ == "__main__":
    sys.exit(main())
