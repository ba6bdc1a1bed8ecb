"""``python -m dnet_jax.export``: the metric-depth function as a portable StableHLO file.

    python -m dnet_jax.export --load_weights_folder W --out model.stablehlo \\
        [--height 192 --width 640] [--dgc_method robust] [--platforms cpu,cuda] [--batch N]
        [--relative_only | --learned_metric]

The artefact (:mod:`dnet_jax.inference.exported`) holds the network, disp → depth, DGC and the metric
depth: ``load_exported(open(F, "rb").read())(images, K, cam_height)``. Without ``--batch``
the artefact has a symbolic batch dimension; ``--relative_only`` exports images → (disp, D_rel);
``--learned_metric`` exports images → (disp, D_rel, s · D_rel) with the weights' learned metric
scale s (no K or camera height needed).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from dnet_jax.cli import check_ranges, flag, parse_dataclass, parser_from_dataclass, run_or_exit_2
from dnet_jax.weights.checked import load_weights_checked
from dnet_jax.inference.exported import export_predictor
from dnet_jax.inference.predictor import make_predictor


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """``python -m dnet_jax.export``'s flags."""

    load_weights_folder: str | None = flag(None, "DNet checkpoint or .pth folder", required=True)
    out: str | None = flag(None, "the artefact's file", required=True)
    height: int | None = flag(None, "input height (default: the weights')", type=int, ge=32)
    width: int | None = flag(None, "input width (default: the weights')", type=int, ge=32)
    batch: int | None = flag(
        None, "fixed batch size (default: a symbolic batch dimension)", type=int, ge=1
    )
    dgc_method: str = flag(
        "paper", "DGC's ground: the paper's normals, or a fitted plane", choices=("paper", "robust")
    )
    s_max_deg: float = flag(5.0, "the paper method's S_max (degrees)", gt=0, lt=90)
    min_depth: float = flag(0.1, "the depth at disparity 1", gt=0)
    max_depth: float = flag(100.0, "the depth at disparity 0", gt=0)
    platforms: str = flag("cpu,cuda", "comma-separated: cpu, cuda, rocm, tpu")
    relative_only: bool = flag(False, "images -> (disp, D_rel) only")
    learned_metric: bool = flag(
        False, "images -> (disp, D_rel, s*D_rel) with the weights' learned metric scale s"
    )


def main(argv=None) -> int:
    p = parser_from_dataclass(ExportConfig, "python -m dnet_jax.export", __doc__.splitlines()[0])
    args = parse_dataclass(ExportConfig, p, argv)
    return run_or_exit_2(lambda: _export(args))


def _export(args: ExportConfig) -> None:
    check_ranges(args)
    if not args.min_depth < args.max_depth:
        raise ValueError(f"--min_depth {args.min_depth} must be < --max_depth {args.max_depth}")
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
        args.batch,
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
