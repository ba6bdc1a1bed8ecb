"""``dnet_jax.evaluate`` and :mod:`dnet_jax.evaluation.depth`: the protocol on closed-form scenes,
the CLI's outputs and errors, and the synthetic test split (perfect prediction under gt and DGC scaling, object masks)."""

import csv
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from dnet_jax import evaluate
from dnet_jax import metrics as M
from dnet_jax.camera import intrinsics
from dnet_jax.evaluation.config import EvalError
from dnet_jax.evaluation.depth import evaluate_predictions
from dnet_jax.evaluation.disparity import batch_post_process_disparity
from dnet_jax.evaluation.results import CSV_FIELDS

H, W = 64, 192
CAM_HEIGHT = 1.65


def _road_scene(height=H, width=W, cam_height=CAM_HEIGHT, wall=30.0):
    """Exact depth of a flat road ``Y = h`` under Monodepth2's average K, closed by a wall at 30 m:
    ``Z(v) = f_y h / (v − c_y)`` below the horizon."""
    fy, cy = 1.92 * height, 0.5 * height
    v = np.arange(height, dtype=np.float64)[:, None] + np.zeros((1, width))
    with np.errstate(divide="ignore"):
        road = np.where(v > cy, fy * cam_height / (v - cy), np.inf)
    return np.minimum(road, wall)


# ----------------------------------------------------------------------------------------------
# The protocol on arrays


def test_gt_scaling_recovers_any_scale_and_matches_manual_protocol():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 90.0, (3, 40, 120))
    rel = gt * rng.lognormal(0, 0.2, gt.shape) / np.array([3.0, 10.0, 0.5])[:, None, None]
    gt[:, 20:23] = 0.0  # no measurement (inside the crop)
    res = evaluate_predictions(1.0 / rel, gt, use_crop=True, scaling="gt")
    # manual protocol, written out here: mask, median ratio, clip, metrics, mean over frames
    expected, ratios = [], []
    for g, p in zip(gt, rel):
        t, b, lft, r = (
            int(0.40810811 * 40),
            int(0.99189189 * 40),
            int(0.03594771 * 120),
            int(0.96405229 * 120),
        )
        m = np.zeros_like(g, bool)
        m[t:b, lft:r] = True
        m &= (g > 1e-3) & (g < 80)
        s = np.median(g[m]) / np.median(p[m])
        ratios.append(s)
        q = np.clip(p[m] * s, 1e-3, 80)
        d = g[m] - q
        ratio = np.maximum(g[m] / q, q / g[m])
        expected.append(
            [
                np.mean(np.abs(d) / g[m]),
                np.mean(d**2 / g[m]),
                np.sqrt(np.mean(d**2)),
                np.sqrt(np.mean((np.log(g[m]) - np.log(q)) ** 2)),
                np.mean(ratio < 1.25),
                np.mean(ratio < 1.25**2),
                np.mean(ratio < 1.25**3),
            ]
        )
    np.testing.assert_allclose(res["mean_errors"], np.mean(expected, 0), rtol=1e-5)
    np.testing.assert_allclose([r["gt_scale"] for r in res["per_frame"]], ratios, rtol=1e-5)
    med = np.median(ratios)
    assert res["scale_ratios"]["median"] == pytest.approx(med, rel=1e-5)
    assert res["scale_ratios"]["std"] == pytest.approx(np.std(np.array(ratios) / med), rel=1e-4)


def test_disable_scaling_with_factor_and_no_crop():
    gt = np.full((1, 30, 40), 10.0)
    gt[0, 0, 0] = 0.0
    res = evaluate_predictions(
        np.full((1, 15, 20), 1.0),
        gt,
        use_crop=False,
        scaling="disable",
        pred_depth_scale_factor=5.0,
    )
    assert res["per_frame"][0]["num_pixels"] == 30 * 40 - 1  # D* > 0 only, no crop
    assert res["metrics"]["abs_rel"] == pytest.approx(0.5)  # |10 − 5| / 10
    assert res["metrics"]["a1"] == 0.0


def test_prediction_is_clipped_after_scaling():
    gt = np.full((1, 20, 20), 50.0)
    # relative depth 1 with gt scale 50 -> 50; then one far pixel: 1e4 * 50 clipped to 80
    disp = np.ones((1, 20, 20))
    disp[0, 15, 10] = 1e-4
    res = evaluate_predictions(disp, gt, use_crop=False, scaling="gt")
    n = 400
    assert res["metrics"]["abs_rel"] == pytest.approx((80 - 50) / 50 / n, rel=1e-6)


def test_dgc_scaling_on_a_road_plane_recovers_metric_scale():
    depth = _road_scene()
    gt = np.stack([depth, depth * 1.0, np.full((H, W), 20.0)])  # last frame: a wall, no ground
    rel_scale = np.array([7.0, 0.3, 2.0])
    disp = 1.0 / (gt / rel_scale[:, None, None])
    res = evaluate_predictions(disp, gt, scaling="dgc", cam_height=CAM_HEIGHT)
    f = res["per_frame"]
    np.testing.assert_allclose([f[0]["dgc_scale"], f[1]["dgc_scale"]], rel_scale[:2], rtol=1e-4)
    assert f[0]["ground_ratio"] > 0.3 and f[2]["ground_ratio"] == 0.0
    assert [r["dgc_valid"] for r in f] == [True, True, False]
    # the invalid frame falls back to the median of the valid DGC scales
    assert f[2]["scale"] == pytest.approx(np.median(rel_scale[:2]), rel=1e-4)
    assert f[0]["abs_rel"] < 1e-4 and f[1]["abs_rel"] < 1e-4
    assert res["dgc"]["num_valid"] == 2 and res["dgc"]["num_invalid"] == 1


def test_dgc_with_wrong_camera_height_is_off_by_its_ratio():
    depth = _road_scene()
    res = evaluate_predictions(
        1.0 / depth[None], depth[None], scaling="dgc", cam_height=2 * CAM_HEIGHT
    )
    assert res["per_frame"][0]["dgc_scale"] == pytest.approx(2.0, rel=1e-4)


def test_drive_scope_gives_each_drive_the_median_of_its_frames_scales():
    """Drive a: road frames at relative scales 2, 3 and 10 (an outlier frame); drive b: one road
    frame at 0.5 and a wall (no ground, DGC invalid). With ``scale_scope="drive"`` every frame of
    a takes median(2, 3, 10) = 3 and both frames of b take 0.5 (its own valid frame, not the
    median over all frames), under DGC and under gt scaling alike."""
    road = _road_scene()
    gt = np.stack([road, road, road, road, np.full((H, W), 20.0)])
    rel = np.array([2.0, 3.0, 10.0, 0.5, 0.5])
    disp = rel[:, None, None] / gt
    names = ["a 0 l", "a 1 l", "a 2 l", "b 0 l", "b 1 l"]
    dgc = evaluate_predictions(disp, gt, scaling="dgc", frame_names=names, scale_scope="drive")
    np.testing.assert_allclose(
        [r["scale"] for r in dgc["per_frame"]], [3, 3, 3, 0.5, 0.5], rtol=1e-4
    )
    np.testing.assert_allclose([r["dgc_scale"] for r in dgc["per_frame"][:4]], rel[:4], rtol=1e-4)
    assert dgc["scale_scope"] == "drive"
    # the frames scaled by their drive's median are off by rel_i / 3: abs_rel |1 - 3/rel_i|
    assert dgc["per_frame"][0]["abs_rel"] == pytest.approx(0.5, rel=1e-3)
    assert dgc["per_frame"][1]["abs_rel"] < 1e-4 and dgc["per_frame"][3]["abs_rel"] < 1e-4
    gts = evaluate_predictions(disp, gt, scaling="gt", frame_names=names, scale_scope="drive")
    np.testing.assert_allclose(
        [r["scale"] for r in gts["per_frame"]], [3, 3, 3, 0.5, 0.5], rtol=1e-4
    )
    frame = evaluate_predictions(disp, gt, scaling="dgc", frame_names=names)
    np.testing.assert_allclose([r["scale"] for r in frame["per_frame"][:4]], rel[:4], rtol=1e-4)
    with pytest.raises(EvalError, match="names"):
        evaluate_predictions(disp, gt, scaling="dgc", scale_scope="drive")
    with pytest.raises(EvalError, match="scale_scope"):
        evaluate_predictions(disp, gt, scaling="dgc", frame_names=names, scale_scope="sequence")


def test_object_masks_restrict_pixels():
    rng = np.random.default_rng(1)
    gt = rng.uniform(2, 60, (2, 32, 48))
    masks = np.zeros(gt.shape, bool)
    masks[:, 20:28, 10:30] = True
    pred = gt * rng.lognormal(0, 0.1, gt.shape)
    corrupt = np.where(masks, pred, pred * rng.uniform(0.1, 10, gt.shape))
    a = evaluate_predictions(1 / pred, gt, use_crop=False, scaling="disable", object_masks=masks)
    b = evaluate_predictions(1 / corrupt, gt, use_crop=False, scaling="disable", object_masks=masks)
    np.testing.assert_allclose(a["mean_errors"], b["mean_errors"], rtol=1e-6)
    full = evaluate_predictions(1 / corrupt, gt, use_crop=False, scaling="disable")
    assert full["metrics"]["abs_rel"] > 2 * b["metrics"]["abs_rel"]  # the corruption is visible
    assert a["per_frame"][0]["num_pixels"] == 8 * 20


def test_post_process_weights():
    left = np.ones((1, 4, 101))
    right = np.zeros((1, 4, 101))
    out = batch_post_process_disparity(left, right)
    # leftmost 5 %: the flipped prediction; rightmost 5 %: the plain one; middle: their mean
    assert out[0, 0, 0] == 0.0 and out[0, 0, -1] == 1.0
    np.testing.assert_allclose(out[0, :, 10:91], 0.5)
    same = np.full((2, 4, 30), 3.0)
    np.testing.assert_allclose(batch_post_process_disparity(same, same), 3.0)


def test_average_intrinsics_scaled_to_gt_resolution():
    K = intrinsics(375, 1242, dtype=np.float64)
    np.testing.assert_allclose(
        K, [[0.58 * 1242, 0, 0.5 * 1242], [0, 1.92 * 375, 0.5 * 375], [0, 0, 1]]
    )


def test_evaluate_predictions_rejects_bad_shapes():
    with pytest.raises(EvalError, match="entries"):
        evaluate_predictions(np.ones((2, 8, 8)), [np.ones((8, 8))])
    with pytest.raises(EvalError, match="object mask"):
        evaluate_predictions(np.ones((1, 8, 8)), [np.ones((8, 8))], object_masks=[np.ones((4, 4))])
    with pytest.raises(EvalError, match="scaling"):
        evaluate_predictions(np.ones((1, 8, 8)), [np.ones((8, 8))], scaling="median")


# ----------------------------------------------------------------------------------------------
# The command on a hand-made split (no network: --ext_disp_to_eval)


@pytest.fixture()
def eigen_split(tmp_path):
    """A 3-frame 'eigen' split at 375x1242 with road-scene ground truth."""
    rng = np.random.default_rng(2)
    splits = tmp_path / "splits"
    (splits / "eigen").mkdir(parents=True)
    (splits / "eigen" / "test_files.txt").write_text(
        "".join(f"2011_09_26/2011_09_26_drive_0002_sync {i:010d} l\n" for i in range(3))
    )
    gt = [_road_scene(375, 1242) * (rng.uniform(size=(375, 1242)) < 0.3) for _ in range(3)]
    np.savez(splits / "eigen" / "gt_depths.npz", data=np.array(gt, dtype=object))
    disps = np.stack(
        [cv2.resize(1.0 / (_road_scene(375, 1242) / 4.0), (640, 192)) for _ in range(3)]
    )
    np.save(tmp_path / "disps.npy", disps.astype(np.float32))
    return tmp_path


def _cli(argv):
    return evaluate.main(argv)


def _split_flags(split: str, root, disps: str = "", splits_dir=None) -> list[str]:
    """``--eval_split`` ``split`` of dataset ``root`` (splits in ``<root>/splits``), scoring the
    disparities ``<root>/<disps>`` when given."""
    flags = ["--eval_split", split, "--data_path", str(root)]
    flags += ["--splits_dir", str(splits_dir or root / "splits")]
    return flags + (["--ext_disp_to_eval", str(root / disps)] if disps else [])


def test_cli_ext_disp_writes_json_csv_and_prints_reference_table(eigen_split, capsys):
    out = eigen_split / "out"
    rc = _cli(
        ["--eval_mono", *_split_flags("eigen", eigen_split, "disps.npy")]
        + ["--out_dir", str(out), "--scaling", "gt"]
    )
    assert rc == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    header = next(i for i, ln in enumerate(lines) if "abs_rel |" in ln)
    assert [h.strip() for h in lines[header].split("|")][:7] == list(M.METRIC_NAMES)
    printed = [float(v) for v in lines[header + 1].rstrip("\\").split("&")[1:]]
    assert "Scaling ratios | med:" in text
    summary = json.loads((out / "metrics.json").read_text())
    np.testing.assert_allclose(printed, [summary["metrics"][k] for k in M.METRIC_NAMES], atol=5e-4)
    # the resized relative depth is 1/4 of the truth: the median ratio is ~4
    assert summary["scale_ratios"]["median"] == pytest.approx(4.0, rel=0.02)
    assert summary["settings"]["eval_split"] == "eigen"
    rows = list(csv.DictReader(open(out / "per_frame.csv")))
    assert [r["frame"] for r in rows] == ["0", "1", "2"]
    assert set(CSV_FIELDS) <= set(rows[0])
    assert float(rows[0]["gt_scale"]) == pytest.approx(4.0, rel=0.02)
    assert rows[0]["dgc_valid"] in ("True", "False") and rows[0]["ground_ratio"] != ""
    # per-frame metrics average to the table
    np.testing.assert_allclose(
        np.mean([float(r["abs_rel"]) for r in rows]), summary["metrics"]["abs_rel"]
    )


def test_cli_dgc_scaling_and_calib_intrinsics(eigen_split, capsys):
    from dnet_jax.data import calibration

    date = eigen_split / "2011_09_26"
    date.mkdir()
    # the drive's real K differs from the average one: f_y 2x the average at the gt size
    P = np.array([[0.58 * 1242, 0, 0.5 * 1242, 0], [0, 2 * 1.92 * 375, 0.5 * 375, 0], [0, 0, 1, 0]])
    calibration.write_calib_file(
        date / "calib_cam_to_cam.txt", {"P_rect_02": P, "S_rect_02": [1242, 375]}
    )
    common = _split_flags("eigen", eigen_split, "disps.npy") + ["--scaling", "dgc", "--quiet"]
    assert _cli(common + ["--out_dir", str(eigen_split / "avg")]) == 0
    assert _cli(common + ["--out_dir", str(eigen_split / "cal"), "--dgc_intrinsics", "calib"]) == 0
    avg = json.loads((eigen_split / "avg" / "metrics.json").read_text())
    cal = json.loads((eigen_split / "cal" / "metrics.json").read_text())
    # the scene was rendered with the average K: DGC with it recovers the 4x; with a K whose f_y is
    # doubled the back-projected road tilts and the scale changes
    assert avg["scale_ratios"]["median"] == pytest.approx(4.0, rel=0.03)
    assert abs(cal["scale_ratios"]["median"] - 4.0) > 0.1
    assert avg["metrics"]["abs_rel"] < 0.03


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--ext_disp_to_eval", "{d}/missing.npy"], "missing.npy"),
        (["--ext_disp_to_eval", "{d}/bad.npy"], "(N, H, W)"),
        (["--ext_disp_to_eval", "{d}/disps.npy", "--splits_dir", "{d}/nowhere"], "split file"),
        (["--ext_disp_to_eval", "{d}/short.npy"], "predicted frames"),
        (["--ext_disp_to_eval", "{d}/disps.npy", "--eval_mono", "--eval_stereo"], "exclusive"),
    ],
)
def test_cli_bad_input_one_line_exit_2(eigen_split, capsys, argv, needle):
    np.save(eigen_split / "bad.npy", np.ones(5))
    np.save(eigen_split / "short.npy", np.ones((2, 8, 8), np.float32))
    rc = _cli(_split_flags("eigen", eigen_split) + [a.format(d=eigen_split) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and needle in err, err


def test_cli_missing_gt_file_subprocess_no_traceback(eigen_split):
    (eigen_split / "splits" / "eigen" / "gt_depths.npz").unlink()
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.evaluate",
            *_split_flags("eigen", eigen_split, "disps.npy"),
            "--no_dgc_report",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and "gt_depths.npz" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_cli_benchmark_pngs_and_save_disps(tmp_path):
    splits = tmp_path / "splits"
    (splits / "benchmark").mkdir(parents=True)
    (splits / "benchmark" / "test_files.txt").write_text("image 0\nimage 1\n")
    disps = np.full((2, 96, 320), 0.5, np.float32)
    disps[1] = 0.01  # 5.4 / 0.01 = 540 m, clipped to 80
    np.save(tmp_path / "d.npy", disps)
    rc = _cli(
        ["--eval_stereo", *_split_flags("benchmark", tmp_path, "d.npy", splits)]
        + ["--out_dir", str(tmp_path / "o"), "--save_pred_disps", "--quiet"]
    )
    assert rc == 0
    png0 = cv2.imread(
        str(tmp_path / "o" / "benchmark_predictions" / "0000000000.png"), cv2.IMREAD_UNCHANGED
    )
    png1 = cv2.imread(
        str(tmp_path / "o" / "benchmark_predictions" / "0000000001.png"), cv2.IMREAD_UNCHANGED
    )
    assert png0.dtype == np.uint16 and png0.shape == (352, 1216)
    assert np.all(png0 == int(5.4 / 0.5 * 256)) and np.all(png1 == 80 * 256)
    np.testing.assert_array_equal(np.load(tmp_path / "o" / "disps_benchmark_split.npy"), disps)


def test_eval_eigen_to_benchmark_reindexes(eigen_split, capsys):
    splits = eigen_split / "splits"
    (splits / "eigen_benchmark").mkdir()
    (splits / "benchmark").mkdir()
    (splits / "eigen_benchmark" / "test_files.txt").write_text("a 1 l\nb 2 l\n")
    np.save(splits / "benchmark" / "eigen_to_benchmark_ids.npy", np.array([2, 0]))
    gt = np.array([np.full((20, 30), 10.0), np.full((20, 30), 20.0)], dtype=object)
    np.savez(splits / "eigen_benchmark" / "gt_depths.npz", data=gt)
    disps = np.stack(
        [np.full((10, 15), 1 / 20.0), np.full((10, 15), 1 / 99.0), np.full((10, 15), 1 / 10.0)]
    )
    np.save(eigen_split / "e.npy", disps.astype(np.float32))
    rc = _cli(
        ["--eval_eigen_to_benchmark", *_split_flags("eigen", eigen_split, "e.npy", splits)]
        + ["--scaling", "disable", "--out_dir", str(eigen_split / "o"), "--quiet"]
    )
    assert rc == 0
    summary = json.loads((eigen_split / "o" / "metrics.json").read_text())
    assert summary["metrics"]["abs_rel"] == pytest.approx(
        0.0, abs=1e-6
    )  # frames 2, 0 match gt 10, 20


# ----------------------------------------------------------------------------------------------
# The synthetic test split (tiny: 2 drives x 4 frames at 64x192, generated once per module)


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    from dnet_jax.data import synthetic_kitti

    root = tmp_path_factory.mktemp("synthetic")
    synthetic_kitti.ensure_dataset(root, drives=2, frames=4, height=64, width=192, workers=1)
    lines = (root / "splits" / "synthetic" / "test_files.txt").read_text().split()
    lines = [" ".join(lines[i : i + 3]) for i in range(0, len(lines), 3)]
    truth = [synthetic_kitti.load_truth(root, ln.split()[0], int(ln.split()[1])) for ln in lines]
    return {"root": root, "lines": lines, "truth": truth}


def _perfect_disps(truth, rel):
    """Disparity of the exact depth divided by a per-frame relative scale; sky (depth 0) far
    away."""
    out = []
    for t, c in zip(truth, rel):
        d = t["depth"].astype(np.float64)
        out.append(np.where(d > 0, c / np.where(d > 0, d, 1.0), c / 100.0))
    return np.stack(out).astype(np.float32)


def _syn_cli(syn, tmp_path, disps, out, *extra) -> int:
    """The command on the synthetic split (the default) scoring ``disps`` saved in ``tmp_path``."""
    np.save(tmp_path / "d.npy", disps)
    return _cli(
        ["--data_path", str(syn["root"]), "--ext_disp_to_eval", str(tmp_path / "d.npy")]
        + ["--out_dir", str(out), *extra]
    )


def _run_syn(syn, tmp_path, disps, *extra):
    out = tmp_path / "out"
    assert _syn_cli(syn, tmp_path, disps, out, "--quiet", *extra) == 0
    return json.loads((out / "metrics.json").read_text()), list(
        csv.DictReader(open(out / "per_frame.csv"))
    )


def test_synthetic_perfect_prediction_gt_scaling(syn, tmp_path):
    rel = np.linspace(0.2, 5.0, len(syn["lines"]))
    summary, rows = _run_syn(syn, tmp_path, _perfect_disps(syn["truth"], rel), "--scaling", "gt")
    assert summary["metrics"]["abs_rel"] < 1e-3
    assert summary["metrics"]["a1"] == 1.0
    np.testing.assert_allclose([float(r["gt_scale"]) for r in rows], rel, rtol=1e-4)
    assert summary["num_evaluated"] == len(syn["lines"])
    # the split is scored with the Eigen crop: fewer pixels than all non-sky truth
    total = [int((t["depth"] > 0).sum()) for t in syn["truth"]]
    assert all(0 < int(r["num_pixels"]) < n for r, n in zip(rows, total))


def test_synthetic_perfect_prediction_dgc_scaling(syn, tmp_path):
    rel = np.linspace(3.0, 0.3, len(syn["lines"]))
    summary, rows = _run_syn(
        syn, tmp_path, _perfect_disps(syn["truth"], rel), "--scaling", "dgc", "--cam_height", "1.65"
    )
    ratios = np.array([float(r["ground_ratio"]) for r in rows])
    # the ground ratio DGC reports is close to the renderer's road-pixel ratio
    np.testing.assert_allclose(ratios, [t["ground_ratio"] for t in syn["truth"]], atol=0.05)
    reliable = ratios > 0.0103
    assert reliable.sum() >= 2
    abs_rel = np.array([float(r["abs_rel"]) for r in rows])
    assert np.all(abs_rel[reliable] < 0.01), abs_rel
    dgc = np.array([float(r["dgc_scale"]) for r in rows])
    np.testing.assert_allclose(dgc[reliable], rel[reliable], rtol=0.01)
    assert summary["dgc"]["num_valid"] == len(rows)


def test_synthetic_object_metrics_use_only_masked_pixels(syn, tmp_path):
    from dnet_jax.data import synthetic_kitti

    masks = [
        synthetic_kitti.load_object_mask(syn["root"], ln.split()[0], int(ln.split()[1])) > 0
        for ln in syn["lines"]
    ]
    assert sum(m.sum() for m in masks) > 0
    rng = np.random.default_rng(5)
    good = _perfect_disps(syn["truth"], [1.0] * len(masks))
    good = good * rng.lognormal(0, 0.1, good.shape).astype(
        np.float32
    )  # imperfect, so metrics are non-trivial
    bad = np.where(np.stack(masks), good, good * rng.uniform(0.05, 20, good.shape)).astype(
        np.float32
    )
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "c").mkdir()
    a, rows = _run_syn(syn, tmp_path / "a", good, "--eval_object", "--scaling", "disable")
    b, _ = _run_syn(syn, tmp_path / "b", bad, "--eval_object", "--scaling", "disable")
    full, _ = _run_syn(syn, tmp_path / "c", bad, "--scaling", "disable")
    assert a["metrics"]["abs_rel"] > 0.01
    for k in M.METRIC_NAMES:
        assert a["metrics"][k] == pytest.approx(b["metrics"][k], rel=1e-9), k
    assert full["metrics"]["abs_rel"] > 3 * b["metrics"]["abs_rel"]  # the corruption is there
    crop = M.crop_mask(64, 192)
    expected = [
        int((m & crop & (t["depth"] > 1e-3) & (t["depth"] < 80)).sum())
        for m, t in zip(masks, syn["truth"])
    ]
    assert [int(r["num_pixels"]) for r in rows] == expected


def test_synthetic_missing_object_mask_dir_entry(syn, tmp_path, capsys):
    disps = _perfect_disps(syn["truth"], [1.0] * len(syn["lines"]))
    rc = _syn_cli(
        syn,
        tmp_path,
        disps,
        tmp_path / "o",
        "--eval_object",
        "--object_mask_dir",
        str(tmp_path / "nomasks"),
    )
    assert rc == 2
    assert "object mask" in capsys.readouterr().err


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory, random_weights_saver):
    """Random DepthNet weights saved as a checkpoint, and their variables."""
    path = tmp_path_factory.mktemp("w") / "weights"
    return path, random_weights_saver(path)


def test_network_predictions_and_post_process(syn, random_weights, tmp_path):
    import jax
    from dnet_jax.data.kitti import KITTIRAWDataset
    from dnet_jax.geometry import disp_to_depth
    from dnet_jax.models import DepthNet

    path, variables = random_weights
    base = [
        "--data_path",
        str(syn["root"]),
        "--load_weights_folder",
        str(path),
        "--batch_size",
        "3",
        "--save_pred_disps",
        "--quiet",
    ]
    assert _cli(base + ["--post_process", "--no_eval", "--out_dir", str(tmp_path / "pp")]) == 0
    assert _cli(base + ["--out_dir", str(tmp_path / "plain")]) == 0
    pp = np.load(tmp_path / "pp" / "disps_synthetic_split.npy")
    plain = np.load(tmp_path / "plain" / "disps_synthetic_split.npy")
    # independent forward pass on the split's images
    ds = KITTIRAWDataset(
        syn["root"], syn["lines"], 64, 192, frame_ids=(0,), num_scales=1, load_depth=False
    )
    imgs = np.stack([ds[i]["color_0"][0] for i in range(len(ds))])
    net = DepthNet(18, True)
    fwd = jax.jit(
        lambda x: disp_to_depth(net.apply(variables, x, train=False)[0][0], 0.1, 100.0)[0][..., 0]
    )
    d = np.asarray(fwd(imgs))
    d_flip = np.asarray(fwd(imgs[:, :, ::-1]))[:, :, ::-1]
    np.testing.assert_allclose(plain, d, rtol=1e-4)
    x = np.linspace(0, 1, 192)
    m_l = 1 - np.clip(20 * (x - 0.05), 0, 1)
    m_r = m_l[::-1]
    np.testing.assert_allclose(
        pp, m_r * d + m_l * d_flip + (1 - m_l - m_r) * 0.5 * (d + d_flip), rtol=1e-4
    )
    summary = json.loads((tmp_path / "plain" / "metrics.json").read_text())
    assert summary["num_evaluated"] == len(syn["lines"])
    assert summary["settings"]["load_weights_folder"] == str(path)
