"""README command 1's quickstart (``python -m dnet_jax.train --preset quickstart``) at a reduced
size: it trains, prints abs_rel next to the constant baseline, and writes the images and the
report it promises. The constant's abs_rel is recomputed here from the ground truth alone."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from _train_helpers import env_with_cache, run_module
from dnet_jax.config import PRESETS, Config, ConfigError
from dnet_jax.data import synthetic_kitti

pytestmark = pytest.mark.slow  # trains the quickstart in a child process

NATIVE = (96, 320)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    synthetic_kitti.generate(root, drives=3, frames=4, height=NATIVE[0], width=NATIVE[1], seed=5)
    logs = tmp_path_factory.mktemp("runs")
    args = ["-m", "dnet_jax.train", "--preset", "quickstart", "--data_path", str(root)]
    args += ["--log_dir", str(logs), "--steps", "2", "--batch_size", "2", "--num_workers", "1"]
    proc = run_module(args, env_with_cache(tmp_path_factory.mktemp("xla")))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"root": root, "run": logs / "quickstart", "out": proc.stdout}


def test_preset_values_and_overrides():
    cfg = Config.from_args(["--preset", "quickstart"])
    # what the README promises for command 1, written out here rather than read from PRESETS
    assert (cfg.height, cfg.width, cfg.batch_size, cfg.steps) == (64, 192, 4, 600)
    assert cfg.log_path == Path("runs") / "quickstart"
    assert set(PRESETS["quickstart"]) <= {f.name for f in dataclasses.fields(Config)}
    assert cfg.dataset == "synthetic" and cfg.frame_ids == (0, -1, 1) and not cfg.use_stereo
    assert Config.from_args(["--preset", "quickstart", "--steps", "7"]).steps == 7
    assert Config.from_args([]).steps == Config().steps  # no preset, no change
    with pytest.raises(ConfigError, match="--preset quickstart"):
        Config.from_args(["--preset", "quickstart", "--dataset", "kitti"])


def test_prints_scores_beside_the_constant_and_where_things_are(run):
    out = run["out"]
    assert "median-scaled" in out and "a constant depth" in out and "DGC-scaled" in out
    assert f"tensorboard --logdir {run['run']}" in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["quickstart"]["depth_png"] == str(run["run"] / "quickstart" / "depth.png")


def test_writes_both_images(run):
    depth = cv2.imread(str(run["run"] / "quickstart" / "depth.png"))
    assert depth is not None and depth.shape == (2 * NATIVE[0], NATIVE[1], 3)
    first = (run["root"] / "splits" / "synthetic" / "test_files.txt").read_text().split("\n")[0]
    folder, index, _ = first.split()
    frame = cv2.imread(str(run["root"] / folder / "image_02" / "data" / f"{int(index):010d}.jpg"))
    assert np.abs(depth[: NATIVE[0]].astype(int) - frame.astype(int)).mean() < 1.0  # input on top
    assert depth[NATIVE[0] :].std() > 0  # a colour-mapped disparity below, not a blank
    metric = cv2.imread(str(run["run"] / "quickstart" / "depth_metric.png"))
    assert metric is not None and metric.shape[0] > 50 and metric.shape[1] > 200
    assert (run["run"] / "train").is_dir()  # the TensorBoard logs the summary points to


def test_report_figures(run):
    rep = json.loads((run["run"] / "quickstart" / "report.json").read_text())
    gt = np.load(run["root"] / "splits" / "synthetic" / "gt_depths.npz")["data"]
    assert rep["frames"] == len(gt) == 4
    errs = []
    for g in gt:  # a constant, scaled by the median: every valid pixel predicted as median(g)
        h, w = g.shape  # valid: 1e-3 < D* < 80 inside Garg's crop (Eigen's protocol)
        crop = np.zeros_like(g, bool)
        crop[
            int(0.40810811 * h) : int(0.99189189 * h), int(0.03594771 * w) : int(0.96405229 * w)
        ] = 1
        g = g[crop & (g > 1e-3) & (g < 80)]
        errs.append(np.mean(np.abs(g - np.clip(np.median(g), 1e-3, 80)) / g))
    assert rep["abs_rel_constant"] == pytest.approx(np.mean(errs), rel=1e-5)
    for k in ("abs_rel_median_scaled", "abs_rel_dgc_scaled", "raw_gt_over_pred"):
        assert np.isfinite(rep[k]) and rep[k] > 0, k
