"""Checkpoint import: torch-free reader (both formats, restricted unpickling), state-dict mapping,
parity with the reference PyTorch network, and the convert CLI / weights round trip.

Torch is not installed, so the tests write torch-format files themselves, laid out as torch.save
does: pickle protocol 2, tensors as ``torch._utils._rebuild_tensor_v2(storage, offset, size,
stride, requires_grad, hooks)``, storages as persistent ids ``('storage', torch.<T>Storage, key,
'cpu', numel)``; zip = ``archive/data.pkl`` + ``archive/data/<key>`` + ``archive/version``;
legacy = magic, protocol 1001, sys-info, object, key list pickles, then per key int64 numel + bytes.
"""

from __future__ import annotations

import collections
import os
import pickle
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnet_jax import convert

from dnet_jax.weights import from_torch

from dnet_jax.weights import torch_pickle
from dnet_jax.models import DepthNet, PoseNet, ResnetEncoder
from dnet_jax.weights.store import load_weights, save_weights

# ------------------------------------------------------------------------------ torch-layout writer

_STORAGE_NAME = {
    np.dtype("float32"): "FloatStorage",
    np.dtype("float64"): "DoubleStorage",
    np.dtype("float16"): "HalfStorage",
    np.dtype("int64"): "LongStorage",
    np.dtype("int32"): "IntStorage",
    np.dtype("uint8"): "ByteStorage",
    np.dtype("bool"): "BoolStorage",
}


class _TorchGlobal:
    """Pickled as GLOBAL '<module> <name>' (the name torch would reference)."""

    def __init__(self, module, name):
        self.module, self.name = module, name

    def __call__(self, *a):  # pickle requires reduce callables to be callable
        raise AssertionError("never called")


_REBUILD = _TorchGlobal("torch._utils", "_rebuild_tensor_v2")


class _FakeStorage:
    def __init__(self, key: str, flat: np.ndarray):
        self.key, self.flat = key, np.ascontiguousarray(flat).reshape(-1)


class _FakeTensor:
    def __init__(self, storage: _FakeStorage, offset: int, size, stride):
        self.storage, self.offset, self.size, self.stride = (
            storage,
            offset,
            tuple(size),
            tuple(stride),
        )

    def __reduce__(self):
        return (
            _REBUILD,
            (self.storage, self.offset, self.size, self.stride, False, collections.OrderedDict()),
        )


class _TorchPickler(pickle._Pickler):
    def save(self, obj, save_persistent_id=True):
        if isinstance(obj, _TorchGlobal):
            self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode("ascii"))
            return
        super().save(obj, save_persistent_id)

    def persistent_id(self, obj):
        if isinstance(obj, _FakeStorage):
            return (
                "storage",
                _TorchGlobal("torch", _STORAGE_NAME[obj.flat.dtype]),
                obj.key,
                "cpu",
                obj.flat.size,
            )
        return None


def _to_torch_objects(state: dict):
    """numpy state dict → (object with _FakeTensor values, storages in key order)."""
    storages: list[_FakeStorage] = []
    out = collections.OrderedDict()
    for name, v in state.items():
        if isinstance(v, np.ndarray):
            st = _FakeStorage(str(len(storages)), v)
            storages.append(st)
            stride = tuple(int(np.prod(v.shape[i + 1 :])) for i in range(v.ndim))
            out[name] = _FakeTensor(st, 0, v.shape, stride)
        elif isinstance(v, _FakeTensor):
            if v.storage not in storages:
                storages.append(v.storage)
            out[name] = v
        else:
            out[name] = v
    return out, storages


def _dumps(obj) -> bytes:
    import io

    buf = io.BytesIO()
    _TorchPickler(buf, protocol=2).dump(obj)
    return buf.getvalue()


def write_torch_zip(path: Path, state: dict, archive: str = "archive") -> None:
    obj, storages = _to_torch_objects(state)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(f"{archive}/data.pkl", _dumps(obj))
        zf.writestr(f"{archive}/byteorder", "little")
        for st in storages:
            zf.writestr(
                f"{archive}/data/{st.key}",
                st.flat.astype(st.flat.dtype.newbyteorder("<")).tobytes(),
            )
        zf.writestr(f"{archive}/version", "3\n")


def write_torch_legacy(path: Path, state: dict) -> None:
    obj, storages = _to_torch_objects(state)
    with open(path, "wb") as f:
        f.write(pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2))
        f.write(pickle.dumps(1001, protocol=2))
        f.write(
            pickle.dumps(
                {
                    "protocol_version": 1001,
                    "little_endian": True,
                    "type_sizes": {"short": 2, "int": 4, "long": 4},
                },
                protocol=2,
            )
        )
        f.write(_dumps(obj))
        f.write(pickle.dumps([st.key for st in storages], protocol=2))
        for st in storages:
            f.write(np.int64(st.flat.size).astype("<i8").tobytes())
            f.write(st.flat.astype(st.flat.dtype.newbyteorder("<")).tobytes())


WRITERS = {"zip": write_torch_zip, "legacy": write_torch_legacy}


def torchvision_resnet_state(
    num_layers: int, rng: np.random.Generator, in_ch: int = 3, prefix: str = ""
) -> dict:
    """A random state dict with torchvision's ResNet names and shapes (incl. fc.*)."""
    blocks = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}[num_layers]
    bottleneck = num_layers >= 50
    sd: dict = {}

    def conv(name, o, i, k):
        sd[f"{prefix}{name}.weight"] = rng.normal(0, 0.05, (o, i, k, k)).astype(np.float32)

    def bn(name, c):
        sd[f"{prefix}{name}.weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
        sd[f"{prefix}{name}.bias"] = rng.normal(0, 0.1, c).astype(np.float32)
        sd[f"{prefix}{name}.running_mean"] = rng.normal(0, 0.1, c).astype(np.float32)
        sd[f"{prefix}{name}.running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
        sd[f"{prefix}{name}.num_batches_tracked"] = np.array(7, np.int64)

    conv("conv1", 64, in_ch, 7)
    bn("bn1", 64)
    inplanes = 64
    for L, (n, planes) in enumerate(zip(blocks, (64, 128, 256, 512)), start=1):
        for b in range(n):
            p = f"layer{L}.{b}"
            out = planes * (4 if bottleneck else 1)
            if bottleneck:
                conv(f"{p}.conv1", planes, inplanes, 1)
                bn(f"{p}.bn1", planes)
                conv(f"{p}.conv2", planes, planes, 3)
                bn(f"{p}.bn2", planes)
                conv(f"{p}.conv3", out, planes, 1)
                bn(f"{p}.bn3", out)
            else:
                conv(f"{p}.conv1", planes, inplanes, 3)
                bn(f"{p}.bn1", planes)
                conv(f"{p}.conv2", planes, planes, 3)
                bn(f"{p}.bn2", planes)
            if b == 0 and (L > 1 or inplanes != out):
                conv(f"{p}.downsample.0", out, inplanes, 1)
                bn(f"{p}.downsample.1", out)
            inplanes = out
    sd[f"{prefix}fc.weight"] = rng.normal(0, 0.01, (1000, inplanes)).astype(np.float32)
    sd[f"{prefix}fc.bias"] = np.zeros(1000, np.float32)
    return sd


def pose_decoder_state(rng: np.random.Generator, n_features: int = 1, frames: int = 2) -> dict:
    shapes = {
        "net.0": (256, 512, 1, 1),
        "net.1": (256, 256 * n_features, 3, 3),
        "net.2": (256, 256, 3, 3),
        "net.3": (6 * frames, 256, 1, 1),
    }
    sd = {}
    for k, s in shapes.items():
        sd[f"{k}.weight"] = rng.normal(0, 0.02, s).astype(np.float32)
        sd[f"{k}.bias"] = rng.normal(0, 0.02, s[0]).astype(np.float32)
    return sd


def _leaves(tree) -> dict:
    return {
        jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(tree)
    }


# ------------------------------------------------------------------------------ reader


@pytest.mark.parametrize("fmt", ["zip", "legacy"])
def test_synthetic_checkpoint_round_trips(tmp_path, fmt):
    rng = np.random.default_rng(0)
    shared = _FakeStorage("shared", np.arange(24, dtype=np.float32))
    state = collections.OrderedDict(
        [
            ("conv.weight", rng.normal(size=(4, 3, 3, 3)).astype(np.float32)),
            ("bn.num_batches_tracked", np.array(12, np.int64)),
            ("half", rng.normal(size=(5,)).astype(np.float16)),
            ("double", rng.normal(size=(2, 3)).astype(np.float64)),
            ("mask", np.array([True, False, True])),
            ("bytes", np.arange(6, dtype=np.uint8).reshape(2, 3)),
            # two views of one storage: a transposed (non-contiguous) one and one at an offset
            ("view_t", _FakeTensor(shared, 0, (3, 4), (1, 3))),
            ("view_off", _FakeTensor(shared, 10, (2, 5), (5, 1))),
            ("height", 192),
            ("use_stereo", False),
            ("name", "dnet"),
        ]
    )
    path = tmp_path / f"ckpt_{fmt}.pth"
    WRITERS[fmt](path, state)
    got = torch_pickle.load_state_dict(path)
    assert list(got) == list(state)
    for k in ("conv.weight", "bn.num_batches_tracked", "half", "double", "mask", "bytes"):
        assert got[k].dtype == state[k].dtype and got[k].shape == state[k].shape, k
        np.testing.assert_array_equal(got[k], state[k])
    flat = np.arange(24, dtype=np.float32)
    np.testing.assert_array_equal(got["view_t"], flat[:12].reshape(4, 3).T)
    np.testing.assert_array_equal(got["view_off"], flat[10:20].reshape(2, 5))
    assert got["height"] == 192 and got["use_stereo"] is False and got["name"] == "dnet"


def test_zip_fixture_equals_legacy_fixture(fixtures_dir):
    legacy = torch_pickle.load_state_dict(fixtures_dir / "dnet_reference" / "depth.pth")
    zipped = torch_pickle.load_state_dict(fixtures_dir / "torch_zip" / "depth.pth")
    assert list(legacy) == list(zipped) and len(legacy) == 36
    for k in legacy:
        assert legacy[k].dtype == zipped[k].dtype == np.float32
        np.testing.assert_array_equal(legacy[k], zipped[k], err_msg=k)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("fmt", ["zip", "legacy"])
def test_foreign_global_is_refused(tmp_path, fmt):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pth"
    WRITERS[fmt](path, {"w": np.zeros(3, np.float32), "payload": _Evil(marker)})
    with pytest.raises(torch_pickle.UnsafeCheckpointError) as err:
        torch_pickle.load(path)
    msg = str(err.value)
    assert "system" in msg and str(path) in msg and "refusing" in msg
    assert not marker.exists()


def test_foreign_global_in_header_is_refused(tmp_path):
    path = tmp_path / "evil_header.pth"
    path.write_bytes(pickle.dumps(_Evil(tmp_path / "pwned"), protocol=2))
    with pytest.raises(torch_pickle.UnsafeCheckpointError, match="system"):
        torch_pickle.load(path)
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize(
    "src,cut", [("dnet_reference", 0.5), ("dnet_reference", 0.0001), ("torch_zip", 0.5)]
)
def test_truncated_checkpoint_gives_clear_error(fixtures_dir, tmp_path, src, cut):
    data = (fixtures_dir / src / "depth.pth").read_bytes()
    path = tmp_path / "truncated.pth"
    path.write_bytes(data[: max(8, int(len(data) * cut))])
    with pytest.raises(torch_pickle.CheckpointFormatError) as err:
        torch_pickle.load(path)
    assert str(path) in str(err.value)
    assert "truncated" in str(err.value) or "damaged" in str(err.value)


def test_missing_and_non_checkpoint_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.pth"):
        torch_pickle.load(tmp_path / "nothere.pth")
    bad = tmp_path / "text.pth"
    bad.write_text("hello")
    with pytest.raises(torch_pickle.CheckpointFormatError, match="text.pth"):
        torch_pickle.load(bad)


# ------------------------------------------------------------------------------ parity


@pytest.fixture(scope="module")
def reference(fixtures_dir):
    folder = fixtures_dir / "dnet_reference"
    weights = from_torch.load_pth_folder(folder)
    expected = dict(np.load(folder / "expected.npz"))
    net = DepthNet(weights["meta"]["num_layers"], weights["meta"]["dcp"])
    disps, feats = jax.jit(lambda v, x: net.apply(v, x, False))(
        weights["depth"], expected["image"][None]
    )
    return {
        "weights": weights,
        "expected": expected,
        "disps": disps,
        "feats": feats,
        "folder": folder,
    }


@pytest.mark.parametrize("i", range(5))
def test_parity_encoder_features(reference, i):
    got = np.asarray(reference["feats"][i][0])
    want = reference["expected"][f"feature_{i}"]
    assert got.shape == want.shape
    assert np.abs(got - want).max() <= 1e-4


@pytest.mark.parametrize("s", range(4))
def test_parity_disparities(reference, s):
    got = np.asarray(reference["disps"][s][0, ..., 0])
    want = reference["expected"][f"disp_{s}"]
    assert got.shape == want.shape
    assert np.abs(got - want).max() <= 1e-4


def test_converted_structure_equals_init(reference):
    meta = reference["weights"]["meta"]
    assert (meta["num_layers"], meta["dcp"], meta["height"], meta["width"], meta["use_stereo"]) == (
        18,
        True,
        192,
        640,
        False,
    )
    assert meta["pose"] is None and reference["weights"]["pose"] is None
    abstract = jax.eval_shape(
        DepthNet(18, True).init, jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))
    )
    got = reference["weights"]["depth"]
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(abstract)
    assert jax.tree_util.tree_all(
        jax.tree_util.tree_map(lambda a, b: a.shape == b.shape, got, abstract)
    )
    # one conv and one BN checked against the torch arrays directly
    enc = torch_pickle.load_state_dict(reference["folder"] / "encoder.pth")
    np.testing.assert_array_equal(
        got["params"]["encoder"]["layer3_0"]["downsample_conv"]["kernel"],
        enc["encoder.layer3.0.downsample.0.weight"].transpose(2, 3, 1, 0),
    )
    np.testing.assert_array_equal(
        got["batch_stats"]["encoder"]["layer4_1"]["bn2"]["var"],
        enc["encoder.layer4.1.bn2.running_var"],
    )


def test_wrong_decoder_flag_is_named(reference):
    folder = reference["folder"]
    with pytest.raises(ValueError, match=r"decoder\.10\.conv\.bias.*\(8,\).*\(1,\)"):
        from_torch.load_pth_folder(folder, dcp=False)


# ------------------------------------------------------------------------------ ImageNet mapping


def test_imagenet_state_dict_loads_into_encoder():
    rng = np.random.default_rng(1)
    sd = torchvision_resnet_state(18, rng)
    v1 = from_torch.imagenet_encoder_variables(sd, 18, 1)
    np.testing.assert_array_equal(
        v1["params"]["conv1"]["kernel"], sd["conv1.weight"].transpose(2, 3, 1, 0)
    )
    np.testing.assert_array_equal(
        v1["params"]["layer2_0"]["downsample_bn"]["scale"], sd["layer2.0.downsample.1.weight"]
    )
    np.testing.assert_array_equal(
        v1["batch_stats"]["layer1_1"]["bn1"]["mean"], sd["layer1.1.bn1.running_mean"]
    )

    v2 = from_torch.imagenet_encoder_variables(sd, 18, 2)
    k = np.asarray(v2["params"]["conv1"]["kernel"])
    assert k.shape == (7, 7, 6, 64)
    np.testing.assert_allclose(k[:, :, :3], sd["conv1.weight"].transpose(2, 3, 1, 0) / 2, rtol=1e-6)
    np.testing.assert_allclose(k[:, :, 3:], sd["conv1.weight"].transpose(2, 3, 1, 0) / 2, rtol=1e-6)
    # consequence: the two-frame encoder on (x, x) gives the single-image encoder's output on x
    x = jnp.asarray(rng.uniform(size=(1, 64, 64, 3)), jnp.float32)
    f1 = ResnetEncoder(18, 1).apply(v1, x, False)
    f2 = ResnetEncoder(18, 2).apply(v2, jnp.concatenate([x, x], -1), False)
    for a, b in zip(f1, f2):  # random weights grow activations: compare relative to their scale
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(a - b).max() <= 1e-5 * (1 + np.abs(b).max())


def test_mismatched_architecture_names_key_and_shapes():
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match=r"key '[^']+' has shape \(\d+.*expects \(\d+"):
        from_torch.imagenet_encoder_variables(torchvision_resnet_state(50, rng), 18)
    with pytest.raises(ValueError, match=r"unexpected key.*layer1\.2\."):
        from_torch.imagenet_encoder_variables(torchvision_resnet_state(34, rng), 18)
    assert from_torch.infer_num_layers(torchvision_resnet_state(50, rng), prefix="") == 50


# ------------------------------------------------------------------------------ CLI and weights


def test_convert_cli_round_trip(reference, tmp_path, capsys):
    out = tmp_path / "ckpt"
    assert convert.main(["--load_weights_folder", str(reference["folder"]), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pose: none" in printed and "192x640" in printed
    back = load_weights(out)
    assert back["pose"] is None and back["meta"]["height"] == 192 and back["meta"]["width"] == 640
    a, b = _leaves(reference["weights"]["depth"]), _leaves(back["depth"])
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # existing --out is refused without --overwrite; the .pth folder itself loads too
    assert convert.main(["--load_weights_folder", str(reference["folder"]), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    with pytest.raises(ValueError, match="ResNet-18"):
        load_weights(out, num_layers=34)


def test_convert_cli_bad_folder(tmp_path, capsys):
    rc = convert.main(
        ["--load_weights_folder", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "nope" in err


def test_pose_files_convert_and_round_trip(reference, tmp_path):
    folder = tmp_path / "weights"
    folder.mkdir()
    for n in ("encoder.pth", "depth.pth"):
        os.symlink(reference["folder"] / n, folder / n)
    rng = np.random.default_rng(3)
    penc = torchvision_resnet_state(18, rng, in_ch=6, prefix="encoder.")
    pdec = pose_decoder_state(rng)
    write_torch_zip(folder / "pose_encoder.pth", penc)
    write_torch_legacy(folder / "pose.pth", pdec)
    w = load_weights(folder)
    assert w["meta"]["pose"] == {
        "pose_model_type": "separate_resnet",
        "num_layers": 18,
        "num_input_frames": 2,
        "num_frames_to_predict_for": 2,
    }
    pv = w["pose"]
    np.testing.assert_array_equal(
        pv["params"]["decoder"]["pose_2"]["kernel"], pdec["net.3.weight"].transpose(2, 3, 1, 0)
    )
    np.testing.assert_array_equal(
        pv["params"]["encoder"]["conv1"]["kernel"],
        penc["encoder.conv1.weight"].transpose(2, 3, 1, 0),
    )
    aa, t = PoseNet("separate_resnet", 18, 2, 2).apply(pv, jnp.zeros((1, 64, 64, 6)), False)
    assert aa.shape == t.shape == (1, 2, 3) and np.isfinite(np.asarray(aa)).all()

    save_weights(tmp_path / "ck", w)
    back = load_weights(tmp_path / "ck")
    assert back["meta"]["pose"] == w["meta"]["pose"]
    a, b = _leaves(w["pose"]), _leaves(back["pose"])
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_shared_pose_decoder_converts():
    sd = pose_decoder_state(np.random.default_rng(4), n_features=2, frames=1)
    v, cfg = from_torch.pose_variables(sd, None)
    assert cfg["pose_model_type"] == "shared" and cfg["num_input_frames"] == 2
    assert cfg["num_frames_to_predict_for"] == 1
    f = [jnp.zeros((1, 2, 6, 512))] * 2
    aa, t = PoseNet("shared", 18, 2, 1).apply(v, f)
    assert aa.shape == (1, 1, 3)


def test_training_checkpoint_loads(reference, tmp_path):
    ckpt_mod = pytest.importorskip("dnet_jax.training.checkpoint")
    ts_mod = pytest.importorskip("dnet_jax.training.state")
    optax = pytest.importorskip("optax")
    depth = reference["weights"]["depth"]
    params = {"depth": depth["params"], "pose": {}}
    stats = {"depth": depth["batch_stats"], "pose": {}}
    state = ts_mod.TrainState(
        step=jnp.array(5, jnp.int32),
        params=params,
        batch_stats=stats,
        opt_state=optax.sgd(1e-3).init(params),
        key=jax.random.PRNGKey(0),
    )
    ck = ckpt_mod.Checkpointer(tmp_path / "run" / "models")
    ck.save(5, state, {"config": {"height": 192, "width": 640}})
    ck.close()
    w = load_weights(tmp_path / "run")
    assert w["meta"]["num_layers"] == 18 and w["meta"]["dcp"] is True and w["pose"] is None
    assert w["meta"]["height"] == 192
    a, b = _leaves(depth), _leaves(w["depth"])
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
