"""The oneDNN convolution backend: the op and both gradients against a float64 numpy convolution,
the reference fixture's disparities through it, the networks' gradients against XLA's, and the
one-line errors when it cannot load. Needs ``pip install 'dnet_jax[onednn]'`` and a C++ compiler:
skipped without them, except under ``CI=true`` (``.ci/run`` installs the extra)."""

from __future__ import annotations

import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.models import DepthNet, PoseNet
from dnet_jax.ops import conv, onednn
from dnet_jax.ops.conv import XLA, ConvBackend, parse_backend
from dnet_jax.train import main as train_main
from dnet_jax.weights import from_torch
from _train_helpers import run_module, subprocess_env, tiny_train_args
from models.test_models import random_variables


@pytest.fixture(scope="module")
def onednn_ready():
    reason = onednn.unavailable()
    if reason is not None:
        msg = f"oneDNN convolutions unavailable: {reason}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + "; under CI=true .ci/run installs dnet_jax[onednn]")
        pytest.skip(msg)


ONEDNN = ConvBackend("onednn")


def np_conv(x, w, strides, pads):
    """float64 y[n,i,j,o] = Σ_{p,q,c} x_pad[n, s_h·i + p, s_w·j + q, c] · w[p,q,c,o], written as a
    sum of strided slices of the zero-padded input."""
    (pt, pb), (pl, pr) = pads
    xp = np.pad(x.astype(np.float64), ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    kh, kw = w.shape[:2]
    ho = (xp.shape[1] - kh) // strides[0] + 1
    wo = (xp.shape[2] - kw) // strides[1] + 1
    y = np.zeros((x.shape[0], ho, wo, w.shape[3]))
    for p in range(kh):
        for q in range(kw):
            patch = xp[
                :, p : p + strides[0] * ho : strides[0], q : q + strides[1] * wo : strides[1]
            ]
            y += patch @ w[p, q].astype(np.float64)
    return y


def np_conv_grads(x, w, strides, pads, y_bar):
    """x̄ and w̄ of Σ y·ȳ for :func:`np_conv`, scattered tap by tap (float64)."""
    (pt, pb), (pl, pr) = pads
    xp = np.pad(x.astype(np.float64), ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    xp_bar = np.zeros_like(xp)
    w_bar = np.zeros(w.shape)
    ho, wo = y_bar.shape[1:3]
    for p in range(w.shape[0]):
        for q in range(w.shape[1]):
            sl = (slice(None), slice(p, p + strides[0] * ho, strides[0]))
            sl += (slice(q, q + strides[1] * wo, strides[1]),)
            w_bar[p, q] = np.einsum("nijc,nijo->co", xp[sl], y_bar)
            xp_bar[sl] += y_bar @ w[p, q].astype(np.float64).T
    x_bar = xp_bar[:, pt : pt + x.shape[1], pl : pl + x.shape[2]]
    return x_bar, w_bar


CASES = [  # (N, H, W, C, O, K, stride, pads)
    (2, 17, 23, 5, 7, 3, 1, ((1, 1), (1, 1))),
    (2, 20, 30, 6, 16, 7, 2, ((3, 3), (3, 3))),
    (1, 9, 12, 4, 3, 2, 1, ((0, 1), (0, 1))),
    (2, 8, 8, 3, 4, 3, 1, ((0, 0), (0, 0))),
    (2, 10, 14, 8, 8, 1, 2, ((0, 0), (0, 0))),
    (1, 11, 13, 16, 32, 3, 2, ((1, 1), (1, 1))),
]


@pytest.mark.parametrize(
    "case", CASES, ids=lambda c: f"{c[1]}x{c[2]}_{c[3]}to{c[4]}_k{c[5]}s{c[6]}"
)
def test_op_and_gradients_match_numpy(onednn_ready, case):
    n, h, w_, c, o, k, s, pads = case
    rng = np.random.default_rng(k * 10 + s)
    x = rng.standard_normal((n, h, w_, c)).astype(np.float32)
    w = rng.standard_normal((k, k, c, o)).astype(np.float32)
    y_want = np_conv(x, w, (s, s), pads)
    y_bar = rng.standard_normal(y_want.shape)
    y, vjp = jax.vjp(lambda a, b: ONEDNN.conv2d(a, b, (s, s), pads), x, w)
    x_bar, w_bar = vjp(jnp.asarray(y_bar, jnp.float32))
    x_bar_want, w_bar_want = np_conv_grads(x, w, (s, s), pads, y_bar)
    for got, want in ((y, y_want), (x_bar, x_bar_want), (w_bar, w_bar_want)):
        assert got.shape == want.shape
        assert np.abs(np.asarray(got) - want).max() <= 1e-4 * np.abs(want).max()


@pytest.mark.parametrize("form", ["nhwc", "blocked", "plain"])
def test_each_weight_gradient_form_matches_numpy(onednn_ready, form):
    """``$DNET_ONEDNN_WEIGHT_GRAD`` forces one of the forms that ``tuned`` chooses among: each
    must give numpy's w̄ on every case, whichever kernel oneDNN builds for it."""
    backend = parse_backend("onednn", {"DNET_ONEDNN_WEIGHT_GRAD": form})
    assert backend == ConvBackend("onednn", weight_grad=form)
    for n, h, w_, c, o, k, s, pads in CASES:
        rng = np.random.default_rng(k * 10 + s + 1)
        x = rng.standard_normal((n, h, w_, c)).astype(np.float32)
        w = rng.standard_normal((k, k, c, o)).astype(np.float32)
        y_bar = rng.standard_normal(np_conv(x, w, (s, s), pads).shape)
        fn = jax.jit(lambda a, b, g: jax.vjp(lambda b: backend.conv2d(a, b, (s, s), pads), b)[1](g))
        hlo = fn.lower(x, w, y_bar.astype(np.float32)).as_text()
        (w_bar,) = fn(x, w, y_bar.astype(np.float32))
        assert f"weight_grad = {conv.WEIGHT_GRAD_FORMS.index(form)}" in hlo
        want = np_conv_grads(x, w, (s, s), pads, y_bar)[1]
        assert np.abs(np.asarray(w_bar) - want).max() <= 1e-4 * np.abs(want).max()


def test_threads_per_call_default_to_the_process_cores(onednn_ready, monkeypatch):
    """Each oneDNN call of a traced step asks for the cores this process may run on, unless
    ``$DNET_ONEDNN_THREADS`` (read by :func:`parse_backend` from the environment it is given)
    or ``ConvBackend(threads=)`` says otherwise; the process environment is not read at trace
    time."""
    x, w = np.zeros((1, 8, 8, 4), np.float32), np.zeros((3, 3, 4, 4), np.float32)

    def threads_attrs(backend):
        fn = jax.jit(jax.grad(lambda a, b: backend.conv2d(a, b, (1, 1), "SAME").sum(), (0, 1)))
        return set(re.findall(r"threads = (\d+)", fn.lower(x, w).as_text()))

    monkeypatch.setenv("DNET_ONEDNN_THREADS", "7")  # not read: only parse_backend reads it
    assert threads_attrs(ONEDNN) == {str(len(os.sched_getaffinity(0)))}
    assert threads_attrs(parse_backend("onednn", {"DNET_ONEDNN_THREADS": "3"})) == {"3"}
    assert threads_attrs(ConvBackend("onednn", threads=5)) == {"5"}


def test_unknown_weight_gradient_form_is_one_line(onednn_ready, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("DNET_ONEDNN_WEIGHT_GRAD", "fastest")
    with pytest.raises(ValueError, match="DNET_ONEDNN_WEIGHT_GRAD"):
        parse_backend("onednn", os.environ)
    code = train_main(["--conv_backend", "onednn", "--log_dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "'fastest'" in err and "tuned" in err


@pytest.mark.parametrize(
    "case", CASES[:3] + CASES[5:], ids=lambda c: f"{c[1]}x{c[2]}_k{c[5]}s{c[6]}"
)
def test_bf16_op_and_gradients_match_numpy(onednn_ready, case):
    """bf16 in, bf16 out (f32 accumulation inside oneDNN): against float64 on the same
    bf16-rounded operands, to the output's rounding, 2^-8 of the largest value (stated 1e-2)."""
    if not onednn.bf16_supported():
        pytest.skip("this CPU's oneDNN builds no bf16 convolution")
    n, h, w_, c, o, k, s, pads = case
    rng = np.random.default_rng(k * 10 + s + 1)
    bf = lambda a: jnp.asarray(a, jnp.bfloat16)  # noqa: E731
    x, w = bf(rng.standard_normal((n, h, w_, c))), bf(rng.standard_normal((k, k, c, o)))
    x64, w64 = np.asarray(x, np.float64), np.asarray(w, np.float64)
    y_want = np_conv(x64, w64, (s, s), pads)
    y_bar = bf(rng.standard_normal(y_want.shape))
    fn = lambda a, b: ONEDNN.conv2d(a, b, (s, s), pads)  # noqa: E731
    assert "dnet_onednn_conv_forward" in jax.jit(fn).lower(x, w).as_text()
    y, vjp = jax.vjp(fn, x, w)
    x_bar, w_bar = vjp(y_bar)
    x_bar_want, w_bar_want = np_conv_grads(x64, w64, (s, s), pads, np.asarray(y_bar, np.float64))
    for got, want in ((y, y_want), (x_bar, x_bar_want), (w_bar, w_bar_want)):
        assert got.dtype == jnp.bfloat16 and got.shape == want.shape
        assert np.abs(np.asarray(got, np.float64) - want).max() <= 1e-2 * np.abs(want).max()


def test_bf16_without_a_bf16_kernel_stays_on_xla(onednn_ready, monkeypatch):
    monkeypatch.setattr(onednn, "bf16_supported", lambda: False)
    x, w = jnp.ones((1, 8, 8, 4), jnp.bfloat16), jnp.ones((3, 3, 4, 8), jnp.bfloat16)
    hlo = jax.jit(lambda a, b: ONEDNN.conv2d(a, b, (1, 1), "SAME")).lower(x, w).as_text()
    hlo32 = jax.jit(lambda a, b: ONEDNN.conv2d(a, b, (1, 1), "SAME")).lower(
        x.astype(jnp.float32), w.astype(jnp.float32)
    )
    assert "dnet_onednn_conv_" not in hlo and "convolution" in hlo
    assert "dnet_onednn_conv_forward" in hlo32.as_text()


@pytest.mark.slow  # traces the whole train step
def test_traced_under_onednn_the_step_has_no_xla_convolution(onednn_ready):
    x = jnp.ones((1, 16, 16, 4))
    w = jnp.ones((3, 3, 4, 8))

    def f(backend):
        return lambda a, b: jnp.sum(backend.conv2d(a, b, (1, 1), ((1, 1), (1, 1))) ** 2)

    hlo = jax.jit(jax.grad(f(ONEDNN), (0, 1))).lower(x, w).as_text()
    assert hlo.count("dnet_onednn_conv_") == 3 and "convolution(" not in hlo
    hlo = jax.jit(jax.grad(f(XLA), (0, 1))).lower(x, w).as_text()  # the default backend
    assert "dnet_onednn_conv_" not in hlo


def test_reference_fixture_disparities_through_onednn(onednn_ready, fixtures_dir):
    folder = fixtures_dir / "dnet_reference"
    weights = from_torch.load_pth_folder(folder)
    expected = dict(np.load(folder / "expected.npz"))
    net = DepthNet(weights["meta"]["num_layers"], weights["meta"]["dcp"], ONEDNN)
    disps, feats = jax.jit(lambda v, x: net.apply(v, x, False))(
        weights["depth"], expected["image"][None]
    )
    for i in range(5):
        assert np.abs(np.asarray(feats[i][0]) - expected[f"feature_{i}"]).max() <= 1e-4
    for s in range(4):
        assert np.abs(np.asarray(disps[s][0, ..., 0]) - expected[f"disp_{s}"]).max() <= 1e-4


@pytest.mark.slow  # compiles the networks' gradients twice
def test_network_gradients_equal_xla_ones(onednn_ready):
    """Depth and pose nets at 64x192: every parameter's gradient under oneDNN against XLA's
    convolutions (themselves checked against the reference's gradients elsewhere). BatchNorm in
    eval mode: in train mode its statistics over layer4's 2x2x6 values make the gradient
    ill-conditioned here (scaling the image by 1 + 1e-6 moves layer4's kernel gradient by 21 %
    under XLA alone), so a 1e-6 difference in rounding would fail any fixed tolerance."""
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.uniform(0, 1, (2, 64, 192, 3)), jnp.float32)
    pair = jnp.asarray(rng.uniform(0, 1, (2, 64, 192, 6)), jnp.float32)
    depth, pose = DepthNet(18, True), PoseNet("separate_resnet", 18, 2)
    vd, vp = random_variables(depth, img, False), random_variables(pose, pair, False)

    def loss(backend):
        d_net, p_net = depth.clone(conv=backend), pose.clone(conv=backend)

        def f(pd, pp):
            disps, _ = d_net.apply({**vd, "params": pd}, img, False)
            axis, trans = p_net.apply({**vp, "params": pp}, pair, False)
            return sum(jnp.mean(d**2) for d in disps) + jnp.sum(axis**2) + jnp.sum(trans**2)

        return f

    want = jax.jit(jax.grad(loss(XLA), (0, 1)))(vd["params"], vp["params"])
    got_fn = jax.jit(jax.grad(loss(ONEDNN), (0, 1)))
    assert got_fn.lower(vd["params"], vp["params"]).as_text().count("dnet_onednn_conv_") > 100
    got = got_fn(vd["params"], vp["params"])
    leaves = jax.tree_util.tree_leaves_with_path(want)
    assert len(leaves) > 100
    for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(got)):
        a, b = np.asarray(a), np.asarray(b)
        scale = np.abs(a).max()
        assert np.abs(a - b).max() <= 1e-4 * scale + 1e-12, jax.tree_util.keystr(path)


def test_unknown_backend_and_bad_fields_are_named():
    with pytest.raises(ValueError, match="'cudnn'"):
        parse_backend("cudnn")
    with pytest.raises(ValueError, match="'cudnn'"):
        ConvBackend("cudnn")
    with pytest.raises(ValueError, match="threads .* got 0"):
        ConvBackend("onednn", threads=0)
    with pytest.raises(ValueError, match="'fastest'"):
        ConvBackend("onednn", weight_grad="fastest")
    with pytest.raises(ValueError, match=r"DNET_ONEDNN_THREADS .* 'two'"):
        parse_backend("onednn", {"DNET_ONEDNN_THREADS": "two"})
    assert parse_backend("xla", {"DNET_ONEDNN_THREADS": "two"}) == XLA  # oneDNN's only


def test_missing_onednn_names_the_folder(monkeypatch, tmp_path):
    monkeypatch.setattr(onednn, "_prefix", lambda: tmp_path)
    assert str(tmp_path / "include") in onednn._missing()


def test_train_with_unavailable_onednn_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(onednn, "unavailable", lambda: "no libdnnl.so under /nowhere")
    code = train_main(["--conv_backend", "onednn", "--log_dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "--conv_backend" in err and "/nowhere" in err


@pytest.mark.slow  # trains in child processes
def test_train_cli_runs_on_onednn_and_matches_xla(onednn_ready, tmp_path):
    """``python -m dnet_jax.train --conv_backend onednn``: two steps of the full monocular model
    on the synthetic set, against the same two steps with XLA's convolutions. The last loss is
    taken after one Adam step, where a near-zero gradient's sign can differ by rounding and move
    that parameter by 2·lr, so the two are held to 1e-3 of each other."""
    from dnet_jax.data import synthetic_kitti

    data = tmp_path / "syn"
    synthetic_kitti.generate(data, drives=2, frames=6, height=96, width=320, seed=3)
    losses = {}
    for be in ("xla", "onednn"):
        args = tiny_train_args(
            data, tmp_path / "runs", steps=2, model_name=be, log_frequency=1, conv_backend=be
        )
        r = run_module(args, subprocess_env())
        assert r.returncode == 0, r.stderr[-3000:]
        summary = json.loads(r.stdout.strip().splitlines()[-1])
        scalars = sorted((tmp_path / "runs" / be / "train").glob("events.out.tfevents.*"))
        assert scalars, "no TensorBoard events"
        losses[be] = summary["loss"]
    assert np.isfinite(losses["onednn"])
    assert abs(losses["onednn"] - losses["xla"]) <= 1e-3 * abs(losses["xla"])
