"""``dnet_jax.evaluate_pose`` and :mod:`dnet_jax.evaluation.trajectory`: Monodepth2's snippet ATE
(aligned) and the DGC metric ATE (no alignment)."""

import functools
import json
import subprocess
import sys

import numpy as np
import pytest

from dnet_jax import evaluate_pose
from dnet_jax.evaluation import trajectory as T


def _rot(axis, angle):
    """Rodrigues written out: R = I + sin θ [k]× + (1 − cos θ) [k]×²."""
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _trajectory(n, seed=0):
    """Random camera-to-world poses of a car-like drive: ~1 m forward a frame, small turns."""
    rng = np.random.default_rng(seed)
    G = [np.eye(4)]
    for _ in range(n - 1):
        step = np.eye(4)
        step[:3, :3] = _rot(rng.normal(size=3) * [0.1, 1, 0.1], rng.normal(0, 0.05))
        step[:3, 3] = [rng.normal(0, 0.05), rng.normal(0, 0.02), 1.0 + rng.normal(0, 0.1)]
        G.append(G[-1] @ step)
    return np.stack(G)


def _inv_rigid(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _positions(local):
    """Independent: C_k = L_0 ⋯ L_{k−1} by reduce, positions = translations."""
    return np.stack(
        [functools.reduce(np.matmul, local[:k], np.eye(4))[:3, 3] for k in range(len(local) + 1)]
    )


def _ate_numpy(gt, pred, align=True):
    """Independent: shift to the first point, least squares scale by lstsq, Frobenius norm / n."""
    pred = pred - pred[0] + gt[0]
    s = np.linalg.lstsq(pred.reshape(-1, 1), gt.reshape(-1), rcond=None)[0][0] if align else 1.0
    return np.linalg.norm(s * pred - gt) / len(gt)


def test_local_poses_are_relative_motions():
    G = _trajectory(6)
    L = T.local_poses(G)
    assert L.shape == (5, 4, 4)
    for i in range(5):
        np.testing.assert_allclose(L[i], _inv_rigid(G[i + 1]) @ G[i], atol=1e-12)
        # L_i maps a point of camera i into camera i+1
        p_world = np.array([1.0, -2.0, 7.0, 1.0])
        np.testing.assert_allclose(
            L[i] @ (_inv_rigid(G[i]) @ p_world), _inv_rigid(G[i + 1]) @ p_world, atol=1e-9
        )


def test_snippet_xyz_and_compute_ate_match_independent_numpy():
    rng = np.random.default_rng(1)
    G = _trajectory(5, seed=3)
    L = T.local_poses(G)
    np.testing.assert_allclose(T.snippet_xyz(L), _positions(L), atol=1e-12)
    for _ in range(20):
        gt = rng.normal(size=(5, 3)) * 3
        pred = rng.normal(size=(5, 3)) * rng.uniform(0.1, 10)
        assert T.compute_ate(gt, pred) == pytest.approx(_ate_numpy(gt, pred), rel=1e-9, abs=1e-12)
        assert T.compute_ate(gt, pred, align_scale=False) == pytest.approx(
            _ate_numpy(gt, pred, False), rel=1e-9
        )
    with pytest.raises(ValueError):
        T.compute_ate(np.zeros((5, 3)), np.zeros((4, 3)))


def test_snippets_follow_monodepth2_slicing():
    G = _trajectory(12, seed=4)
    gt = T.local_poses(G)
    rng = np.random.default_rng(2)
    pred = (
        T.scale_translations(gt, 1.0)
        + rng.normal(0, 0.02, gt.shape) * np.r_[np.ones(3), 0][None, :, None]
    )
    ates = T.snippet_ates(pred, gt)
    assert len(ates) == len(gt)  # one snippet per frame pair; the last ones are shorter
    expect = [
        _ate_numpy(_positions(gt[i : i + 4]), _positions(pred[i : i + 4])) for i in range(len(gt))
    ]
    np.testing.assert_allclose(ates, expect, rtol=1e-9, atol=1e-12)
    assert np.all(ates[:-1] > 0)


def test_true_poses_have_zero_ate():
    G = _trajectory(20, seed=5)
    L = T.local_poses(G)
    r = T.evaluate_trajectory(L, L, metric_scales=np.ones(len(L)))
    assert r["ate_aligned"]["mean"] == pytest.approx(0, abs=1e-12)
    assert r["ate_metric"]["mean"] == pytest.approx(0, abs=1e-12)
    assert r["ate_aligned"]["n"] == len(L)


def test_pure_scale_error_aligned_zero_metric_nonzero():
    G = _trajectory(15, seed=6)
    gt = T.local_poses(G)
    s = 0.37
    pred = T.scale_translations(gt, s)  # what a relative-scale pose net gives
    r = T.evaluate_trajectory(pred, gt, metric_scales=np.ones(len(gt)))
    assert r["ate_aligned"]["mean"] == pytest.approx(0, abs=1e-9)
    assert r["alignment_scale_median"] == pytest.approx(1 / s, rel=1e-9)
    expect = [
        abs(s - 1) * np.linalg.norm(_positions(gt[i : i + 4])) / (len(gt[i : i + 4]) + 1)
        for i in range(len(gt))
    ]
    assert r["ate_metric"]["mean"] == pytest.approx(np.mean(expect), rel=1e-9)
    assert r["ate_metric"]["mean"] > 0.1
    # the right metric scale (what DGC should recover) makes the metric ATE vanish too
    fixed = T.evaluate_trajectory(pred, gt, metric_scales=np.full(len(gt), 1 / s))
    assert fixed["ate_metric"]["mean"] == pytest.approx(0, abs=1e-9)


def test_runs_keep_snippets_inside_a_sequence():
    lines = [("a", 0), ("a", 1), ("a", 2), ("b", 3), ("b", 4), ("a", 7)]
    assert T.consecutive_runs(lines) == [slice(0, 3), slice(3, 5), slice(5, 6)]
    G1, G2 = _trajectory(4, 1), _trajectory(3, 2)
    gt = np.concatenate([T.local_poses(G1), T.local_poses(G2)])
    runs = [slice(0, 3), slice(3, 5)]
    r = T.evaluate_trajectory(gt, gt, runs)
    assert r["ate_aligned"]["n"] == 5 and r["ate_aligned"]["mean"] == pytest.approx(0, abs=1e-12)


def test_load_kitti_poses(tmp_path):
    G = _trajectory(4)
    p = tmp_path / "09.txt"
    np.savetxt(p, G[:, :3, :].reshape(4, 12))
    np.testing.assert_allclose(T.load_kitti_poses(p), G, atol=1e-12)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="12 numbers"):
        T.load_kitti_poses(tmp_path / "bad.txt")
    with pytest.raises(ValueError, match="do not exist"):
        T.load_kitti_poses(tmp_path / "none.txt")


# ----------------------------------------------------------------------------------------------
# The command on a tiny synthetic set with random weights (depth + pose)


@pytest.fixture(scope="module")
def syn_and_weights(tmp_path_factory, random_weights_saver):
    from dnet_jax.data import synthetic_kitti

    root = tmp_path_factory.mktemp("syn")
    synthetic_kitti.generate(root, drives=1, frames=6, height=64, width=192, workers=1)
    path = tmp_path_factory.mktemp("w") / "weights"
    random_weights_saver(path, with_pose=True)
    return root, path


def test_cli_synthetic_with_dgc(syn_and_weights, tmp_path, capsys):
    root, weights = syn_and_weights
    out = tmp_path / "o"
    rc = evaluate_pose.main(
        [
            "--load_weights_folder",
            str(weights),
            "--data_path",
            str(root),
            "--eval_split",
            "synthetic",
            "--dgc",
            "--batch_size",
            "4",
            "--out_dir",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Trajectory error:" in printed and "Metric trajectory error" in printed
    res = json.loads((out / "pose_metrics.json").read_text())
    assert res["num_pairs"] == 5  # 6 test frames -> 5 pairs; the last frame has no successor
    assert res["ate_aligned"]["n"] == 5 and res["ate_metric"]["n"] == 5
    assert np.isfinite(res["ate_aligned"]["mean"]) and np.isfinite(res["ate_metric"]["mean"])
    assert res["dgc"]["num_valid"] + res["dgc"]["num_invalid"] == 5
    poses = np.load(out / "poses.npy")
    assert poses.shape == (5, 4, 4)
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1], (5, 1)), atol=1e-6)
    # recompute the aligned ATE from the saved poses and the dataset's truth
    from dnet_jax.data import synthetic_kitti

    folder = (root / "splits" / "synthetic" / "test_files.txt").read_text().split()[0]
    G = np.stack([synthetic_kitti.load_truth(root, folder, f)["pose"] for f in range(6)])
    ates = [
        _ate_numpy(
            _positions(T.local_poses(G)[i : i + 4]),
            _positions(poses[i : i + 4].astype(np.float64)),
        )
        for i in range(5)
    ]
    assert res["ate_aligned"]["mean"] == pytest.approx(np.mean(ates), rel=1e-4)


def test_cli_learned_metric_scale_scales_translations(
    syn_and_weights, random_weights_saver, tmp_path, capsys
):
    """Weights with a learned metric scale s: without --dgc the metric ATE is that of s·t,
    recomputed here from the saved poses and the truth; --no_metric_scale drops it."""
    root, _ = syn_and_weights
    s = 2.5
    weights = tmp_path / "w_metric"
    random_weights_saver(weights, with_pose=True, metric_scale=s)
    args = ["--load_weights_folder", str(weights), "--data_path", str(root)]
    args += ["--eval_split", "synthetic", "--batch_size", "4", "--quiet"]
    out = tmp_path / "o"
    assert evaluate_pose.main(args + ["--out_dir", str(out)]) == 0
    assert "Metric trajectory error (learned scale" in capsys.readouterr().out
    res = json.loads((out / "pose_metrics.json").read_text())
    assert res["metric_scale_source"] == "learned" and res["learned_metric_scale"] == s
    from dnet_jax.data import synthetic_kitti

    folder = (root / "splits" / "synthetic" / "test_files.txt").read_text().split()[0]
    G = np.stack([synthetic_kitti.load_truth(root, folder, f)["pose"] for f in range(6)])
    poses = np.load(out / "poses.npy").astype(np.float64)
    scaled = poses.copy()
    scaled[:, :3, 3] *= s
    ates = [
        _ate_numpy(_positions(T.local_poses(G)[i : i + 4]), _positions(scaled[i : i + 4]), False)
        for i in range(5)
    ]
    assert res["ate_metric"]["mean"] == pytest.approx(np.mean(ates), rel=1e-4)
    unscaled = [
        _ate_numpy(_positions(T.local_poses(G)[i : i + 4]), _positions(poses[i : i + 4]), False)
        for i in range(5)
    ]
    assert abs(np.mean(unscaled) - np.mean(ates)) > 1e-3  # the scale moved the metric ATE

    out2 = tmp_path / "o2"
    assert evaluate_pose.main(args + ["--out_dir", str(out2), "--no_metric_scale"]) == 0
    res2 = json.loads((out2 / "pose_metrics.json").read_text())
    assert res2["ate_metric"] is None and res2["metric_scale_source"] is None


def test_cli_bad_input_one_line_exit_2(syn_and_weights, tmp_path):
    root, _ = syn_and_weights
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.evaluate_pose",
            "--load_weights_folder",
            str(tmp_path / "nothing"),
            "--data_path",
            str(root),
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert "nothing" in p.stderr
