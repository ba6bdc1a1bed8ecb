"""The paper's experiment scripts on a tiny synthetic set, with near-exact depth as the prediction."""

import ast
import csv
import json
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import (
    dgc_gap,
    fig_ground_ratio,
    jam_motion,
    paper_eval,
    table_absolute,
    table_dgc_better,
    table_object,
    table_speed,
)

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    """2 drives x 8 frames at 64x192; test = the last drive. Prediction = exact depth x c_i, with a
    vertical tilt on odd frames (so DGC's scale is off there) and sky far away."""
    from dnet_jax.data import synthetic_kitti

    from _jam_scene import crowding_jam

    root = tmp_path_factory.mktemp("syn")
    with crowding_jam():  # the test drive's truck fills some frames and is gone in others
        synthetic_kitti.generate(root, drives=2, frames=8, height=64, width=192, workers=1)
    lines = (root / "splits" / "synthetic" / "test_files.txt").read_text().splitlines()
    frames = [synthetic_kitti.load_truth(root, ln.split()[0], int(ln.split()[1])) for ln in lines]
    truth = [t["depth"] for t in frames]
    rng = np.random.default_rng(0)
    c = rng.uniform(0.2, 5.0, len(truth))
    v = np.arange(64, dtype=np.float64)[:, None] / 63.0
    disps = []
    for i, d in enumerate(truth):
        tilt = 1.0 + (0.3 * rng.uniform(0.2, 1.0) * (v - 0.5) if i % 2 else 0.0)
        pred = np.where(d > 0, d * c[i] * tilt, 1e3)
        disps.append(1.0 / pred)
    path = root / "disps.npy"
    np.save(path, np.stack(disps).astype(np.float32))
    road = np.array([float(t["ground_ratio"]) for t in frames])
    return {"root": root, "disps": path, "n": len(lines), "scale": c, "road": road}


def _rows(csv_path):
    with open(csv_path, newline="") as f:
        return list(csv.DictReader(f))


def _run(main, syn, out, **flags):
    """``main`` on the synthetic set, quiet, writing to ``out``; ``flags``: ``--name value``."""
    argv = ["--data_path", str(syn["root"]), "--out_dir", str(out), "--quiet"]
    for name, value in flags.items():
        argv += [f"--{name}", str(value)]
    return main(argv)


def test_dgc_method_robust_reaches_the_scripts(syn, tmp_path):
    """``--dgc_method robust`` goes through the scripts' shared flags to ``evaluate``: on the
    untilted frames (exact depth × c) with road in view its scale is the prediction's 1/c."""
    p = paper_eval.argparse.ArgumentParser()
    paper_eval.add_split_args(p, tmp_path)
    args = p.parse_args(["--data_path", str(syn["root"]), "--dgc_method", "robust", "--quiet"])
    split = paper_eval.Split.from_args(args)
    assert split.dgc_method == "robust" and "robust DGC" in split.describe()
    res = paper_eval.score(split, syn["disps"], "dgc", tmp_path / "robust")
    rows = _rows(res["csv"])
    ratio = np.array([float(r["ground_ratio"]) for r in rows])
    scale = np.array([float(r["dgc_scale"]) if r["dgc_scale"] else np.nan for r in rows])
    good = (np.arange(len(rows)) % 2 == 0) & (ratio > 0.05)
    assert good.sum() >= 2
    np.testing.assert_allclose(scale[good], 1.0 / syn["scale"][good], rtol=0.01)


def test_fig_ground_ratio_writes_png_and_json_consistent_with_csv(syn, tmp_path, capsys):
    """Both DGC methods side by side (the default), each summary recomputed from its own CSV."""
    out = tmp_path / "fig"
    rc = _run(fig_ground_ratio.main, syn, out, ext_disp_to_eval=syn["disps"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Wrote" in printed and "paper DGC" in printed and "robust DGC" in printed
    png = out / "fig_ground_ratio.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    summary = json.loads((out / "fig_ground_ratio.json").read_text())
    assert sorted(summary["methods"]) == ["paper", "robust"]
    csvs = {m: rec["per_frame_csv"] for m, rec in summary["methods"].items()}
    assert len(set(csvs.values())) == 2
    for method, rec in summary["methods"].items():
        rows = _rows(rec["per_frame_csv"])
        assert len(rows) == syn["n"]
        # recompute the bins from the CSV, independently: searchsorted bins, statistics.median
        ratio = np.array([float(r["ground_ratio"]) for r in rows])
        err = [
            abs(float(r["dgc_scale"]) - float(r["gt_scale"])) / float(r["gt_scale"])
            if r["dgc_scale"]
            else None
            for r in rows
        ]
        edges = [rec["bins"][0]["lo"]] + [b["hi"] for b in rec["bins"]]
        assert edges[1] == pytest.approx(0.0103)
        idx = np.minimum(np.searchsorted(edges, ratio, side="right") - 1, len(edges) - 2)
        assert sum(b["n"] for b in rec["bins"]) == len(rows)
        for k, b in enumerate(rec["bins"]):
            mine = [e for e, i in zip(err, idx) if i == k]
            valid = [e for e in mine if e is not None]
            assert b["n"] == len(mine) and b["n_valid"] == len(valid), (method, k, b)
            if valid:
                assert b["median_abs_scale_error"] == pytest.approx(
                    statistics.median(valid), rel=1e-9
                )
            else:
                assert b["median_abs_scale_error"] is None
        above = [e for e, r in zip(err, ratio) if r > 0.0103 and e is not None]
        assert rec["above_threshold"]["median_abs_scale_error"] == pytest.approx(
            statistics.median(above), rel=1e-9
        )
        # and the numbers mean something: the GT scale is the prediction's 1/c, and DGC is
        # right on untilted frames with enough road in view, wrong on the tilted ones; where
        # the truth has no road at all the robust method gives no scale (the paper's can take
        # the cars' bonnets for a road)
        gt_scale = np.array([float(r["gt_scale"]) for r in rows])
        np.testing.assert_allclose(gt_scale[::2], 1.0 / syn["scale"][::2], rtol=1e-3)
        e = np.array([np.nan if x is None else x for x in err])
        good = (np.arange(len(rows)) % 2 == 0) & (syn["road"] > 0.0103)
        assert good.sum() >= 2 and np.all(e[good] < 0.01), (method, e)
        assert np.nanmax(e[1::2]) > 0.02, method
        no_road = syn["road"] == 0
        assert no_road.any() and (method == "paper" or np.all(np.isnan(e[no_road]))), e


def test_dgc_better_fractions_match_per_frame_csvs(syn, tmp_path):
    out = tmp_path / "better"
    assert _run(table_dgc_better.main, syn, out, ext_disp_to_eval=syn["disps"]) == 0
    summary = json.loads((out / "table_dgc_better.json").read_text())
    gt = _rows(summary["ours"]["GT"]["per_frame_csv"])
    for method in ("paper", "robust"):  # both, side by side (the default)
        dgc = _rows(summary["ours"][method]["DGC"]["per_frame_csv"])
        for m, lower in (("abs_rel", True), ("rmse", True), ("a1", False)):
            wins = sum(
                (float(d[m]) < float(g[m])) if lower else (float(d[m]) > float(g[m]))
                for g, d in zip(gt, dgc)
            )
            got = summary["ours"][method]["all_frames"][m]
            assert got["better"] == wins and got["n"] == len(gt)
            assert got["fraction"] == pytest.approx(wins / len(gt))
    assert (
        summary["ours"]["paper"]["DGC"]["per_frame_csv"]
        != summary["ours"]["robust"]["DGC"]["per_frame_csv"]
    )
    assert summary["paper"]["fraction"]["abs_rel"] == 0.452


def test_fractions_count_ties_apart():
    g = [{m: 1.0 for m in table_dgc_better.PT.METRICS} for _ in range(4)]
    d = [dict(r) for r in g]
    d[0]["abs_rel"], d[1]["abs_rel"], d[2]["abs_rel"] = 0.5, 2.0, float("nan")
    d[0]["a1"] = 1.5
    f = table_dgc_better.dgc_better_fractions(g, d)
    assert f["abs_rel"] == {"fraction": 1 / 3, "better": 1, "ties": 1, "worse": 1, "n": 3}
    assert f["a1"]["better"] == 1 and f["a1"]["ties"] == 3


def test_bad_inputs_one_line_exit_2(syn, tmp_path, capsys):
    rc = paper_eval.run_script(
        fig_ground_ratio.main,
        ["--data_path", str(syn["root"]), "--bins", "0.5,0.1", "--out_dir", str(tmp_path)],
    )
    assert rc == 2 and "--bins" in capsys.readouterr().err
    rc = paper_eval.run_script(
        fig_ground_ratio.main,
        ["--load_weights_folder", str(tmp_path / "none"), "--out_dir", str(tmp_path)],
    )
    err = capsys.readouterr().err
    assert rc == 2 and "none does not exist" in err and len(err.strip().splitlines()) == 1


def test_table_absolute_and_object_on_near_exact_depth(syn, tmp_path):
    from dnet_jax.data import synthetic_kitti

    out = tmp_path / "abs"
    assert _run(table_absolute.main, syn, out, ext_disp_to_eval=syn["disps"]) == 0
    res = json.loads((out / "table_absolute.json").read_text())
    gt_rows = _rows(res["ours"]["GT"]["per_frame_csv"])
    assert res["ours"]["GT"]["metrics"]["abs_rel"] == pytest.approx(
        np.mean([float(r["abs_rel"]) for r in gt_rows])
    )
    assert (
        max(float(r["abs_rel"]) for r in gt_rows[::2]) < 1e-3
    )  # untilted frames: exact up to scale
    assert res["paper"]["DNet (DGC)"]["abs_rel"] == 0.118 and res["synthetic"] is True
    dgc_rows = _rows(res["ours"]["DGC"]["per_frame_csv"])
    sel = [float(r["abs_rel"]) for r in dgc_rows if float(r["ground_ratio"]) > 0.0103]
    assert res["ours"]["DGC_ground_over_threshold"]["n"] == len(sel)
    assert res["ours"]["DGC_ground_over_threshold"]["abs_rel"] == pytest.approx(np.mean(sel))

    # object table: the "baseline" disparities differ from the "dcp" ones only outside the car masks
    lines = (syn["root"] / "splits" / "synthetic" / "test_files.txt").read_text().splitlines()
    masks = np.stack(
        [
            synthetic_kitti.load_object_mask(syn["root"], ln.split()[0], int(ln.split()[1])) > 0
            for ln in lines
        ]
    )
    assert masks.any()
    good = np.load(syn["disps"])
    bad = np.where(
        masks, good, good * np.random.default_rng(1).uniform(0.5, 2.0, good.shape)
    ).astype(np.float32)
    np.save(tmp_path / "bad.npy", bad)
    out = tmp_path / "obj"
    rc = _run(
        table_object.main,
        syn,
        out,
        baseline_ext_disp=tmp_path / "bad.npy",
        dcp_ext_disp=syn["disps"],
    )
    assert rc == 0
    obj = json.loads((out / "table_object.json").read_text())
    assert obj["object_only"] is True
    b, d = obj["ours"]["baseline"]["metrics"], obj["ours"]["dcp"]["metrics"]
    per = _rows(obj["ours"]["dcp"]["per_frame_csv"])
    assert all(int(r["num_pixels"]) <= int(m.sum()) for r, m in zip(per, masks))
    scored = [r for r in per[::2] if int(r["num_pixels"]) > 0]  # untilted frames with a car in view
    assert scored and max(float(r["abs_rel"]) for r in scored) < 1e-3
    # the baseline's scale is the frame's, which the corruption outside the masks moves
    assert b["abs_rel"] > 3 * d["abs_rel"]
    gain = obj["ours"]["dcp_improvement"]["abs_rel"]
    assert gain == pytest.approx((b["abs_rel"] - d["abs_rel"]) / b["abs_rel"])
    assert obj["paper"]["dcp_improvement"]["abs_rel"] == pytest.approx((0.227 - 0.202) / 0.227)


def test_dgc_gap_on_exact_depth(syn, tmp_path):
    """On the truth's own depth (an unknown scale 1/40): no planarity error, every interior road
    pixel found, no height bias, and each DGC scale equal to the truth's."""
    argv = ["--data_path", str(syn["root"]), "--out_dir", str(tmp_path), "--quiet", "--exact"]
    assert dgc_gap.main(argv) == 0
    out = json.loads((tmp_path / "dgc_gap.json").read_text())
    frames = [r for r in out["per_frame"] if r["road_ratio"] > 0.05]
    assert len(frames) >= 4 and (tmp_path / "dgc_gap.png").is_file()
    for r in frames:
        assert r["gt_scale"] == pytest.approx(dgc_gap.EXACT_SCALE, rel=1e-5)
        assert r["normal_angle_deg"] < 0.01 and r["log_slope"] == pytest.approx(1.0, abs=1e-6)
        assert r["recall"] == 1.0
        assert abs(r["height_bias"]) < 1e-4 and r["height_spread"] < 1e-4
        assert abs(r["height_bias_true_normal"]) < 1e-4
        for k in ("paper", "true_road", "robust"):
            assert abs(r[f"{k}_scale_error"]) < 2e-4, (k, r[f"{k}_scale_error"])
    s = out["summary"]
    assert s["abs_rel"]["gt"] < 1e-5 and s["abs_rel"]["robust"] < 5e-4
    assert s["road_geometry"]["road_gt_scale_over_gt_scale_median"] == pytest.approx(1.0, abs=1e-6)


def test_jam_motion_on_exact_depth(tmp_path):
    """On the truth's own depth of the default jam the model's depth on its vehicles is theirs
    (ratio 1), and the static-world equivalent of their motion D'/D = -a/b is never in (0, 1]:
    the queue closes in slower than the camera drives (D'/D > 1) or opens up (D'/D < 0), as
    traffic does."""
    from dnet_jax.data import synthetic_kitti

    root = synthetic_kitti.generate(tmp_path / "set", drives=2, frames=6, height=64, width=192)
    argv = ["--data_path", str(root), "--out_dir", str(tmp_path), "--quiet", "--exact"]
    assert jam_motion.main(argv) == 0
    rows = json.loads((tmp_path / "jam_motion.json").read_text())["per_frame"]
    assert len(rows) >= 4 and all(r["cover"] > 0 for r in rows)
    for r in rows:
        assert r["pred_over_true"] == pytest.approx(1.0, rel=1e-4)
        assert r["frame_scale_over_drive"] == pytest.approx(1.0, rel=1e-4)
    k = [r[f"static_equivalent_{s}"] for r in rows for s in ("prev", "next")]
    k = np.array([v for v in k if v is not None])
    assert len(k) >= 4 and not np.any((k > 0) & (k <= 1.0)), k
    assert jam_motion.static_equivalent(1.0, -0.5) == 2.0  # closing at half the camera's speed


def test_dgc_gap_sees_a_tilted_road(syn, tmp_path):
    """The fixture's odd frames scale the exact depth by a factor linear in the row: their road
    is no longer a plane through the truth's, and the decomposition says so; the even frames
    (exact depth × c_i) decompose as exact depth does."""
    assert _run(dgc_gap.main, syn, tmp_path, ext_disp_to_eval=syn["disps"]) == 0
    rows = json.loads((tmp_path / "dgc_gap.json").read_text())["per_frame"]
    road = [(i, r) for i, r in enumerate(rows) if r["road_ratio"] > 0.05]
    even = [r for i, r in road if i % 2 == 0]
    odd = [r for i, r in road if i % 2 == 1]
    assert even and odd
    for r, (i, _) in zip(even, [x for x in road if x[0] % 2 == 0]):
        assert r["gt_scale"] == pytest.approx(1.0 / syn["scale"][i], rel=1e-4)
        assert r["normal_angle_deg"] < 0.01 and abs(r["true_road_scale_error"]) < 2e-4
    assert all(r["normal_angle_deg"] > 0.1 for r in odd)
    assert all(abs(r["true_road_scale_error"]) > 0.01 for r in odd)


@pytest.mark.slow  # nine compiled objective evaluations
def test_depth_landscape_is_lowest_at_the_true_depth_and_motion(syn, tmp_path):
    """On rendered frames the true depth with the true motion (a = 1, k = 1) gives DNet's
    objective its lowest value among compressed (a < 1) and stretched (a > 1) depth maps."""
    from experiments import depth_landscape

    out = tmp_path / "landscape.json"
    argv = ["--data_path", str(syn["root"]), "--samples", "6", "--alphas", "0.5", "1", "1.5"]
    assert depth_landscape.main([*argv, "--gains", "0.7", "1", "1.4", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["1.0"]["k"] == 1.0
    assert res["1.0"]["loss"] < min(res["0.5"]["loss"], res["1.5"]["loss"])
    assert res["1.0"]["photometric"] < min(res["0.5"]["photometric"], res["1.5"]["photometric"])


def test_dgc_gap_scores_a_split_without_a_dgc_scale_as_none():
    """No frame with a paper-DGC scale: that scaling has no score (None, not the fallback's 1.0);
    the robust one, exact on every frame, scores 0, as the frame's own ratio does."""
    g = np.array([5.0, 10.0, 20.0], np.float32)
    records = [
        {"name": f"d{i % 2} {i} l", "drive": f"d{i % 2}", "gt_scale": 2.0 + i,
         "paper_valid": False, "paper_scale": 1.0, "robust_valid": True, "robust_scale": 2.0 + i}
        for i in range(4)
    ]  # fmt: skip
    scored = [(g, g / (2.0 + i)) for i in range(4)]
    means = dgc_gap.score(records, scored)
    assert means["paper"] is None and means["paper_drive"] is None
    assert all(np.isnan(r["abs_rel_paper"]) for r in records)
    assert means["gt"] == pytest.approx(0.0, abs=1e-7)
    assert means["robust"] == pytest.approx(0.0, abs=1e-7)
    assert means["gt_drive"] > 0.1  # one ratio for frames of ratios 2 and 4 (3 and 5)


def test_table_object_on_kitti_needs_masks(tmp_path, capsys):
    rc = paper_eval.run_script(
        table_object.main, ["--eval_split", "eigen", "--data_path", str(tmp_path)]
    )
    assert rc == 2 and "--object_mask_dir" in capsys.readouterr().err


def test_speed_table_reports_absent_or_failing_benchmarks(tmp_path, monkeypatch):
    assert "not available" in table_speed.call_benchmark("no_such_benchmark_module", [])["error"]
    (tmp_path / "fake_bench_ok.py").write_text(
        "import json\ndef main(argv):\n    print('warming up')\n"
        "    print(json.dumps({'argv': argv, 'latency_ms': {'1': 3.5}}))\n"
        "    return 0\n"
    )
    (tmp_path / "fake_bench_bad.py").write_text("def main(argv):\n    raise RuntimeError('boom')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert table_speed.call_benchmark("fake_bench_ok", ["--x", "1"]) == {
        "argv": ["--x", "1"],
        "latency_ms": {"1": 3.5},
    }
    assert "RuntimeError: boom" in table_speed.call_benchmark("fake_bench_bad", [])["error"]


def _top_level_imports(path):
    """The modules a file imports at its top level (not inside functions)."""
    names = []
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names.append(node.module or "")
    return names


def test_torch_peer_imports_no_jax_and_siblings_by_package():
    """The peer's scripts run under a torch interpreter (``python -m experiments.torch_peer.x``):
    none imports jax or dnet_jax at its top level, and the experiments import each other as
    ``experiments.<name>``, never through a changed ``sys.path``."""
    peer = sorted((EXPERIMENTS / "torch_peer").glob("*.py"))
    assert {p.stem for p in peer} >= {
        "__init__",
        "bench_peer",
        "dnet_torch",
        "harness",
        "harness_jax",
        "harness_loader",
        "harness_steps",
    }
    for path in peer:
        bad = [m for m in _top_level_imports(path) if m.split(".")[0] in ("jax", "dnet_jax")]
        assert not bad, (path.name, bad)
    for path in sorted(EXPERIMENTS.rglob("*.py")):
        assert "sys.path" not in path.read_text(), path


def test_scripts_run_as_modules_from_the_repository_root():
    """``python -m experiments.<name>``, as the docs write it, from the repository root."""
    r = subprocess.run(
        [sys.executable, "-m", "experiments.table_absolute", "--help"],
        cwd=EXPERIMENTS.parent,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "--ext_disp_to_eval" in r.stdout and "--eval_split" in r.stdout


def test_iree_bf16_export_writes_both_programs(tmp_path):
    """``experiments.iree_bf16 export`` (the jax half; IREE is not needed): the f32 and bf16
    StableHLO programs, whose convolutions take f32 and bf16 operands, the arguments they
    keep, and jax's own disparities of the image, bf16 near f32 on these random weights'
    scale of [0, 1]."""
    from experiments import iree_bf16

    res = iree_bf16.export(tmp_path, 64, 64, repeats=1, weights_folder="")
    f32, bf16 = (tmp_path / f"depth_{v}.mlir" for v in ("f32", "bf16"))
    conv = "stablehlo.convolution"
    assert conv in f32.read_text() and conv in bf16.read_text()
    assert "xbf16>" not in f32.read_text() and "xbf16>" in bf16.read_text()
    n = len(np.load(tmp_path / "weights.npz").files) + 1  # the image, then the weights
    for v in ("f32", "bf16"):
        kept = json.loads((tmp_path / f"kept_{v}.json").read_text())
        assert kept[0] == 0 and kept == sorted(set(kept)) and kept[-1] < n and len(kept) < n
        disp = np.load(tmp_path / f"disp_jax_{v}.npy")
        assert disp.shape == (1, 64, 64, 1) and np.all((disp >= 0) & (disp <= 1))
    assert 0 < res["variants"]["bf16"]["jax_max_abs_vs_f32"] < 1
