"""The importable inference API and ``python -m dnet_jax.predict``."""

from __future__ import annotations

import re

import cv2
import jax
import numpy as np
import pytest

import dnet_jax
from dnet_jax.geometry import disp_to_depth
from dnet_jax.models import DepthNet

from _train_helpers import cli_args

H, W = 64, 192


@pytest.fixture(scope="module")
def variables():
    return jax.jit(DepthNet(18, True).init)(
        jax.random.PRNGKey(0), np.zeros((1, H, W, 3), np.float32)
    )


@pytest.fixture(scope="module")
def predictor(variables):
    return dnet_jax.make_predictor({"depth": variables, "meta": {"num_layers": 18, "dcp": True}})


def test_matches_direct_forward_and_uint8_equals_float(predictor, variables):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    out = predictor(img)
    disps, _ = DepthNet(18, True).apply(
        variables, img[None].astype(np.float32) / 255.0, train=False
    )
    np.testing.assert_allclose(np.asarray(out["disp"]), np.asarray(disps[0]), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(out["depth"]), np.asarray(disp_to_depth(disps[0], 0.1, 100.0)[1]), rtol=1e-5
    )
    out_f = predictor(img.astype(np.float32) / 255.0)
    np.testing.assert_allclose(np.asarray(out_f["disp"]), np.asarray(out["disp"]), atol=1e-6)


def test_second_call_does_not_recompile(predictor):
    img = np.zeros((2, H, W, 3), np.float32)
    predictor(img)
    compiled = predictor._relative._cache_size(), predictor._metric._cache_size()
    predictor(img + 0.5)
    predictor(img + 0.25)
    assert (predictor._relative._cache_size(), predictor._metric._cache_size()) == compiled


def test_metric_depth_is_scale_times_relative(predictor):
    img = np.random.default_rng(1).random((H, W, 3)).astype(np.float32)
    K = np.array([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1]], np.float32)
    out = predictor(img, K=K, cam_height=1.65)
    res = out["dgc"]
    assert (
        np.isfinite(np.asarray(res.scale)).all()
        and np.isfinite(np.asarray(out["depth_metric"])).all()
    )
    np.testing.assert_allclose(
        np.asarray(out["depth_metric"]), np.asarray(out["depth"]) * float(res.scale[0]), rtol=1e-6
    )


@pytest.mark.parametrize(
    "shape,needle",
    [
        ((100, 300, 3), "height 100 is not a positive multiple of 32 (nearest: 96 or 128)"),
        ((64, 300, 3), "width 300 is not a positive multiple of 32 (nearest: 288 or 320)"),
    ],
)
def test_size_not_multiple_of_32_is_a_clear_error(predictor, shape, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        predictor(np.zeros(shape, np.uint8))


def test_bad_K_and_cam_height(predictor):
    img = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="K must be 3x3 or 4x4"):
        predictor(img, K=np.eye(2))
    with pytest.raises(ValueError, match="cam_height"):
        predictor(img, K=np.eye(3), cam_height=-1.0)


def test_export_round_trip(predictor):
    blob = dnet_jax.export_predictor(predictor, 1, H, W)
    fn = dnet_jax.load_exported(blob)
    img = np.random.default_rng(2).random((1, H, W, 3)).astype(np.float32)
    disp, depth = fn(img)
    ref = predictor(img)
    np.testing.assert_allclose(np.asarray(disp), np.asarray(ref["disp"]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(depth), np.asarray(ref["depth"]), rtol=1e-5)


def test_predict_cli_on_synthetic_image(tmp_path, capsys):
    from dnet_jax import predict
    from dnet_jax.data import synthetic_kitti

    root = synthetic_kitti.generate(
        tmp_path / "syn", drives=1, frames=3, height=96, width=320, seed=5
    )
    img = sorted(root.glob("*/*/image_02/data/*.jpg"))[0]
    out_dir = tmp_path / "out"
    rc = predict.main(
        cli_args(image_path=img, height=H, width=W, out_dir=out_dir, no_progress=True)
    )
    assert rc == 0
    h0, w0 = cv2.imread(str(img)).shape[:2]
    png = cv2.imread(str(out_dir / f"{img.stem}_disp.png"))
    assert png.shape == (h0, w0, 3)
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("frame=")][0]
    suffix = "_depth.npy" if line.endswith("units=m") else "_depth_rel.npy"  # units by name
    depth = np.load(out_dir / f"{img.stem}{suffix}")
    assert depth.shape == (h0, w0) and depth.dtype == np.float32 and np.isfinite(depth).all()
    assert len(list(out_dir.glob("*_depth*.npy"))) == 1
    m = re.fullmatch(
        r"frame=(\S+) scale=([0-9.eE+-]+) ground_ratio=([0-9.eE+-]+) valid=(True|False) "
        r"units=(m|relative)",
        line,
    )
    assert m and m.group(1) == img.stem
    assert 0.0 <= float(m.group(3)) <= 1.0
    assert (m.group(4) == "True") == (m.group(5) == "m")


@pytest.mark.slow  # a predict command line (the bad-input table has its errors)
def test_predict_cli_unreadable_image(tmp_path, capsys):
    from dnet_jax import predict

    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 truncated")
    assert (
        predict.main(
            ["--image_path", str(bad), "--height", str(H), "--width", str(W), "--no_progress"]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "cannot read image" in err
    assert "random weights" not in err  # refused before the network was built
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((H, W, 3), np.uint8))
    assert (
        predict.main(
            [
                "--image_path",
                str(tmp_path),
                "--height",
                str(H),
                "--width",
                str(W),
                "--no_progress",
                "--skip_bad",
                "--out_dir",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    assert "skipped 1 unreadable image" in capsys.readouterr().err
