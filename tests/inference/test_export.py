"""``dnet_jax.inference.exported`` and ``python -m dnet_jax.export``: the artefact equals the predictor."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import dnet_jax
from dnet_jax import export
from dnet_jax.camera import intrinsics
from dnet_jax.models import DepthNet
from dnet_jax.weights.store import save_weights

pytestmark = pytest.mark.slow  # compiles and serialises exported programs

H, W = 64, 192


@pytest.fixture(scope="module")
def weights():
    variables = jax.jit(DepthNet(18, True).init)(
        jax.random.PRNGKey(1), np.zeros((1, H, W, 3), np.float32)
    )
    return {"depth": variables, "pose": None, "meta": {"num_layers": 18, "dcp": True}}


@pytest.fixture(scope="module")
def robust_blob(weights):
    pred = dnet_jax.make_predictor(weights, dgc_method="robust")
    return pred, dnet_jax.export_predictor(pred, None, H, W, metric=True, platforms=("cpu", "cuda"))


def test_metric_round_trip_equals_the_predictor_at_any_batch(robust_blob):
    pred, blob = robust_blob
    fn = dnet_jax.load_exported(blob)
    assert fn.metric and fn.batch is None and fn.platforms == ("cpu", "cuda")
    rng = np.random.default_rng(0)
    K = intrinsics(H, W)
    for b in (1, 3):
        img = rng.random((b, H, W, 3)).astype(np.float32)
        disp, depth, metric, scale, valid, ratio = (np.asarray(a) for a in fn(img, K, 1.65))
        ref = pred(img, K=K, cam_height=1.65)
        np.testing.assert_allclose(disp, np.asarray(ref["disp"]), atol=1e-5)
        np.testing.assert_allclose(depth, np.asarray(ref["depth"]), rtol=1e-5)
        np.testing.assert_allclose(metric, np.asarray(ref["depth_metric"]), rtol=1e-5)
        np.testing.assert_allclose(scale, np.asarray(ref["dgc"].scale), rtol=1e-5)
        np.testing.assert_array_equal(valid, np.asarray(ref["dgc"].valid))
        np.testing.assert_allclose(ratio, np.asarray(ref["dgc"].ground_ratio), atol=1e-6)
        # D_abs = f_t · D_rel, inside the artefact
        np.testing.assert_allclose(metric, depth * scale[:, None, None, None], rtol=1e-5)


def test_wrong_shape_and_platform_are_one_line_errors(weights, robust_blob):
    fn = dnet_jax.load_exported(robust_blob[1])
    for bad in (np.zeros((1, H + 32, W, 3), np.float32), np.zeros((H, W, 3), np.float32)):
        with pytest.raises(ValueError, match=f"\\(batch, {H}, {W}, 3\\)") as e:
            fn(bad, intrinsics(H, W), 1.65)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="pass K and cam_height"):
        fn(np.zeros((1, H, W, 3), np.float32))
    pred = dnet_jax.make_predictor(weights)
    cuda_only = dnet_jax.load_exported(
        dnet_jax.export_predictor(pred, 2, H, W, platforms=("cuda",))
    )
    with pytest.raises(ValueError, match="exported for cuda; this machine runs cpu"):
        cuda_only(np.zeros((2, H, W, 3), np.float32))
    with pytest.raises(ValueError, match="not a dnet_jax export artefact"):
        dnet_jax.load_exported(b"not stablehlo")


def test_cli_writes_an_artefact_that_loads(weights, tmp_path, capsys):
    ckpt = save_weights(tmp_path / "w", weights)
    out = tmp_path / "m.stablehlo"
    argv = ["--load_weights_folder", str(ckpt), "--out", str(out), "--height", str(H)]
    rc = export.main(argv + ["--width", str(W), "--platforms", "cpu", "--batch", "2"])
    assert rc == 0, capsys.readouterr().err
    fn = dnet_jax.load_exported(out.read_bytes())
    assert fn.batch == 2 and fn.metric and (fn.height, fn.width) == (H, W)
    img = np.random.default_rng(1).random((2, H, W, 3)).astype(np.float32)
    ref = dnet_jax.make_predictor(weights)(img, K=intrinsics(H, W), cam_height=1.65)
    np.testing.assert_allclose(
        np.asarray(fn(img, intrinsics(H, W), 1.65)[2]), np.asarray(ref["depth_metric"]), rtol=1e-5
    )
    rc = export.main(argv + ["--width", str(W), "--platforms", "vulkan"])
    err = capsys.readouterr().err
    assert rc == 2 and "platforms must be among" in err and err.count("\n") == 1


def test_learned_metric_artefact_is_s_times_relative_depth(weights, tmp_path, capsys):
    s = 3.25
    learned = {**weights, "meta": {**weights["meta"], "metric_scale": s}}
    ckpt = save_weights(tmp_path / "w", learned)
    out = tmp_path / "m.stablehlo"
    argv = ["--load_weights_folder", str(ckpt), "--out", str(out), "--height", str(H)]
    assert export.main(argv + ["--width", str(W), "--platforms", "cpu", "--learned_metric"]) == 0
    fn = dnet_jax.load_exported(out.read_bytes())
    assert fn.learned_metric and not fn.metric and fn.batch is None
    img = np.random.default_rng(2).random((2, H, W, 3)).astype(np.float32)
    disp, depth, metric = (np.asarray(a) for a in fn(img))
    ref = dnet_jax.make_predictor(weights)(img)
    np.testing.assert_allclose(disp, np.asarray(ref["disp"]), atol=1e-5)
    np.testing.assert_allclose(depth, np.asarray(ref["depth"]), rtol=1e-5)
    np.testing.assert_allclose(metric, s * np.asarray(ref["depth"]), rtol=1e-5)
    with pytest.raises(ValueError, match="images only"):
        fn(img, intrinsics(H, W), 1.65)
    # weights without a learned scale, and the exclusive flags: one line, exit 2
    plain = save_weights(tmp_path / "plain", weights)
    bad = ["--load_weights_folder", str(plain), "--out", str(out), "--learned_metric"]
    assert export.main(bad) == 2
    err = capsys.readouterr().err
    assert "has no learned metric scale" in err and str(plain) in err and err.count("\n") == 1
    assert export.main(argv + ["--learned_metric", "--relative_only"]) == 2
    assert "exclusive" in capsys.readouterr().err
