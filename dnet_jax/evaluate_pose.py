"""``python -m dnet_jax.evaluate_pose``: trajectory error of the pose network on 5-frame snippets.

Protocol (Monodepth2's ``evaluate_pose.py``, facts only):

* every split line ``i`` gives the pair of frames ``(i, i+1)``; the pose net sees them concatenated
  on channels and predicts ``T_i = [R | t]`` (``transformation_from_parameters(axisangle[:, 0],
  translation[:, 0])``), the transform from camera ``i`` to camera ``i+1``;
* ground truth: camera-to-world poses ``G_i``; local poses ``L_i = (G_i⁻¹ G_{i+1})⁻¹``;
* a snippet starting at ``i`` holds the ``track_length − 1 = 4`` local poses ``i .. i+3`` (shorter
  at the end of a sequence, as the reference slices); its positions are the translations of the
  running products ``C_0 = I, C_{k+1} = C_k L_{i+k}`` (:func:`snippet_xyz`);
* ``ATE = ‖s·(p̂ + o) − p‖_F / n`` over the n positions of a snippet, with ``o = p_0 − p̂_0`` and the
  least-squares scale ``s = Σ p·(p̂ + o) / Σ ‖p̂ + o‖²`` (:func:`compute_ate`; note the reference
  divides the root of the summed squares by n, it is not an RMS); reported as mean ± std over
  snippets.

With ``--dgc`` (new), the depth net predicts frame ``i``'s relative depth, DGC gives its scale
``f_i = h_R / h_M`` and the pose translations become metric, ``t_i ← f_i · t_i``. The **metric ATE**
is then computed with ``s = 1`` (no scale alignment), which the reference could not report.
Frames where DGC is invalid (ground ratio under ``--dgc_min_ground_ratio``) take the median scale
of the valid frames; the JSON counts them.

Splits: ``odom_9`` / ``odom_10`` read ``<splits_dir>/odom/test_files_XX.txt``, the images under
``<data_path>/sequences/XX`` and the poses from ``<data_path>/poses/XX.txt`` (12 numbers a line,
the 3×4 camera-to-world matrix). ``synthetic`` reads the synthetic set's test split and its
truth poses (``pose`` of :func:`dnet_jax.data.synthetic.load_truth`, camera-to-world). Lines are
cut into runs of consecutive frames of one folder; snippets never cross runs.

Outputs in ``--out_dir`` (default ``<weights>/pose_<split>``): ``poses.npy`` (N, 4, 4) predicted
local poses (unscaled), and ``pose_metrics.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from dnet_jax.config import resolve_data_path
from dnet_jax.data.pipeline import pad_batch
from dnet_jax.data.splits import eval_split_file, resolve_splits_dir
from dnet_jax.evaluation.results import json_safe
from dnet_jax.cli import parser_from_dataclass

TRACK_LENGTH = 5
SPLITS = ("synthetic", "odom_9", "odom_10")


class PoseEvalError(ValueError):
    """Bad input to the pose evaluation; the message is one line naming the file, flag or value."""


# ----------------------------------------------------------------------------------------------
# Trajectory maths (numpy, float64)


def load_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI odometry ``poses/XX.txt`` (one 3×4 row-major matrix a line) -> (N, 4, 4) float64."""
    path = Path(path)
    if not path.is_file():
        raise PoseEvalError(
            f"ground-truth poses {path} do not exist (KITTI odometry data_odometry_poses)"
        )
    try:
        raw = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise PoseEvalError(f"ground-truth poses {path} are unreadable ({exc})") from None
    if raw.shape[1] != 12:
        raise PoseEvalError(
            f"ground-truth poses {path}: expected 12 numbers a line, got {raw.shape[1]}"
        )
    out = np.tile(np.eye(4), (raw.shape[0], 1, 1))
    out[:, :3, :] = raw.reshape(-1, 3, 4)
    return out


def local_poses(global_poses: np.ndarray) -> np.ndarray:
    """Camera-to-world ``G`` (N, 4, 4) -> ``L_i = (G_i⁻¹ G_{i+1})⁻¹ = G_{i+1}⁻¹ G_i``, (N−1, 4, 4)."""
    G = np.asarray(global_poses, np.float64)
    return np.linalg.inv(np.linalg.inv(G[:-1]) @ G[1:])


def snippet_xyz(local: np.ndarray) -> np.ndarray:
    """Positions of one snippet: translations of ``C_0 = I, C_{k+1} = C_k L_k``; (n, 4, 4) -> (n+1, 3)."""
    C = np.eye(4)
    xyz = [C[:3, 3].copy()]
    for L in np.asarray(local, np.float64):
        C = C @ L
        xyz.append(C[:3, 3].copy())
    return np.stack(xyz)


def alignment_scale(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Least-squares ``s = Σ p·(p̂ + o) / Σ ‖p̂ + o‖²`` after aligning the first points (``o = p_0 − p̂_0``)."""
    gt = np.asarray(gt_xyz, np.float64)
    pred = np.asarray(pred_xyz, np.float64) + (gt[0] - np.asarray(pred_xyz, np.float64)[0])
    den = float(np.sum(pred**2))
    return float(np.sum(gt * pred) / den) if den > 0 else 1.0


def compute_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray, align_scale: bool = True) -> float:
    """Snippet ATE ``‖s·(p̂ + o) − p‖_F / n`` (module docstring); ``align_scale=False`` uses s = 1.

    Args:
      gt_xyz, pred_xyz: (n, 3) positions.
    """
    gt = np.asarray(gt_xyz, np.float64)
    pred = np.asarray(pred_xyz, np.float64)
    if gt.shape != pred.shape or gt.ndim != 2 or gt.shape[1] != 3:
        raise ValueError(f"compute_ate needs two (n, 3) arrays, got {gt.shape} and {pred.shape}")
    pred = pred + (gt[0] - pred[0])
    s = alignment_scale(gt, pred) if align_scale else 1.0
    return float(np.sqrt(np.sum((s * pred - gt) ** 2)) / gt.shape[0])


def snippet_ates(
    pred_local: np.ndarray,
    gt_local: np.ndarray,
    track_length: int = TRACK_LENGTH,
    align_scale: bool = True,
) -> np.ndarray:
    """ATE of every snippet ``i = 0 .. n−1`` of one run of consecutive local poses (n, 4, 4)."""
    pred_local = np.asarray(pred_local, np.float64)
    gt_local = np.asarray(gt_local, np.float64)
    if pred_local.shape != gt_local.shape:
        raise ValueError(
            f"{len(pred_local)} predicted and {len(gt_local)} ground-truth local poses"
        )
    n = len(gt_local)
    return np.array(
        [
            compute_ate(
                snippet_xyz(gt_local[i : i + track_length - 1]),
                snippet_xyz(pred_local[i : i + track_length - 1]),
                align_scale,
            )
            for i in range(n)
        ]
    )


def scale_translations(poses: np.ndarray, scales) -> np.ndarray:
    """``[R | t] -> [R | f·t]`` per pose; poses (N, 4, 4), scales scalar or (N,)."""
    out = np.array(poses, np.float64, copy=True)
    out[:, :3, 3] *= np.broadcast_to(np.asarray(scales, np.float64), (len(out),))[:, None]
    return out


def _mean_std(x) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "n": int(x.size)}


def evaluate_trajectory(
    pred_local: np.ndarray,
    gt_local: np.ndarray,
    runs: Sequence[slice] | None = None,
    metric_scales=None,
    track_length: int = TRACK_LENGTH,
) -> dict[str, Any]:
    """Aligned ATE (and metric ATE with ``metric_scales``) over the snippets of every run.

    Args:
      pred_local, gt_local: (N, 4, 4) local poses, entry i for the frame pair (i, i+1).
      runs: slices of consecutive poses (snippets stay inside one); default: one run.
      metric_scales: optional (N,) factors making the predicted translations metric (DGC).
    Returns:
      ``{"ate_aligned": {mean, std, n}, "ate_metric": {…} | None, "alignment_scale_median"}``.
    """
    pred_local = np.asarray(pred_local, np.float64)
    gt_local = np.asarray(gt_local, np.float64)
    runs = list(runs) if runs is not None else [slice(0, len(gt_local))]
    metric = None if metric_scales is None else scale_translations(pred_local, metric_scales)
    aligned, unaligned, scales = [], [], []
    for r in runs:
        p, g = pred_local[r], gt_local[r]
        aligned.append(snippet_ates(p, g, track_length, True))
        scales += [
            alignment_scale(
                snippet_xyz(g[i : i + track_length - 1]), snippet_xyz(p[i : i + track_length - 1])
            )
            for i in range(len(g))
        ]
        if metric is not None:
            unaligned.append(snippet_ates(metric[r], g, track_length, False))
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    return {
        "ate_aligned": _mean_std(cat(aligned)),
        "ate_metric": _mean_std(cat(unaligned)) if metric is not None else None,
        "alignment_scale_median": float(np.median(scales)) if scales else float("nan"),
    }


def consecutive_runs(lines: Sequence[tuple[str, int]]) -> list[slice]:
    """Slices of ``lines`` ((folder, frame) pairs) where the folder stays and the frame steps by 1."""
    runs, start = [], 0
    for i in range(1, len(lines) + 1):
        if i == len(lines) or lines[i][0] != lines[i - 1][0] or lines[i][1] != lines[i - 1][1] + 1:
            runs.append(slice(start, i))
            start = i
    return runs


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class PoseEvalConfig:
    load_weights_folder: str = ""
    eval_split: str = "synthetic"
    data_path: str = ""
    splits_dir: str = ""
    png: bool = False
    height: int = 0
    width: int = 0
    batch_size: int = 8
    min_depth: float = 0.1
    max_depth: float = 100.0
    dgc: bool = False
    cam_height: float = 1.65
    dgc_intrinsics: str = "average"
    s_max_deg: float = 5.0
    dgc_min_ground_ratio: float = 0.0103
    track_length: int = TRACK_LENGTH
    out_dir: str = ""
    quiet: bool = False

    def replace(self, **kw) -> "PoseEvalConfig":
        return dataclasses.replace(self, **kw)


HELP = {
    "load_weights_folder": "checkpoint with a pose network (DNet/orbax, training checkpoint or .pth folder)",
    "eval_split": "odom_9 / odom_10 (KITTI odometry) or synthetic (the synthetic test drive)",
    "data_path": "dataset root (KITTI odometry, or the synthetic set; default: the synthetic set)",
    "splits_dir": "new: folder of split files (default: <data_path>/splits for synthetic, else ./splits)",
    "png": "if set, reads png images (odometry images are png anyway)",
    "height": "network input height (default: the weights', else 192)",
    "width": "network input width (default: the weights', else 640)",
    "batch_size": "frame pairs per forward pass",
    "min_depth": "minimum depth of the network's disparity range (for --dgc)",
    "max_depth": "maximum depth of the network's disparity range (for --dgc)",
    "dgc": "new: also report the metric ATE, translations scaled by DGC (no alignment)",
    "cam_height": "camera height h_R (metres) for --dgc",
    "dgc_intrinsics": "new: K for DGC: 'average' (Monodepth2's) or 'calib' (the sequence's calibration)",
    "s_max_deg": "new: DGC ground-normal tolerance S_max (degrees)",
    "dgc_min_ground_ratio": "new: frames under this ground ratio take the median DGC scale",
    "track_length": "new: snippet length in frames (Monodepth2: 5)",
    "out_dir": "new: folder for poses.npy and pose_metrics.json",
    "quiet": "new: print only the result lines",
}


def build_parser() -> argparse.ArgumentParser:
    choices = {"eval_split": SPLITS, "dgc_intrinsics": ("average", "calib")}
    return parser_from_dataclass(
        PoseEvalConfig, "python -m dnet_jax.evaluate_pose", __doc__.splitlines()[0], HELP, choices
    )


def parse_args(argv=None) -> PoseEvalConfig:
    return PoseEvalConfig(**vars(build_parser().parse_args(argv)))


def _check(cfg: PoseEvalConfig) -> None:
    if cfg.eval_split not in SPLITS:
        raise PoseEvalError(f"--eval_split {cfg.eval_split!r} is not one of {', '.join(SPLITS)}")
    if not cfg.load_weights_folder:
        raise PoseEvalError("give --load_weights_folder (a checkpoint with a pose network)")
    if cfg.batch_size <= 0:
        raise PoseEvalError(f"--batch_size {cfg.batch_size} must be positive")
    if cfg.track_length < 2:
        raise PoseEvalError(f"--track_length {cfg.track_length} must be at least 2")
    if not (math.isfinite(cfg.cam_height) and cfg.cam_height > 0):
        raise PoseEvalError(f"--cam_height {cfg.cam_height} must be a positive number of metres")
    if not 0 < cfg.min_depth < cfg.max_depth:
        raise PoseEvalError(
            f"--min_depth {cfg.min_depth} / --max_depth {cfg.max_depth}: need 0 < min < max"
        )


# ----------------------------------------------------------------------------------------------
# Data


def _read_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise PoseEvalError(
            f"split file {path} does not exist (check --splits_dir / --eval_split; KITTI "
            f"splits: python -m dnet_jax.data.splits --download {path.parent.parent})"
        )
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def _make_dataset(cfg: PoseEvalConfig, root: Path, lines: list[str], height: int, width: int):
    import warnings

    from dnet_jax.data import kitti

    odom = cfg.eval_split != "synthetic"
    png = cfg.png or odom
    if not odom:
        from dnet_jax.data import synthetic

        png = png or bool((synthetic.read_marker(root) or {}).get("png", False))
    cls = kitti.KITTIOdomDataset if odom else kitti.KITTIRAWDataset
    try:
        with warnings.catch_warnings():  # the last frame of a run has no +1 neighbour: dropped
            warnings.simplefilter("ignore")
            return cls(
                str(root),
                lines,
                height,
                width,
                frame_ids=(0, 1),
                num_scales=1,
                is_train=False,
                img_ext=".png" if png else ".jpg",
                load_depth=False,
                use_calib_intrinsics=cfg.dgc_intrinsics == "calib",
            )
    except (FileNotFoundError, ValueError) as exc:
        raise PoseEvalError(str(exc).splitlines()[0]) from None


def ground_truth_local_poses(
    cfg: PoseEvalConfig, root: Path, pairs: list[tuple[str, int]]
) -> np.ndarray:
    """``L`` for each kept (folder, frame) line: from ``poses/XX.txt`` or the synthetic truth."""
    out = []
    if cfg.eval_split == "synthetic":
        from dnet_jax.data import synthetic

        cache: dict = {}

        def G(folder, frame):
            if (folder, frame) not in cache:
                try:
                    cache[(folder, frame)] = synthetic.load_truth(root, folder, frame)[
                        "pose"
                    ].astype(np.float64)
                except FileNotFoundError as exc:
                    raise PoseEvalError(str(exc)) from None
            return cache[(folder, frame)]

        for folder, frame in pairs:
            out.append(local_poses(np.stack([G(folder, frame), G(folder, frame + 1)]))[0])
        return np.stack(out)
    seqs: dict = {}
    for folder, frame in pairs:
        if folder not in seqs:
            seqs[folder] = load_kitti_poses(root / "poses" / f"{int(folder):02d}.txt")
        G = seqs[folder]
        if frame + 1 >= len(G):
            raise PoseEvalError(
                f"{root / 'poses' / f'{int(folder):02d}.txt'} has {len(G)} poses; "
                f"the split needs frame {frame + 1}"
            )
        out.append(local_poses(G[frame : frame + 2])[0])
    return np.stack(out)


# ----------------------------------------------------------------------------------------------
# Networks


def predict_local_poses(
    weights: dict,
    dataset,
    *,
    batch_size: int,
    dgc_cfg: dict | None = None,
    min_depth: float = 0.1,
    max_depth: float = 100.0,
):
    """Pose-net ``T_i`` for every sample (frames (i, i+1)), and with ``dgc_cfg`` the DGC of frame i.

    ``dgc_cfg``: ``{"cam_height", "s_max_deg", "min_ground_ratio"}``. Returns
    ``(poses (N, 4, 4), dgc)`` where ``dgc`` is None or ``{"scale", "ground_ratio", "valid"}`` (N,).
    """
    import jax
    import jax.numpy as jnp

    from dnet_jax import dgc
    from dnet_jax.geometry import disp_to_depth, transformation_from_parameters
    from dnet_jax.models import DepthNet, PoseNet

    meta = weights["meta"]
    pm = meta.get("pose")
    if weights.get("pose") is None or pm is None:
        raise PoseEvalError(f"{meta.get('source', 'the weights')} hold no pose network")
    if pm["num_input_frames"] != 2:
        raise PoseEvalError(
            f"the pose network sees {pm['num_input_frames']} frames; this evaluation "
            "(as Monodepth2's) needs --pose_model_input pairs"
        )
    pose_net = PoseNet(
        pm["pose_model_type"],
        pm.get("num_layers") or meta["num_layers"],
        2,
        pm["num_frames_to_predict_for"],
    )
    depth_net = DepthNet(meta["num_layers"], meta["dcp"])
    shared = pm["pose_model_type"] == "shared"
    need_depth = dgc_cfg is not None or shared
    variables = jax.tree_util.tree_map(
        jnp.asarray, {"depth": weights["depth"], "pose": weights["pose"]}
    )

    def depth_and_features(v, x):
        disps, feats = depth_net.apply(v, x, train=False)
        return disp_to_depth(disps[0], min_depth, max_depth)[1][..., 0], feats[-1]

    @jax.jit
    def forward(v, x0, x1):
        if shared:
            d0, f0 = depth_and_features(v["depth"], x0)
            _, f1 = depth_and_features(v["depth"], x1)
            inputs = [f0, f1]
        else:
            d0 = depth_and_features(v["depth"], x0)[0] if need_depth else None
            inputs = jnp.concatenate([x0, x1], axis=-1)
        aa, t = pose_net.apply(v["pose"], inputs, train=False)
        return transformation_from_parameters(aa[:, 0], t[:, 0]), d0

    n = len(dataset)
    poses, scale, ratio, valid = [], [], [], []
    for start in range(0, n, batch_size):
        idx = list(range(start, min(start + batch_size, n)))
        samples = [dataset[i] for i in idx]
        x = np.stack([s["color_0"] for s in samples]).astype(np.float32)  # (b, 2, H, W, 3)
        K = np.stack([s["K_0"] for s in samples]).astype(np.float32)
        m = len(idx)
        if n > batch_size:  # one compiled batch size
            x, K = pad_batch(batch_size, x, K)
        T, depth = forward(variables, jnp.asarray(x[:, 0]), jnp.asarray(x[:, 1]))
        poses.append(np.asarray(T, np.float64)[:m])
        if dgc_cfg is not None:
            res = dgc.dgc_scale(
                depth,
                K,
                dgc_cfg["cam_height"],
                s_max_deg=dgc_cfg["s_max_deg"],
                min_ground_ratio=dgc_cfg["min_ground_ratio"],
            )
            scale.append(np.asarray(res.scale)[:m])
            ratio.append(np.asarray(res.ground_ratio)[:m])
            valid.append(np.asarray(res.valid)[:m])
    poses = np.concatenate(poses)
    if dgc_cfg is None:
        return poses, None
    return poses, {
        "scale": np.concatenate(scale).astype(np.float64),
        "ground_ratio": np.concatenate(ratio).astype(np.float64),
        "valid": np.concatenate(valid).astype(bool),
    }


# ----------------------------------------------------------------------------------------------
# The command


def evaluate_pose(cfg: PoseEvalConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the command for ``cfg``; returns the result dict (also written to ``pose_metrics.json``)."""
    from dnet_jax.data import kitti

    log = log or ((lambda s: None) if cfg.quiet else print)
    _check(cfg)
    root = resolve_data_path(cfg.data_path)
    if cfg.eval_split == "synthetic" and not cfg.data_path:
        from dnet_jax.data import synthetic

        synthetic.prepare(root, default=True, log=log)
    splits = resolve_splits_dir(cfg.splits_dir, cfg.eval_split == "synthetic", root)
    lines = _read_lines(eval_split_file(splits, cfg.eval_split))

    from dnet_jax.training.checkpoint import load_weights_checked

    try:
        weights = load_weights_checked(cfg.load_weights_folder)
    except (FileNotFoundError, ValueError) as exc:
        raise PoseEvalError(str(exc).splitlines()[0]) from None
    meta = weights["meta"]
    height = cfg.height or meta.get("height") or 192
    width = cfg.width or meta.get("width") or 640
    if height % 32 or width % 32:
        raise PoseEvalError(f"--height {height} / --width {width} must be multiples of 32")
    dataset = _make_dataset(cfg, root, lines, height, width)
    if len(dataset) == 0:
        raise PoseEvalError(
            f"no split line of {cfg.eval_split} has its frame and the next one on disk"
        )
    pairs = [kitti.parse_split_line(ln)[:2] for ln in dataset.filenames]
    gt_local = ground_truth_local_poses(cfg, root, pairs)

    log(
        f"-> Predicting {len(dataset)} frame pairs at {width}x{height}"
        + (" with DGC" if cfg.dgc else "")
    )
    dgc_cfg = (
        {
            "cam_height": cfg.cam_height,
            "s_max_deg": cfg.s_max_deg,
            "min_ground_ratio": cfg.dgc_min_ground_ratio,
        }
        if cfg.dgc
        else None
    )
    pred_local, dgc_out = predict_local_poses(
        weights,
        dataset,
        batch_size=cfg.batch_size,
        dgc_cfg=dgc_cfg,
        min_depth=cfg.min_depth,
        max_depth=cfg.max_depth,
    )
    runs = consecutive_runs(pairs)
    scales = None
    dgc_summary = None
    if dgc_out is not None:
        ok = dgc_out["valid"]
        fallback = float(np.median(dgc_out["scale"][ok])) if ok.any() else 1.0
        scales = np.where(ok, dgc_out["scale"], fallback)
        dgc_summary = {
            "num_valid": int(ok.sum()),
            "num_invalid": int((~ok).sum()),
            "fallback_scale": fallback,
            "scale_median": float(np.median(scales)),
            "ground_ratio_median": float(np.median(dgc_out["ground_ratio"])),
        }
    result = evaluate_trajectory(pred_local, gt_local, runs, scales, cfg.track_length)
    result.update(
        num_pairs=len(pairs),
        num_runs=len(runs),
        dgc=dgc_summary,
        eval_split=cfg.eval_split,
        settings=dict(dataclasses.asdict(cfg), data_path=str(root), height=height, width=width),
    )

    out_dir = (
        Path(cfg.out_dir).expanduser()
        if cfg.out_dir
        else Path(cfg.load_weights_folder).expanduser() / f"pose_{cfg.eval_split}"
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    np.save(out_dir / "poses.npy", pred_local.astype(np.float32))
    (out_dir / "pose_metrics.json").write_text(json.dumps(json_safe(result), indent=1))
    a = result["ate_aligned"]
    print("\n   Trajectory error: {:0.3f}, std: {:0.3f}\n".format(a["mean"], a["std"]))
    if result["ate_metric"] is not None:
        m = result["ate_metric"]
        print(
            "   Metric trajectory error (DGC scale, no alignment): {:0.3f}, std: {:0.3f}\n".format(
                m["mean"], m["std"]
            )
        )
    log(f"-> Wrote {out_dir / 'pose_metrics.json'} and {out_dir / 'poses.npy'}")
    return dict(result, out_dir=str(out_dir))


def main(argv=None) -> int:
    cfg = parse_args(argv)
    try:
        evaluate_pose(cfg)
    except (ValueError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"python -m dnet_jax.evaluate_pose: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
