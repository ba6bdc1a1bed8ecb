"""Does it learn? Train from scratch on the synthetic train drives, evaluate on the held-out drive.

    python -m experiments.learn_synthetic [--steps 600 --height 64 --width 192 --batch_size 4]
        [--learning_rate 1e-4 --lr_drop 0.75] [--use_stereo]
        [--dgc_loss_weight 0.1] [--also_baseline] [--out_dir experiments/results/learn_synthetic]

Prints (and writes ``results.json``) the steps and wall time of training, and on the held-out
test drive abs_rel, sq_rel, rmse, rmse_log and δ<1.25 with median (gt) scaling and with DGC
scaling, next to a constant-depth predictor scaled by the median. With ``--dgc_loss_weight > 0``
it also reports the median of gt/pred of the raw, unscaled depth (1.0 = metric). With
``--drives N --data_seed S`` (S != 0) the model trains on a generated N-drive set and is also
evaluated on the default set's test drive and on every one of the default set's drives, with a
per-drive breakdown and means over the drives with and without a traffic jam
(``default_test_all_drives``), also with one scale per drive (``--scale_scope drive``: the drive's
median of the per-frame gt or DGC scales). ``--eval_only --load_weights_folder W`` evaluates W. The trained
weights are left in ``<out_dir>/weights`` (and ``weights_baseline`` with ``--also_baseline``),
where the other experiments look for them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dnet_jax.evaluation import depth as ev
from dnet_jax.training.loop import run as train_run
from dnet_jax.config import DEFAULT_DATA_ROOT, Config
from dnet_jax.data import split_files, synthetic_kitti
from experiments import paper_eval as PE

KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")


def _train(args, name: str, baseline: bool, out: Path) -> dict:
    """One training run; with ``--stereo_steps N`` two stages: N steps M+S from scratch, then
    ``--steps`` monocular from those weights (with ``--pose_warmup_steps``)."""
    if args.stereo_steps > 0:
        stage1 = _train_stage(
            args,
            name + "_stereo",
            baseline,
            out,
            steps=args.stereo_steps,
            use_stereo=True,
            load_weights_folder=args.load_weights_folder,
            pose_warmup_steps=0,
            dgc_loss_weight=0.0,
            dest_name="weights_stereo",
        )
        stage2 = _train_stage(
            args,
            name,
            baseline,
            out,
            steps=args.steps,
            use_stereo=False,
            load_weights_folder=Path(stage1["weights"]),
            pose_warmup_steps=args.pose_warmup_steps,
            dgc_loss_weight=args.dgc_loss_weight,
            dest_name="weights_baseline" if baseline else "weights",
        )
        return dict(
            stage2,
            stereo_stage=stage1,
            steps=stage1["steps"] + stage2["steps"],
            wall_s=stage1["wall_s"] + stage2["wall_s"],
        )
    return _train_stage(
        args,
        name,
        baseline,
        out,
        steps=args.steps,
        use_stereo=args.use_stereo,
        load_weights_folder=args.load_weights_folder,
        pose_warmup_steps=args.pose_warmup_steps,
        dgc_loss_weight=args.dgc_loss_weight,
        dest_name="weights_baseline" if baseline else "weights",
    )


def _train_stage(
    args,
    name: str,
    baseline: bool,
    out: Path,
    *,
    steps: int,
    use_stereo: bool,
    load_weights_folder,
    pose_warmup_steps: int,
    dgc_loss_weight: float,
    dest_name: str,
) -> dict:
    cfg = Config(
        data_path=str(args.data_path),
        steps=steps,
        weights_init="scratch",
        log_dir=str(out / "runs"),
        model_name=name,
        log_frequency=max(steps // 4, 1),
        save_step_frequency=max(steps // 4, 1),
        baseline_multiscale=baseline,
        dgc_loss_weight=dgc_loss_weight,
        use_stereo=use_stereo,
        load_weights_folder=str(load_weights_folder or ""),
        pose_warmup_steps=pose_warmup_steps,
        scheduler_step_size=_lr_drop_epoch(args, steps),
        **{k: getattr(args, k) for k in TRAIN_FLAGS},
    ).validate()
    t0 = time.time()
    summary = train_run(cfg)
    wall = time.time() - t0
    dest = out / dest_name
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(cfg.log_path / "weights", dest)
    return {
        "steps": summary["step"],
        "wall_s": wall,
        "final_loss": summary["loss"],
        "weights": str(dest),
        "use_stereo": use_stereo,
        "train_samples_per_s": summary["step"] * cfg.batch_size / wall,
    }


def _lr_drop_epoch(args, steps: int) -> int:
    """Monodepth2's schedule shape: lr ×0.1 after 15 of 20 epochs, i.e. at ``--lr_drop`` (0.75) of
    the step budget, in epochs of the train split (``--lr_drop 1`` keeps the rate constant)."""
    n = len(split_files.read_split(Path(args.data_path) / "splits", "synthetic", "train"))
    steps_per_epoch = max(n // args.batch_size, 1)
    return (
        max(1, int(np.ceil(args.lr_drop * steps / steps_per_epoch))) if args.lr_drop < 1 else 10**6
    )


def _eval(
    weights: Path | None,
    args,
    scaling: str,
    ext: Path | None = None,
    data_path: Path | None = None,
    tag: str = "",
    splits_dir: Path | None = None,
    scope: str = "frame",
) -> dict:
    label = scaling + ("_drive" if scope == "drive" else "")
    cfg = ev.EvalConfig(
        load_weights_folder=str(weights or ""),
        data_path=str(data_path or args.data_path),
        splits_dir=str(splits_dir or ""),
        scale_scope=scope,
        eval_split="synthetic",
        scaling=scaling,
        ext_disp_to_eval=str(ext or ""),
        out_dir=str(args.out_dir / f"eval{tag}_{label}_{'const' if ext else 'model'}"),
        quiet=True,
        batch_size=8,
    )
    res = ev.evaluate(cfg, log=lambda s: None)
    out = {k: res["metrics"][k] for k in KEYS}
    out["gt_scale_median"] = res.get("gt_scale_ratios", {}).get("median")
    if res.get("dgc"):
        out["dgc"] = {k: v for k, v in res["dgc"].items() if not isinstance(v, (list, dict))}
    return out


def _per_frame_rows(eval_dir: Path) -> list[dict]:
    """The rows of an evaluation's per_frame.csv, numbers as float."""
    return PE.read_per_frame(eval_dir / "per_frame.csv")


def _ground_breakdown(args, root: Path, tag: str, min_ratio: float = 0.10) -> dict:
    """Mean abs_rel (median- and DGC-scaled) over the test frames whose *true* ground-pixel ratio is
    at least ``min_ratio``, and over the rest: DGC assumes visible ground, and a traffic jam frame
    (a truck filling the view) has none. Read back from the evaluations' per_frame.csv."""
    out = {"min_true_ground_ratio": min_ratio}
    for scaling in ("gt", "dgc"):
        rows = _per_frame_rows(args.out_dir / f"eval{tag}_{scaling}_model")
        ratio = np.array(
            [
                float(synthetic_kitti.load_truth(root, *r["name"].split())["ground_ratio"])
                for r in rows
            ]
        )
        absrel = np.array([r["abs_rel"] for r in rows])
        sel = ratio >= min_ratio
        out[scaling] = {
            "frames_with_ground": int(sel.sum()),
            "abs_rel_with_ground": float(absrel[sel].mean()) if sel.any() else None,
            "frames_without": int((~sel).sum()),
            "abs_rel_without": float(absrel[~sel].mean()) if (~sel).any() else None,
        }
    return out


def _all_drives_split(root: Path, out: Path) -> Path:
    """A splits folder whose ``synthetic/test_files.txt`` lists every frame of every drive of
    ``root`` (for a model trained on another seed's set, all of them are held out)."""
    marker = synthetic_kitti.read_marker(root)
    d = out / "synthetic"
    d.mkdir(parents=True, exist_ok=True)
    lines = [f"{i['folder']} {k} l" for i in marker["drives_info"] for k in range(marker["frames"])]
    (d / "test_files.txt").write_text("\n".join(lines) + "\n")
    return out


def _drive_breakdown(args, root: Path, tag: str) -> dict:
    """Mean abs_rel per drive and over the drives with and without a traffic jam (the generator's
    ``jam`` flag: a truck and a van drive just ahead, at times filling the view), read back from the
    evaluations' per_frame.csv: ``gt`` median-scaled per frame, ``gt_drive`` one median scale per
    drive (the best any one-scale-per-drive method can do: it bounds how scale-consistent the
    depth is), ``dgc`` DGC per frame, ``dgc_drive`` the drive's median DGC scale."""
    jam = {i["folder"]: bool(i["jam"]) for i in synthetic_kitti.read_marker(root)["drives_info"]}
    rows = {
        s: _per_frame_rows(args.out_dir / f"eval{tag}_{s}_model")
        for s in ("gt", "gt_drive", "dgc", "dgc_drive")
    }
    drive = np.array([r["name"].split()[0] for r in rows["gt"]])
    absrel = {s: np.array([r["abs_rel"] for r in rows[s]]) for s in rows}
    out = {"drives": {}}
    for d in sorted(set(drive)):
        sel = drive == d
        out["drives"][d] = {
            "jam": jam[d],
            "frames": int(sel.sum()),
            **{f"abs_rel_{s}": float(absrel[s][sel].mean()) for s in absrel},
        }
    for name, want in (("jam_drives", True), ("drives_without_jam", False)):
        sel = np.array([jam[d] is want for d in drive])
        out[name] = {
            "frames": int(sel.sum()),
            **{f"abs_rel_{s}": float(absrel[s][sel].mean()) if sel.any() else None for s in absrel},
        }
        if sel.any():
            out[name]["dgc_vs_median"] = out[name]["abs_rel_dgc"] / out[name]["abs_rel_gt"]
            out[name]["dgc_drive_vs_gt_drive"] = (
                out[name]["abs_rel_dgc_drive"] / out[name]["abs_rel_gt_drive"]
            )
    return out


def _constant(args, root: Path, tag: str) -> dict:
    """A constant-depth predictor (one disparity everywhere), median-scaled per frame."""
    n = len(split_files.read_split(Path(root) / "splits", "synthetic", "test"))
    with tempfile.TemporaryDirectory() as tmp:
        const = Path(tmp) / "const.npy"
        np.save(const, np.full((n, args.height, args.width), 0.5, np.float32))
        return _eval(None, args, "gt", ext=const, data_path=root, tag=tag)


SEE_TRAIN = "see python -m dnet_jax.train --help"
# flags that go to the training Config as they are
TRAIN_FLAGS = (
    "height",
    "width",
    "batch_size",
    "learning_rate",
    "num_workers",
    "seed",
    "no_progress",
    "dgc_loss_s_max_deg",
    "dgc_loss_min_ground_ratio",
    "pose_translation_gain",
    "dgc_loss_scale_only",
    "dgc_loss_target",
    "dgc_loss_method",
    "metric_scale_lr",
)


def _flag(p: argparse.ArgumentParser, name: str, default, help: str | None = None, **kw) -> None:
    """``--name``: a store_true flag for a False default, else one value of the default's type."""
    if default is False:
        p.add_argument(f"--{name}", action="store_true", help=help)
    else:
        kw.setdefault("type", type(default))
        p.add_argument(f"--{name}", default=default, help=help, **kw)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _flag(p, "data_path", DEFAULT_DATA_ROOT, type=Path)
    _flag(p, "out_dir", Path(__file__).resolve().parent / "results" / "learn_synthetic", type=Path)
    _flag(p, "steps", 600)
    _flag(p, "height", 64)
    _flag(p, "width", 192)
    _flag(p, "batch_size", 4)
    _flag(p, "learning_rate", 1e-4)
    _flag(
        p,
        "lr_drop",
        0.75,
        "fraction of --steps after which the learning rate drops ×0.1 (1 = never)",
    )
    _flag(p, "num_workers", 4)
    _flag(p, "seed", 0)
    _flag(p, "dgc_loss_weight", 0.0)
    _flag(
        p,
        "use_stereo",
        False,
        "Monodepth2's M+S: the right image is one more source with the known stereo pose",
    )
    _flag(
        p,
        "load_weights_folder",
        None,
        "start from these weights (e.g. an M+S run's weights/, then train monocular: a "
        "stereo warm-up). Default: from scratch",
        type=Path,
    )
    _flag(p, "dgc_loss_s_max_deg", 5.0, "ground-normal angle of the DGC loss's soft ground weight")
    _flag(p, "dgc_loss_min_ground_ratio", 0.0103, SEE_TRAIN)
    _flag(p, "pose_translation_gain", 1.0, SEE_TRAIN)
    _flag(p, "dgc_loss_scale_only", False, "the DGC loss rescales each frame's whole depth map")
    _flag(
        p,
        "dgc_loss_target",
        "scale",
        "what the DGC loss trains: the model's learned metric scale, or the depth net "
        "(see python -m dnet_jax.train --help)",
        choices=["scale", "depth"],
    )
    _flag(p, "dgc_loss_method", "robust", choices=["robust", "paper"])
    _flag(p, "metric_scale_lr", 1e-2, "learned metric scale's lr")
    _flag(p, "pose_warmup_steps", 0, "first N steps train the pose network only (depth frozen)")
    _flag(
        p,
        "stereo_steps",
        0,
        "two stages in one run: N steps M+S from scratch, then --steps monocular from "
        "those weights (use with --pose_warmup_steps)",
    )
    _flag(
        p,
        "drives",
        0,
        "train and test on a generated set of this many drives (seed --data_seed), under "
        "~/.cache/dnet_jax/synthetic_d<N>_s<S>, instead of --data_path; the default set's "
        "test drive is then evaluated too (a held-out drive of another seed)",
    )
    _flag(p, "data_seed", 1)
    _flag(p, "eval_only", False, "no training: evaluate --load_weights_folder as the trained model")
    _flag(p, "also_baseline", False, "also train the baseline decoder (ablation)")
    _flag(p, "no_progress", False)
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.eval_only and not args.load_weights_folder:
        p.error("--eval_only needs --load_weights_folder")
    if args.drives and args.drives < 3:
        p.error(f"--drives must be at least 3 (train, val and test drives), got {args.drives}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    extra_sets = {}
    if args.drives:
        default_set = args.data_path
        args.data_path = DEFAULT_DATA_ROOT.parent / f"synthetic_d{args.drives}_s{args.data_seed}"
        synthetic_kitti.ensure_dataset(args.data_path, drives=args.drives, seed=args.data_seed)
        if (
            args.data_seed != 0 or args.drives < 8
        ):  # seed 0's drives would overlap the default set's
            extra_sets["default_test"] = default_set
    for root in [args.data_path, *extra_sets.values()]:
        if synthetic_kitti.read_marker(root) is None:
            synthetic_kitti.generate(root)

    result = {"settings": {k: str(v) for k, v in vars(args).items()}}
    result["train"] = (
        {"eval_only": True, "weights": str(args.load_weights_folder)}
        if args.eval_only
        else _train(args, "learn_synthetic", False, args.out_dir)
    )
    weights = Path(result["train"]["weights"])
    result["median_scaled"] = _eval(weights, args, "gt")
    result["dgc_scaled"] = _eval(weights, args, "dgc")
    result["unscaled"] = _eval(weights, args, "disable")

    result["constant_median_scaled"] = _constant(args, args.data_path, "")
    result["by_true_ground"] = _ground_breakdown(args, args.data_path, "")
    for tag, root in extra_sets.items():  # the same model on another set's held-out test drive
        result[tag] = {
            "data_path": str(root),
            "median_scaled": _eval(weights, args, "gt", data_path=root, tag="_" + tag),
            "dgc_scaled": _eval(weights, args, "dgc", data_path=root, tag="_" + tag),
            "unscaled": _eval(weights, args, "disable", data_path=root, tag="_" + tag),
            "constant_median_scaled": _constant(args, root, "_" + tag),
            "by_true_ground": _ground_breakdown(args, root, "_" + tag),
        }
        if args.data_seed == 0:
            continue
        # ... and on all of that set's drives: another seed's, so none of them was trained on
        sp = _all_drives_split(root, args.out_dir / f"splits_{tag}_all")
        tag_all = f"_{tag}_all"
        result[tag + "_all_drives"] = {
            "data_path": str(root),
            "split": str(sp / "synthetic" / "test_files.txt"),
            "median_scaled": _eval(weights, args, "gt", data_path=root, tag=tag_all, splits_dir=sp),
            "dgc_scaled": _eval(weights, args, "dgc", data_path=root, tag=tag_all, splits_dir=sp),
            "unscaled": _eval(weights, args, "disable", data_path=root, tag=tag_all, splits_dir=sp),
            "median_scaled_per_drive": _eval(
                weights, args, "gt", data_path=root, tag=tag_all, splits_dir=sp, scope="drive"
            ),
            "dgc_scaled_per_drive": _eval(
                weights, args, "dgc", data_path=root, tag=tag_all, splits_dir=sp, scope="drive"
            ),
            "by_drive": _drive_breakdown(args, root, tag_all),
        }

    if args.also_baseline:
        result["train_baseline"] = _train(args, "learn_synthetic_baseline", True, args.out_dir)
        result["baseline_median_scaled"] = _eval(
            Path(result["train_baseline"]["weights"]), args, "gt"
        )

    ms, dg, cst = result["median_scaled"], result["dgc_scaled"], result["constant_median_scaled"]
    result["targets"] = {
        "abs_rel_vs_constant": ms["abs_rel"] / cst["abs_rel"],
        "abs_rel_le_half_constant": ms["abs_rel"] <= 0.5 * cst["abs_rel"],
        "dgc_vs_median_abs_rel": dg["abs_rel"] / ms["abs_rel"],
        "dgc_within_10pct_of_median": abs(dg["abs_rel"] / ms["abs_rel"] - 1) <= 0.10,
        "raw_median_gt_over_pred": result["unscaled"]["gt_scale_median"],
    }
    (args.out_dir / "results.json").write_text(json.dumps(result, indent=1, default=str))
    print(json.dumps(result, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
