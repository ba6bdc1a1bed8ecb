"""What ``python -m dnet_jax.train --preset quickstart`` shows once it has trained.

On the held-out test drives of the synthetic set (its test split, built like KITTI's Eigen
split: ``docs/synthetic.md``), for the run's exported weights:

* abs_rel with each frame's depth scaled by the ground-truth median (Monodepth2's monocular
  protocol), next to a constant depth scaled the same way;
* abs_rel with DGC's scale f = h_real / median(h_i), which needs no ground truth, and the raw
  ratio median(D_gt) / median(D_pred) (1 for a model that predicts metres by itself);
* ``<run>/quickstart/depth.png``: the first test frame above its colour-mapped disparity;
* ``<run>/quickstart/depth_metric.png``: its DGC-scaled depth in metres, with a colour bar
  (relative units, said so in the title, when DGC finds too little ground);
* ``<run>/quickstart/report.json``: the figures above.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

from dnet_jax import dgc
from dnet_jax.camera import intrinsics
from dnet_jax.config import Config
from dnet_jax.data import split_files, synthetic_kitti
from dnet_jax.data.pipeline import resize_pyramid
from dnet_jax.evaluation import depth as ev
from dnet_jax.evaluation.config import EvalConfig
from dnet_jax.inference.predictor import make_predictor
from dnet_jax.training.run_log import colormap_disparity
from dnet_jax.camera import KITTI_CAMERA_HEIGHT

IMAGE_BATCH = 8  # frames per network and DGC call when looking for the depth image's frame


def _evaluate(
    cfg: Config, out: Path, scaling: str, weights: Path | None, ext: Path | None, **flags
):
    return ev.evaluate(
        ev.EvalConfig(
            load_weights_folder=None if weights is None else str(weights),
            ext_disp_to_eval=None if ext is None else str(ext),
            data_path=str(cfg.resolved_data_path),
            splits_dir=str(cfg.resolved_splits_dir),
            eval_split="synthetic",
            scaling=scaling,
            height=cfg.height,
            width=cfg.width,
            quiet=True,
            batch_size=8,
            out_dir=str(out),
            **flags,
        ),
        log=lambda _: None,
    )


def scores(cfg: Config, weights: Path, out: Path) -> dict:
    """abs_rel of ``weights`` (median- and DGC-scaled) and of a constant depth (median-scaled).
    The network runs once: the DGC-scaled score reads the disparities the first pass saved."""
    lines = split_files.read_split(cfg.resolved_splits_dir, "synthetic", "test")
    n = len(lines)
    median = _evaluate(
        cfg, out / "eval_median", "gt", weights, None, save_pred_disps=True, no_dgc_report=True
    )
    disps = out / "eval_median" / "disps_synthetic_split.npy"
    dgc = _evaluate(cfg, out / "eval_dgc", "dgc", None, disps)
    with tempfile.TemporaryDirectory() as tmp:
        const = Path(tmp) / "constant.npy"
        np.save(const, np.full((n, cfg.height, cfg.width), 0.5, np.float32))
        constant = _evaluate(cfg, out / "eval_constant", "gt", None, const, no_dgc_report=True)
    return {
        "frames": n,
        "drives": len({line.split()[0] for line in lines}),
        "abs_rel_median_scaled": median["metrics"]["abs_rel"],
        "abs_rel_constant": constant["metrics"]["abs_rel"],
        "abs_rel_dgc_scaled": dgc["metrics"]["abs_rel"],
        "raw_gt_over_pred": median.get("gt_scale_ratios", {}).get("median"),
    }


def _test_frames(cfg: Config) -> list[tuple[np.ndarray, float, str]]:
    """The test split's frames: (RGB uint8 (H, W, 3), camera height h_R, "folder frame")."""
    root = cfg.resolved_data_path
    marker = synthetic_kitti.read_marker(root) or {}
    ext = ".png" if marker.get("png") else ".jpg"
    heights = {d["folder"]: d["camera_height"] for d in marker.get("drives_info", [])}
    frames = []
    for line in split_files.read_split(cfg.resolved_splits_dir, "synthetic", "test"):
        folder, frame, _ = line.split()
        path = root / folder / "image_02" / "data" / f"{int(frame):010d}{ext}"
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise FileNotFoundError(f"cannot read the test frame {path}")
        frames.append(
            (bgr[..., ::-1], float(heights.get(folder, KITTI_CAMERA_HEIGHT)), f"{folder} {frame}")
        )
    return frames


def images(cfg: Config, weights: Path, out: Path) -> dict:
    """Write ``depth.png`` (the first test frame above its disparity) and ``depth_metric.png``
    (the depth in metres of the first test frame DGC gives a scale, else the first frame's
    relative depth); returns their paths and that frame's DGC result. The frames go through the
    network and DGC in batches of ``IMAGE_BATCH`` up to the first with a DGC scale."""
    import matplotlib  # a head-less backend set before pyplot loads, only when drawing

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = _test_frames(cfg)
    h0, w0 = frames[0][0].shape[:2]
    predict = make_predictor(weights)
    up = lambda a: cv2.resize(a, (w0, h0), interpolation=cv2.INTER_LINEAR)  # noqa: E731
    # DGC as the evaluation's DGC-scaled score takes it: at the input's size, its settings
    settings, K = EvalConfig(), intrinsics(h0, w0)
    disp = None
    for start in range(0, len(frames), IMAGE_BATCH):  # up to the first frame with a DGC scale
        chunk = frames[start : start + IMAGE_BATCH]
        x = np.stack([resize_pyramid(f[0], cfg.height, cfg.width, 1, resize_filter="area")[0]
                      for f in chunk])  # fmt: skip
        res = predict(x)
        disp = up(np.asarray(res["disp"])[0, ..., 0]) if disp is None else disp
        depth_rel = np.stack([up(d[..., 0]) for d in np.asarray(res["depth"])])
        h_r = np.array([f[1] for f in chunk], np.float32)  # each drive's camera height
        g = dgc.dgc_scale(depth_rel, K, h_r, s_max_deg=settings.s_max_deg,
                          min_ground_ratio=settings.dgc_min_ground_ratio)  # fmt: skip
        valid = np.asarray(g.valid)
        if valid.any() or start == 0:
            k = int(np.argmax(valid)) if valid.any() else 0
            i, ok = start + k, bool(valid[k])
            scale, ratio, depth = float(g.scale[k]), float(g.ground_ratio[k]), depth_rel[k]
        if valid.any():
            break
    depth = depth * (scale if ok else 1.0)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"depth_png": out / "depth.png", "depth_metric_png": out / "depth_metric.png"}
    stacked = np.concatenate([frames[0][0], (colormap_disparity(disp) * 255).astype(np.uint8)], 0)
    if not cv2.imwrite(str(paths["depth_png"]), stacked[..., ::-1]):
        raise OSError(f"cannot write {paths['depth_png']}")
    fig, ax = plt.subplots(figsize=(w0 / 80 + 1.5, h0 / 80 + 0.6), dpi=100)
    shown = ax.imshow(depth, cmap="magma_r", vmin=0, vmax=float(np.percentile(depth, 95)))
    ax.set_axis_off()
    name = frames[i][2]
    ax.set_title(
        f"{name}: DGC scale {scale:.2f}, ground {100 * ratio:.1f} %"
        if ok
        else f"{name}: relative depth (DGC invalid: ground {100 * ratio:.2f} %)",
        fontsize=8,
    )
    label = "depth (m)" if ok else "relative depth"
    fig.colorbar(shown, ax=ax, fraction=0.03).set_label(label)
    fig.savefig(paths["depth_metric_png"], bbox_inches="tight")
    plt.close(fig)
    return {
        **{k: str(v) for k, v in paths.items()},
        "metric_frame": name,
        "dgc_valid": ok,
        "dgc_scale": scale,
    }


def report(cfg: Config, log=print) -> dict:
    """Score the run of ``cfg`` and write its images (module docstring); prints a summary."""
    weights, out = cfg.log_path / "weights", cfg.log_path / "quickstart"
    result = {**scores(cfg, weights, out), **images(cfg, weights, out)}
    (out / "report.json").write_text(json.dumps(result, indent=1))
    ms, c = result["abs_rel_median_scaled"], result["abs_rel_constant"]
    log(f"held-out test drives ({result['frames']} frames of {result['drives']} drives), abs_rel:")
    log(f"  median-scaled   {ms:.3f}   (a constant depth: {c:.3f}; {ms / c:.2f}x)")
    log(
        f"  DGC-scaled      {result['abs_rel_dgc_scaled']:.3f}   (no ground truth; "
        f"raw gt/pred {result['raw_gt_over_pred']:.1f})"
    )
    log(f"images: {result['depth_png']}, {result['depth_metric_png']}")
    log(f"TensorBoard: tensorboard --logdir {cfg.log_path}")
    return result
