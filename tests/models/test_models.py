"""Networks: shapes and channel counts, DCP wiring, BatchNorm modes, pose decoder against a
numpy re-implementation, and rigid poses from the pose nets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax.models import (
    DepthNet,
    PoseDecoder,
    PoseNet,
    ResnetEncoder,
    num_ch_enc,
    num_pose_frames,
)
from dnet_jax.layers import reflect_pad1, upsample_nearest2x

H, W = 64, 192


def random_variables(module, *args, seed: int = 0, **kwargs):
    """LeCun-normal kernels (flax's default), small random biases, BN scale 1 / mean 0 / var 1: the shapes of
    ``module.init`` without compiling flax's initialisers (cheap on a 2-core CI machine)."""
    rng = np.random.default_rng(seed)
    abstract = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *args, **kwargs))

    def fill(path, spec):
        name = path[-1].key
        if name == "kernel":
            fan_in = int(np.prod(spec.shape[:-1]))
            return jnp.asarray(rng.normal(0, np.sqrt(1 / fan_in), spec.shape), spec.dtype)
        if name in ("scale", "var"):
            return jnp.ones(spec.shape, spec.dtype)
        if name == "mean":
            return jnp.zeros(spec.shape, spec.dtype)
        return jnp.asarray(rng.normal(0, 0.1, spec.shape), spec.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


@pytest.fixture(scope="module", params=[True, False], ids=["dcp", "baseline"])
def depth_run(request):
    net = DepthNet(18, request.param)
    x = jnp.asarray(np.random.default_rng(0).uniform(size=(2, H, W, 3)), jnp.float32)
    variables = random_variables(net, x, False)
    fwd = jax.jit(lambda v: net.apply(v, x, False))
    disps, feats = fwd(variables)
    return {
        "dcp": request.param,
        "variables": variables,
        "disps": disps,
        "feats": feats,
        "x": x,
        "net": net,
        "fwd": fwd,
    }


def test_encoder_feature_shapes(depth_run):
    for i, (f, c) in enumerate(zip(depth_run["feats"], (64, 64, 128, 256, 512))):
        assert f.shape == (2, H // 2 ** (i + 1), W // 2 ** (i + 1), c)


def test_disparities_shapes_and_range(depth_run):
    assert len(depth_run["disps"]) == 4
    for s, d in enumerate(depth_run["disps"]):
        d = np.asarray(d)
        assert d.shape == (2, H // 2**s, W // 2**s, 1)
        assert np.all((d > 0) & (d < 1))


def test_decoder_channels_follow_design(depth_run):
    """DCP: reduction convs from num_ch_dec[s] to 8; scale s predicts from (4 − s)·8 channels."""
    p = depth_run["variables"]["params"]["decoder"]
    for s, c_dec in enumerate((16, 32, 64, 128)):
        if depth_run["dcp"]:
            assert p[f"dcpconv_{s}"]["kernel"].shape == (3, 3, c_dec, 8)
            assert p[f"dispconv_{s}"]["kernel"].shape == (3, 3, (4 - s) * 8, 1)
        else:
            assert f"dcpconv_{s}" not in p
            assert p[f"dispconv_{s}"]["kernel"].shape == (3, 3, c_dec, 1)
    assert p["upconv_1_1"]["kernel"].shape == (3, 3, 32 + 64, 32)  # skip from f0
    assert p["upconv_0_1"]["kernel"].shape == (3, 3, 16, 16)  # no skip at full resolution


def test_dcp_coarse_reduction_reaches_every_scale(depth_run):
    """DCP: perturbing r_3's conv changes every disparity (dense connection). Baseline: perturbing
    dispconv_3 changes disp_3 only (each scale predicts from its own features)."""
    v = jax.tree_util.tree_map(lambda a: a, depth_run["variables"])
    name = "dcpconv_3" if depth_run["dcp"] else "dispconv_3"
    v["params"]["decoder"][name] = jax.tree_util.tree_map(
        lambda a: a + 1.0, v["params"]["decoder"][name]
    )
    disps, _ = depth_run["fwd"](v)
    changed = [
        np.abs(np.asarray(disps[s]) - np.asarray(depth_run["disps"][s])).max() > 1e-6
        for s in range(4)
    ]
    assert changed == ([True] * 4 if depth_run["dcp"] else [False, False, False, True])


def test_batchnorm_train_uses_and_updates_batch_statistics():
    enc = ResnetEncoder(18)
    x = jnp.asarray(np.random.default_rng(5).uniform(size=(2, 32, 32, 3)), jnp.float32)
    v = random_variables(enc, x, False)
    feats, upd = jax.jit(lambda v: enc.apply(v, x, True, mutable=["batch_stats"]))(v)
    # bn1 running stats after one step: 0.9 · (0, 1) + 0.1 · (batch mean, batch var) of conv1's output
    k = v["params"]["conv1"]["kernel"]
    y = np.asarray(
        jax.lax.conv_general_dilated(
            (x - 0.45) / 0.225,
            k,
            (2, 2),
            ((3, 3), (3, 3)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
    )
    np.testing.assert_allclose(
        upd["batch_stats"]["bn1"]["mean"], 0.1 * y.mean(axis=(0, 1, 2)), rtol=1e-4, atol=1e-6
    )
    np.testing.assert_allclose(
        upd["batch_stats"]["bn1"]["var"], 0.9 + 0.1 * y.var(axis=(0, 1, 2)), rtol=1e-4
    )
    # in training f0 = ReLU((y − batch mean) / sqrt(batch var + eps) + β)   (scale 1)
    beta = np.asarray(v["params"]["bn1"]["bias"])
    f0 = np.maximum((y - y.mean(axis=(0, 1, 2))) / np.sqrt(y.var(axis=(0, 1, 2)) + 1e-5) + beta, 0)
    np.testing.assert_allclose(np.asarray(feats[0]), f0, rtol=1e-3, atol=1e-4)


def test_resnet50_channels():
    assert num_ch_enc(50) == (64, 256, 512, 1024, 2048) and num_ch_enc(18) == (
        64,
        64,
        128,
        256,
        512,
    )
    out = jax.eval_shape(
        lambda x: ResnetEncoder(50).init_with_output(jax.random.PRNGKey(0), x, False)[0],
        jnp.zeros((1, 64, 64, 3)),
    )
    assert [o.shape[-1] for o in out] == list(num_ch_enc(50))
    assert [o.shape[1] for o in out] == [32, 16, 8, 4, 2]


def test_bad_configs_are_named():
    with pytest.raises(ValueError, match="num_layers=19"):
        num_ch_enc(19)
    with pytest.raises(ValueError, match="6 input channels"):
        ResnetEncoder(18, 2).init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)), False)
    with pytest.raises(ValueError, match="pose_model_type"):
        PoseNet("bogus").init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 6)))
    with pytest.raises(ValueError, match="pose_model_input"):
        num_pose_frames("triples")
    assert num_pose_frames("pairs") == 2 and num_pose_frames("all", (0, -1, 1)) == 3


def test_upsample_and_reflect_pad_match_numpy():
    x = np.random.default_rng(1).normal(size=(2, 3, 4, 5)).astype(np.float32)
    np.testing.assert_array_equal(
        upsample_nearest2x(jnp.asarray(x)), x.repeat(2, axis=1).repeat(2, axis=2)
    )
    np.testing.assert_array_equal(
        reflect_pad1(jnp.asarray(x)), np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    )
    # (…, H, W): the mirror leaves the edge out, so a 3-row map pads as rows 1 0 1 2 1
    y = np.arange(12.0).reshape(1, 3, 4)
    rows, cols = [1, 0, 1, 2, 1], [1, 0, 1, 2, 3, 2]
    got = np.asarray(reflect_pad1(jnp.asarray(y), axes=(-2, -1)))
    np.testing.assert_array_equal(got[0], y[0][rows][:, cols])


# ------------------------------------------------------------------------------ pose


def _np_conv(x, k, b, pad):
    """Naive stride-1 NHWC conv with zero padding ``pad``: y = Σ x[i+u, j+v, c] k[u, v, c, o] + b."""
    x = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    kh, kw = k.shape[:2]
    win = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(1, 2))  # B,H,W,C,kh,kw
    return np.einsum("bhwcuv,uvco->bhwo", win, k) + b


def test_pose_decoder_matches_numpy():
    rng = np.random.default_rng(2)
    feats = [jnp.asarray(rng.normal(size=(2, 3, 5, 8)), jnp.float32) for _ in range(2)]
    dec = PoseDecoder(num_input_features=2, num_frames_to_predict_for=1)
    v = random_variables(dec, feats, seed=1)
    aa, t = dec.apply(v, feats)
    p = jax.tree_util.tree_map(np.asarray, v["params"])

    def relu(a):
        return np.maximum(a, 0)

    sq = [
        relu(_np_conv(np.asarray(f), p["squeeze"]["kernel"], p["squeeze"]["bias"], 0))
        for f in feats
    ]
    y = relu(_np_conv(np.concatenate(sq, -1), p["pose_0"]["kernel"], p["pose_0"]["bias"], 1))
    y = relu(_np_conv(y, p["pose_1"]["kernel"], p["pose_1"]["bias"], 1))
    y = _np_conv(y, p["pose_2"]["kernel"], p["pose_2"]["bias"], 0)
    want = 0.01 * y.mean(axis=(1, 2)).reshape(2, 1, 6)
    np.testing.assert_allclose(np.asarray(aa), want[..., :3], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(np.asarray(t), want[..., 3:], rtol=1e-4, atol=1e-7)


def _assert_rigid(T):
    T = np.asarray(T, np.float64)
    R = T[..., :3, :3]
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_allclose(
        T[..., 3, :], np.broadcast_to([0, 0, 0, 1], T[..., 3, :].shape), atol=1e-7
    )


@pytest.mark.parametrize(
    "kind,n,frames_out", [("separate_resnet", 2, 2), ("posecnn", 3, 2), ("shared", 2, 1)]
)
def test_pose_net_zero_input_gives_rigid_pose(kind, n, frames_out):
    geometry = pytest.importorskip("dnet_jax.geometry")
    net = PoseNet(kind, 18, n)
    if kind == "shared":
        inputs = [[jnp.zeros((1, 2, 6, 512))] for _ in range(n)]
    else:
        inputs = jnp.zeros((1, 64, 64, 3 * n))
    v = random_variables(
        net, inputs, False, seed=3
    )  # random biases: zero input gives a non-zero pose
    aa, t = jax.jit(lambda v: net.apply(v, inputs, False))(v)
    assert aa.shape == t.shape == (1, frames_out, 3)
    assert np.isfinite(np.asarray(aa)).all() and np.isfinite(np.asarray(t)).all()
    assert np.abs(np.asarray(aa)).max() > 0
    for invert in (False, True):
        T = geometry.transformation_from_parameters(aa[:, 0], t[:, 0], invert=invert)
        assert T.shape == (1, 4, 4)
        _assert_rigid(T)
