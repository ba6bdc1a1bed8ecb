"""Why DGC-scaled depth trails ground-truth-scaled depth: the gap decomposed, frame by frame.

    python -m experiments.dgc_gap [--load_weights_folder W | --ext_disp_to_eval D.npy | --exact]
        [--data_path DIR] [--eval_split synthetic] [--out_dir DIR]

On a synthetic split (exact depth, road mask and camera height per frame), for each frame i with
predicted depth D (``1 / disp`` at the truth's size) and truth D*:

* **scale consistency**: the ground-truth ratio ``r_i = median(D*) / median(D)`` over the Eigen
  mask, its spread ``std(r_i / median r)``, and abs_rel with one ratio per frame against one per
  drive (``r_d = median_{i in d} r_i``);
* **the ground found**: DGC's ground mask G (paper: normals within S_max of (0, 1, 0)) against
  the rendered road R: recall ``|G ∩ R°| / |R°|`` over the road's interior R° (the pixels whose
  eight neighbours are road too, where a normal sees the road alone) and precision
  ``|G ∩ R| / |G|``;
* **the predicted road's geometry** on R°: the angle between the predicted normals N and the
  true road normal n* (the total-least-squares plane of the true road points), and the heights
  ``h = |N · P|`` in metres (``r_i · h``): their spread ``(q75 − q25) / median`` and their bias
  ``median(r_i · h) / h_R − 1``; the same along the true normal, ``|n* · P|``, which is the
  predicted road's shape alone (its normals left out), over all of R° and per band of true
  depth;
* **the depth's distortion**: the slope k of ``log D = k log D* + c`` over the Eigen mask and over
  the road (k = 1: the depth is right up to a scale; k < 1: the far is too near against the
  near, which any single scale, ground truth's or DGC's, leaves as error);
* **DGC's scale against its ground**: ``e = f / r_i − 1`` for the paper's mask, for the true road
  R° in its place (``f = h_R / median_{R°} h``), and for the robust fitted plane; and the road's
  own ground-truth ratio ``r_road = median_R(D*) / median_R(D)`` against ``r_i``.

On exact depth (``--exact``: ``D = D* / 40``, an unknown scale) the planarity error is 0, the
recall is 1 and every scale equals the truth. Writes ``dgc_gap.json`` (per-frame records and
their summary) and ``dgc_gap.png`` (per-frame scale error against the ground ratio, the paper's
mask and the robust plane side by side, each beside the true road's).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dnet_jax import camera, dgc
from dnet_jax import metrics as M
from dnet_jax.data import synthetic_kitti
from dnet_jax.evaluation.config import EvalConfig
from dnet_jax.evaluation.disparity import load_ext_disps, resize_disp
from dnet_jax.evaluation.scaling import drive_medians, fill_invalid, ratio_stats
from dnet_jax.evaluation.split import EvalSplit
from experiments import fig_ground_ratio as FG
from experiments import paper_eval as PE
from experiments import paper_tables as PT

NAME = "dgc_gap"
EXACT_SCALE = 40.0  # --exact predicts D* / EXACT_SCALE: a relative depth with a known scale
SKY_DEPTH = 100.0  # metres: --exact's sky, the depth net's max_depth
DEPTH_BANDS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0)  # metres of true depth, for the height bias


def road_interior(road: np.ndarray) -> np.ndarray:
    """R°: road pixels whose 8 neighbours are road (the border rows and columns excluded): the
    road eroded by a 3×3 square. (H, W) bool -> (H, W) bool."""
    kernel = np.ones((3, 3), np.uint8)
    return cv2.erode(road.astype(np.uint8), kernel, borderValue=0).astype(bool)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``P = D · K⁻¹ (u, v, 1)ᵀ``: (H, W), (3, 3) -> (H, W, 3), float64."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return rays * np.asarray(depth, np.float64)[..., None]


def plane_normal(points: np.ndarray) -> tuple[np.ndarray, float]:
    """The total-least-squares plane of (n, 3) points: its unit normal n* (pointing down, +Y)
    and its distance from the origin, ``|n* · centroid|``."""
    c = points.mean(0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
    n = n if n[1] >= 0 else -n
    return n, float(abs(n @ c))


def log_slope(gt: np.ndarray, pred: np.ndarray) -> float:
    """The least-squares slope k of ``log D = k log D* + c`` over the pixels given (1 where D is
    D* up to a scale; under 1 where the far is predicted too near against the near)."""
    if gt.size < 10:
        return float("nan")
    x, y = np.log(gt), np.log(pred)
    x = x - x.mean()
    return float(np.sum(x * (y - y.mean())) / max(np.sum(x * x), 1e-30))


def _spread(h: np.ndarray) -> float:
    q25, q50, q75 = np.percentile(h, [25, 50, 75])
    return float((q75 - q25) / q50) if q50 > 0 else float("nan")


def frame_record(
    pred: np.ndarray,
    gt: np.ndarray,
    road: np.ndarray,
    K: np.ndarray,
    h_real: float,
    paper: dict,
    robust: dict,
) -> dict:
    """The decomposition of one frame (module docstring). ``pred``, ``gt``: (H, W) depth (gt 0 =
    no surface), ``road`` (H, W) bool, K (3, 3) in pixels, ``paper`` / ``robust``: that frame's
    DGC (scale, valid, ground_ratio; paper also ``mask`` (H, W) and ``normals`` (H, W, 3))."""
    h, w = gt.shape
    eig = M.valid_mask(gt, True)
    r = M.median_scale(gt[eig], pred[eig])
    rec = {"gt_scale": r, "road_ratio": float(road.mean())}
    rec["log_slope"] = log_slope(gt[eig], pred[eig])
    rec["log_slope_road"] = log_slope(gt[eig & road], pred[eig & road])
    inner = road_interior(road)
    n_inner = int(inner.sum())
    G = np.asarray(paper["mask"], bool)
    rec["recall"] = float((G & inner).sum() / n_inner) if n_inner else float("nan")
    rec["precision"] = float((G & road).sum() / G.sum()) if G.any() else float("nan")
    for name, res in (("paper", paper), ("robust", robust)):
        ok = bool(res["valid"])
        rec[f"{name}_valid"] = ok
        rec[f"{name}_ground_ratio"] = float(res["ground_ratio"])
        rec[f"{name}_scale_error"] = float(res["scale"] / r - 1.0) if ok else float("nan")
    nan = float("nan")
    rec.update(normal_angle_deg=nan, height_spread=nan, height_bias=nan, true_road_scale_error=nan)
    rec.update(road_gt_scale_over_gt_scale=nan, true_plane_height=nan, height_bias_true_normal=nan)
    rec.update({f"height_bias_{lo:g}_{hi:g}m": nan for lo, hi in zip(DEPTH_BANDS, DEPTH_BANDS[1:])})
    if n_inner < 3:
        return rec
    P_true = backproject(gt, K)[inner]
    n_true, h_true = plane_normal(P_true)
    rec["true_plane_height"] = h_true
    N = np.asarray(paper["normals"], np.float64)[inner]
    N /= np.maximum(np.linalg.norm(N, axis=-1, keepdims=True), 1e-12)
    rec["normal_angle_deg"] = float(
        np.degrees(np.median(np.arccos(np.clip(np.abs(N @ n_true), 0, 1))))
    )
    P = backproject(pred, K)[inner]
    heights = np.abs(np.sum(N * P, -1)) * r
    rec["height_spread"] = _spread(heights)
    rec["height_bias"] = float(np.median(heights) / h_real - 1.0)
    # the same along the true normal: the predicted road's shape alone, without its normals
    along = np.abs(P @ n_true) * r
    rec["height_bias_true_normal"] = float(np.median(along) / h_real - 1.0)
    z = gt[inner]
    for lo, hi in zip(DEPTH_BANDS, DEPTH_BANDS[1:]):
        sel = (z >= lo) & (z < hi)
        if sel.sum() >= 20:
            rec[f"height_bias_{lo:g}_{hi:g}m"] = float(np.median(along[sel]) / h_real - 1.0)
    f_road = h_real / (np.median(heights) / r)
    rec["true_road_scale_error"] = float(f_road / r - 1.0)
    on_road = road & (gt > 0)
    rec["road_gt_scale_over_gt_scale"] = float(M.median_scale(gt[on_road], pred[on_road]) / r)
    return rec


def _dgc(depth: np.ndarray, K: np.ndarray, h_real: np.ndarray, method: str) -> dict:
    """DGC as ``evaluate --scaling dgc`` runs it: its S_max and ground-ratio gate."""
    cfg = EvalConfig()
    res = dgc.dgc_scale(
        depth,
        K,
        h_real,
        method=method,
        s_max_deg=cfg.s_max_deg,
        min_ground_ratio=cfg.dgc_min_ground_ratio,
        return_normals=method == "paper",
    )
    out = {k: np.asarray(getattr(res, k)) for k in ("scale", "valid", "ground_ratio")}
    if method == "paper":
        out["mask"], out["normals"] = np.asarray(res.ground_mask), np.asarray(res.normals)
    return out


def decompose(
    pred_disps: Sequence[np.ndarray],
    split: EvalSplit,
    *,
    intrinsics: str = "average",
    batch: int = 8,
) -> tuple[list[dict], dict]:
    """One :func:`frame_record` per line of ``split`` (a synthetic split), ``pred_disps[i]`` its
    disparity (h, w) at any size; DGC at the truth's size with the average K (``intrinsics``
    "average", as ``evaluate``'s default) or each frame's truth K ("truth"). Returns the records
    (each with its drive and abs_rel under each scaling) and the mean abs_rel per scaling."""
    records, scored = [], []
    lines = split.lines
    for i0 in range(0, len(lines), batch):
        chunk = lines[i0 : i0 + batch]
        truths = []
        for line in chunk:
            folder, frame, *side = line.split()
            truths.append(
                synthetic_kitti.load_truth(split.root, folder, int(frame), (side or ["l"])[0])
            )
        gts = [np.asarray(t["depth"], np.float64) for t in truths]
        shape = gts[0].shape
        preds = []
        for k, gt in enumerate(gts):
            if gt.shape != shape:
                raise PE.ExperimentError(f"{chunk[k]}: truth {gt.shape}, the split's first {shape}")
            with np.errstate(divide="ignore"):
                d = 1.0 / resize_disp(pred_disps[i0 + k], *shape).astype(np.float64)
            preds.append(np.clip(np.nan_to_num(d, nan=1e4, posinf=1e4), 1e-6, 1e4))
        Ks = [
            camera.intrinsics(*shape, dtype=np.float64) if intrinsics == "average" else t["K"]
            for t in truths
        ]
        h_r = np.array([float(t["camera_height"]) for t in truths], np.float32)
        depth = np.stack(preds).astype(np.float32)
        K = np.stack(Ks).astype(np.float32)
        paper, robust = _dgc(depth, K, h_r, "paper"), _dgc(depth, K, h_r, "robust")
        for k, line in enumerate(chunk):
            rec = frame_record(
                preds[k],
                gts[k],
                np.asarray(truths[k]["ground"], bool),
                np.asarray(Ks[k], np.float64),
                float(h_r[k]),
                {key: v[k] for key, v in paper.items()},
                {key: v[k] for key, v in robust.items()},
            )
            rec["paper_scale"], rec["robust_scale"] = (
                float(paper["scale"][k]),
                float(robust["scale"][k]),
            )
            records.append({"name": line, "drive": line.split()[0], **rec})
            m = M.valid_mask(gts[k], True)
            scored.append((gts[k][m].astype(np.float32), preds[k][m].astype(np.float32)))
    return records, score(records, scored)


SCALINGS = ("gt", "gt_drive", "paper", "paper_drive", "robust", "robust_drive")


def score(records: list[dict], scored: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict:
    """abs_rel of every frame under each of :data:`SCALINGS` (added to its record as
    ``abs_rel_<scaling>``) and their means: the frame's own ratio r_i or its drive's, DGC's
    per-frame scale (an invalid frame takes the median of the valid ones, as ``evaluate``) or
    the median of its drive's valid scales."""
    names = [r["name"] for r in records]
    gt = np.array([r["gt_scale"] for r in records])
    scales = {"gt": gt, "gt_drive": drive_medians(gt, names, float(np.median(gt)))}
    for m in ("paper", "robust"):
        valid = np.array([r[f"{m}_valid"] for r in records])
        raw = np.array([r[f"{m}_scale"] for r in records])
        scales[m], fallback = fill_invalid(raw, valid)
        scales[f"{m}_drive"] = drive_medians(np.where(valid, raw, np.nan), names, fallback)
        if not valid.any():  # no scale to fill with: no score, rather than the fallback's 1.0
            scales[m] = scales[f"{m}_drive"] = np.full(len(records), np.nan)
    for r, s in zip(records, scales["gt_drive"]):
        r["drive_gt_scale"] = float(s)
    means = {}
    for name in SCALINGS:
        vals = []
        for r, (g, p), s in zip(records, scored, scales[name]):
            ok = g.size and np.isfinite(s)
            e = float(M.compute_errors(g, M.clip_depth(p * s))[0]) if ok else float("nan")
            r[f"abs_rel_{name}"] = e
            vals.append(e)
        vals = np.array(vals)
        means[name] = float(np.mean(vals[np.isfinite(vals)])) if np.isfinite(vals).any() else None
    return means


def _median(records: Sequence[dict], key: str, absolute: bool = False) -> float | None:
    v = np.array([r[key] for r in records], np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    return float(np.median(np.abs(v) if absolute else v))


def summarise(records: Sequence[dict], means: dict) -> dict:
    """The decomposition over ``records``: medians over the frames where a quantity exists."""
    gt = [r["gt_scale"] for r in records]
    within = [
        np.std(np.array([r["gt_scale"] for r in records if r["drive"] == d]) / s)
        for d, s in {r["drive"]: r["drive_gt_scale"] for r in records}.items()
    ]
    bands = [f"height_bias_{lo:g}_{hi:g}m" for lo, hi in zip(DEPTH_BANDS, DEPTH_BANDS[1:])]
    out = {
        "frames": len(records),
        "drives": len({r["drive"] for r in records}),
        "abs_rel": means,
        "abs_rel_over_gt": {k: None if v is None else v / means["gt"] for k, v in means.items()},
        "scale_consistency": {
            "gt_ratio": ratio_stats(gt),
            "gt_ratio_std_within_drive_mean": float(np.mean(within)),
        },
        "ground_found_paper": {
            "recall_median": _median(records, "recall"),
            "precision_median": _median(records, "precision"),
            "ground_ratio_median": _median(records, "paper_ground_ratio"),
            "road_ratio_median": _median(records, "road_ratio"),
        },
        "road_geometry": {
            "normal_angle_deg_median": _median(records, "normal_angle_deg"),
            "height_spread_median": _median(records, "height_spread"),
            "height_bias_median": _median(records, "height_bias"),
            "height_bias_true_normal_median": _median(records, "height_bias_true_normal"),
            "height_bias_by_true_depth": {b: _median(records, b) for b in bands},
            "road_gt_scale_over_gt_scale_median": _median(records, "road_gt_scale_over_gt_scale"),
            "log_slope_median": _median(records, "log_slope"),
            "log_slope_road_median": _median(records, "log_slope_road"),
        },
        "scale_error": {},
        "dgc_better_than_gt_abs_rel": {},
    }
    for name, key in (
        ("paper", "paper_scale_error"),
        ("true_road", "true_road_scale_error"),
        ("robust", "robust_scale_error"),
    ):
        n_valid = int(sum(np.isfinite(r[key]) for r in records))
        out["scale_error"][name] = {
            "valid_frames": n_valid,
            "median": _median(records, key),
            "median_abs": _median(records, key, absolute=True),
        }
    for m in ("paper", "robust"):  # over the frames DGC gives a scale
        pairs = [(r[f"abs_rel_{m}"], r["abs_rel_gt"]) for r in records if r[f"{m}_valid"]]
        ok = [(a, b) for a, b in pairs if np.isfinite(a) and np.isfinite(b)]
        better = sum(a < b for a, b in ok)
        out["dgc_better_than_gt_abs_rel"][m] = better / len(ok) if ok else None
        out["dgc_better_than_gt_abs_rel"][f"{m}_frames"] = len(ok)
    return out


def plot(records: Sequence[dict], path: Path, title: str, threshold: float) -> Path:
    """Per method (paper, robust) the per-frame scale error (%) against its ground ratio (%),
    with the true road's error against the road ratio in grey; a third panel the height bias
    by band of true depth (median and quartiles over the frames)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15.0, 4.0), dpi=110)
    FigureCanvasAgg(fig)
    col = lambda k: np.array([r[k] for r in records], np.float64)  # noqa: E731
    true_x, true_e = np.maximum(col("road_ratio"), 1e-4) * 100, col("true_road_scale_error") * 100
    for k, m in enumerate(("paper", "robust")):
        ax = fig.add_subplot(1, 3, k + 1)
        x, e = np.maximum(col(f"{m}_ground_ratio"), 1e-4) * 100, col(f"{m}_scale_error") * 100
        ok = np.isfinite(e)
        ax.scatter(true_x, true_e, s=6, c="0.7", label="true road as the ground")
        ax.scatter(x[ok], e[ok], s=8, c="tab:blue", label=f"{m} DGC's ground")
        FG.ground_ratio_axes(ax, threshold, f"{m} DGC: {int(ok.sum())} of {len(records)} valid")
    ax = fig.add_subplot(1, 3, 3)
    bands = list(zip(DEPTH_BANDS, DEPTH_BANDS[1:]))
    for j, (lo, hi) in enumerate(bands):
        v = col(f"height_bias_{lo:g}_{hi:g}m") * 100
        v = v[np.isfinite(v)]
        if v.size:
            q = np.percentile(v, [25, 50, 75])
            ax.errorbar(j, q[1], yerr=[[q[1] - q[0]], [q[2] - q[1]]], fmt="o", c="tab:blue")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xticks(range(len(bands)), [f"{lo:g}-{hi:g}" for lo, hi in bands])
    ax.set_xlabel("true depth of the road pixel (m)")
    ax.set_ylabel("height bias r_i |n*.P| / h_R - 1 (%)")
    ax.set_title("the predicted road's height along the true normal n*, by distance", fontsize=9)
    return FG.save_figure(fig, path, title)


def build_parser() -> argparse.ArgumentParser:
    p = PE.script_parser(NAME, __doc__.splitlines()[0])
    PE.add_model_args(p)
    p.add_argument(
        "--exact",
        action="store_true",
        help=f"decompose the truth's own depth (D* / {EXACT_SCALE:g}) instead of a model's",
    )
    p.add_argument(
        "--truth_intrinsics",
        action="store_true",
        help="give DGC each frame's true K (default: the average K, as evaluate)",
    )
    return p


def exact_disparities(split: EvalSplit) -> list[np.ndarray]:
    """``EXACT_SCALE / D*`` of every line; the sky (D* = 0) at SKY_DEPTH, the network's
    farthest depth."""
    out = []
    for folder, frame in split.frames:
        d = np.asarray(synthetic_kitti.load_truth(split.root, folder, frame)["depth"], np.float64)
        with np.errstate(divide="ignore"):
            out.append(np.where(d > 0, EXACT_SCALE / d, EXACT_SCALE / SKY_DEPTH).astype(np.float32))
    return out


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    split_args = PE.Split.from_args(args)
    if not split_args.is_synthetic:
        raise PE.ExperimentError(
            f"--eval_split {args.eval_split}: the decomposition needs the synthetic set's truth"
        )
    split = EvalSplit.open(args.eval_split, args.data_path, args.splits_dir, log=print)
    if args.exact:
        disps, source = exact_disparities(split), f"exact depth / {EXACT_SCALE:g}"
    else:
        model = PE.dnet_model(args)
        disps_path = PE.predict(split_args, model, args.out_dir)
        disps, source = list(load_ext_disps(disps_path)), model.source
    records, means = decompose(
        disps, split, intrinsics="truth" if args.truth_intrinsics else "average"
    )
    out = {
        "script": NAME,
        "data": split_args.describe(),
        "model": source,
        "summary": summarise(records, means),
        "per_drive": {
            d: summarise([r for r in records if r["drive"] == d], means_of(records, d))
            for d in dict.fromkeys(r["drive"] for r in records)
        },
        "per_frame": records,
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    png = plot(
        records,
        args.out_dir / f"{NAME}.png",
        f"DGC's scale decomposed: {source} on the {args.eval_split} split",
        PT.GROUND_RATIO_THRESHOLD,
    )
    path = PE.write_json(args.out_dir / f"{NAME}.json", out)
    print_summary(out["summary"])
    print(f"-> Wrote {png} and {path}")
    return 0


def means_of(records: Sequence[dict], drive: str) -> dict:
    """The mean abs_rel per scaling over one drive's records (None where none has one)."""
    out = {}
    for s in SCALINGS:
        v = np.array([r[f"abs_rel_{s}"] for r in records if r["drive"] == drive])
        out[s] = float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else None
    return out


def print_summary(s: dict) -> None:
    a, o = s["abs_rel"], s["abs_rel_over_gt"]
    print(f"{s['frames']} frames of {s['drives']} drives, abs_rel (x ground-truth per frame):")
    for k in SCALINGS:
        score = "-  (no frame with a DGC scale)" if a[k] is None else f"{a[k]:.4f}  ({o[k]:.2f}x)"
        print(f"  {k:>13}  {score}")
    sc = s["scale_consistency"]
    print(
        f"  gt ratio std {sc['gt_ratio']['std']:.3f} (within a drive, mean "
        f"{sc['gt_ratio_std_within_drive_mean']:.3f})"
    )
    g, geo = s["ground_found_paper"], s["road_geometry"]
    fmt = lambda v, spec=".3f": "-" if v is None else format(v, spec)  # noqa: E731
    print(
        f"  paper ground: recall {fmt(g['recall_median'])}, precision "
        f"{fmt(g['precision_median'])}, ratio {fmt(g['ground_ratio_median'], '.4f')} (road "
        f"{fmt(g['road_ratio_median'], '.4f')})"
    )
    print(
        f"  road: normal angle {fmt(geo['normal_angle_deg_median'], '.2f')} deg, height spread "
        f"{fmt(geo['height_spread_median'])}, bias {fmt(geo['height_bias_median'], '+.3f')} "
        f"(along n* {fmt(geo['height_bias_true_normal_median'], '+.3f')}), "
        f"road/all gt ratio {fmt(geo['road_gt_scale_over_gt_scale_median'])}"
    )
    print(
        f"  log D against log D*: slope {fmt(geo['log_slope_median'])} (road alone "
        f"{fmt(geo['log_slope_road_median'])})"
    )
    print(
        "  height bias by true depth: "
        + ", ".join(
            f"{k[12:]} {fmt(v, '+.3f')}" for k, v in geo["height_bias_by_true_depth"].items()
        )
    )
    for k, e in s["scale_error"].items():
        print(
            f"  scale error {k:>9}: median {fmt(e['median'], '+.3f')}, median |e| "
            f"{fmt(e['median_abs'])}, {e['valid_frames']} valid"
        )
    b = s["dgc_better_than_gt_abs_rel"]
    print(
        f"  DGC better than gt (abs_rel, frames with a DGC scale): paper {fmt(b['paper'])} of "
        f"{b['paper_frames']}, robust {fmt(b['robust'])} of {b['robust_frames']}"
    )
    gt, dgc_ = PT.ABSOLUTE[("DNet", "GT")][0], PT.ABSOLUTE[("DNet", "DGC")][0]
    print(
        f"  the paper ({PT.PAPER_DATA}): gt {gt:.3f}, DGC {dgc_:.3f} ({dgc_ / gt:.2f}x), DGC "
        f"better on {PT.DGC_BETTER['abs_rel']:.1%} of the frames"
    )


if __name__ == "__main__":
    sys.exit(PE.run_script(main))
