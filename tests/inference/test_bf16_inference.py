"""bf16 inference, by XLA and by oneDNN's bf16 convolutions, against the float32 truth.

bf16 keeps 8 significand bits (relative rounding 2^-9 ≈ 0.2 % per op); through ~40 layers the
sigmoid disparities of the reference fixture move by a few tenths of a percent on average.
The stated tolerances:

* fixture disparities (192×640, the reference's own f32 outputs): max |Δdisp| ≤ 0.02 and mean
  |Δdisp| / disp ≤ 1 % at every scale (measured: ≤ 0.010 and ≤ 0.45 % on both paths);
* the synthetic test drive: the disparities to the same two bounds, and abs_rel of bf16 within
  0.002 of f32's, the same model and frames.

A bf16 path that silently ran in f32 is caught by the "differs from f32" and HLO checks. The
oneDNN cases skip without ``dnet_jax[onednn]``, except under ``CI=true``, and on a CPU whose
oneDNN has no bf16 kernel (AVX2 only), under CI too.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.evaluate import main as evaluate_main
from dnet_jax.inference.predictor import Predictor
from dnet_jax.models import DepthNet, depth_forward
from dnet_jax.ops import onednn
from dnet_jax.ops.conv import ConvBackend
from dnet_jax.weights import from_torch

MAX_ABS, MEAN_REL, ABS_REL = 0.02, 0.01, 0.002
PATHS = ["xla", "onednn"]


def _need(backend: str) -> None:
    if backend != "onednn":
        return
    reason = onednn.unavailable()
    if reason is not None:
        msg = f"oneDNN bf16 convolutions unavailable: {reason}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + "; under CI=true .ci/run installs dnet_jax[onednn]")
        pytest.skip(msg)
    if not onednn.bf16_supported():  # the hardware, not the install: no CI run can mend it
        pytest.skip("this CPU has no bf16 instructions for oneDNN (AVX-512 or AMX)")


@pytest.fixture(scope="module")
def reference(fixtures_dir):
    folder = fixtures_dir / "dnet_reference"
    return folder, from_torch.load_pth_folder(folder), dict(np.load(folder / "expected.npz"))


@pytest.mark.parametrize("backend", PATHS)
def test_fixture_disparities_in_bf16_track_the_f32_reference(reference, backend):
    _need(backend)
    _, weights, expected = reference
    net = DepthNet(weights["meta"]["num_layers"], weights["meta"]["dcp"], ConvBackend(backend))
    fwd = lambda v, x: depth_forward(net, v, x, jnp.bfloat16)[0]  # noqa: E731
    lowered = jax.jit(fwd).lower(weights["depth"], expected["image"][None])
    hlo = lowered.as_text()
    if backend == "onednn":  # the convolutions are oneDNN's, in bf16
        calls = [ln for ln in hlo.splitlines() if "dnet_onednn_conv_forward" in ln]
        assert calls and all("bf16" in ln for ln in calls)
        assert "stablehlo.convolution" not in hlo
    disps = lowered.compile()(weights["depth"], expected["image"][None])
    for s in range(4):
        want = expected[f"disp_{s}"].astype(np.float64)
        got = np.asarray(disps[s], np.float64).reshape(want.shape)
        err = np.abs(got - want)
        assert err.max() <= MAX_ABS, (s, err.max())
        assert np.mean(err / want) <= MEAN_REL, (s, np.mean(err / want))
        assert err.max() > 1e-4  # bf16 really ran: f32 matches the reference to ~1e-5


def test_predictor_precision_and_backend_are_checked():
    v = {"params": {}, "batch_stats": {}}
    with pytest.raises(ValueError, match="precision must be one of"):
        Predictor(v, precision="fp16")
    with pytest.raises(ValueError, match="conv backend must be one of"):
        Predictor(v, conv_backend="cudnn")


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    from dnet_jax.data import synthetic_kitti

    root = tmp_path_factory.mktemp("synthetic")
    synthetic_kitti.ensure_dataset(root, drives=2, frames=4, height=64, width=192, workers=1)
    return root


def _evaluate(reference, syn, out, *extra) -> tuple[float, np.ndarray]:
    """abs_rel and the network's sigmoid disparities σ (N, 64, 192) of ``evaluate`` on the
    synthetic split: it saves 1/D = 1/max + (1/min − 1/max)·σ, with the default 0.1 and 100 m."""
    folder = reference[0]
    argv = ["--data_path", str(syn), "--load_weights_folder", str(folder), "--save_pred_disps"]
    argv += ["--height", "64", "--width", "192", "--out_dir", str(out), "--quiet", *extra]
    assert evaluate_main(argv) == 0
    abs_rel = json.loads((out / "metrics.json").read_text())["metrics"]["abs_rel"]
    inv_depth = np.load(out / "disps_synthetic_split.npy").astype(np.float64)
    return abs_rel, (inv_depth - 1 / 100.0) / (1 / 0.1 - 1 / 100.0)


@pytest.fixture(scope="module")
def f32_run(reference, syn, tmp_path_factory):
    return _evaluate(reference, syn, tmp_path_factory.mktemp("f32"))


@pytest.mark.parametrize("backend", PATHS)
def test_synthetic_split_in_bf16_tracks_f32(reference, syn, f32_run, backend, tmp_path):
    """The synthetic test drive: bf16 disparities within the fixture's tolerances of f32's, and
    abs_rel within 0.002."""
    _need(backend)
    args = ("--precision", "bf16", "--conv_backend", backend)
    abs_rel, disps = _evaluate(reference, syn, tmp_path, *args)
    want_abs_rel, want = f32_run
    assert np.isfinite(want_abs_rel) and want_abs_rel > 0
    assert abs(abs_rel - want_abs_rel) <= ABS_REL, (abs_rel, want_abs_rel)
    err = np.abs(disps - want)
    assert disps.shape == want.shape and disps.shape[1:] == (64, 192)
    assert err.max() <= MAX_ABS and np.mean(err / want) <= MEAN_REL, (
        err.max(),
        np.mean(err / want),
    )
    assert err.max() > 1e-4


def test_evaluate_unavailable_onednn_is_one_line(monkeypatch, reference, syn, tmp_path, capsys):
    monkeypatch.setattr(onednn, "unavailable", lambda: "no libdnnl.so under /x/lib")
    argv = ["--data_path", str(syn), "--load_weights_folder", str(reference[0])]
    assert evaluate_main(argv + ["--conv_backend", "onednn", "--out_dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--conv_backend onednn" in err and "no libdnnl.so under /x/lib" in err


@pytest.mark.slow  # compiles the bf16 network for a command line
@pytest.mark.parametrize("backend", PATHS)
def test_predict_cli_bf16_depth_tracks_f32(reference, backend, tmp_path):
    """``predict --precision bf16 --conv_backend B`` on the fixture image: its relative depth
    within 1 % (mean) of the f32 command's, and not equal to it."""
    import cv2

    from dnet_jax import predict

    _need(backend)
    folder, _, expected = reference
    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), np.round(expected["image"][..., ::-1] * 255).astype(np.uint8))
    depths = {}
    for prec, be in (("f32", "xla"), ("bf16", backend)):
        out = tmp_path / f"{prec}_{be}"
        argv = ["--image_path", str(img), "--load_weights_folder", str(folder)]
        argv += ["--out_dir", str(out), "--no_progress", "--precision", prec]
        assert predict.main(argv + ["--conv_backend", be]) == 0
        (npy,) = out.glob("frame_depth*.npy")
        depths[prec] = np.load(npy).astype(np.float64)
    rel = np.abs(depths["bf16"] - depths["f32"]) / depths["f32"]
    assert np.mean(rel) <= MEAN_REL and np.any(rel > 0), np.mean(rel)
