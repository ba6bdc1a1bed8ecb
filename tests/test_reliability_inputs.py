"""Bad-input sweep: every entry point, every kind of bad input, one table (``CASES``, the record).

Entry points: the ``train``, ``evaluate``, ``predict``, ``convert`` and ``export_gt`` command lines
(their ``main(argv)`` in-process with the captured stderr; rows marked ``sub`` also run as a real
``python -m`` subprocess, to show that no traceback reaches the terminal), the ``dgc`` and
``inference`` Python APIs, and ``train-resume`` (the checkpoint restore ``train`` runs at start-up).

Each row expects one of:

* ``error``: exit code 2 (or, for an API, a ValueError / FileNotFoundError) with ONE ``error:``
  line last on stderr that contains every needle (the file, flag or value at fault), and no
  ``Traceback``;
* ``flagged``: a result whose validity flag is False, with finite values (DGC ``valid``,
  ``units=relative``);
* ``ok``: the input is legitimately usable (e.g. a grayscale image is replicated to RGB) and the
  outputs are finite.

The inputs are built here from scratch: a tiny synthetic KITTI-layout dataset, random DNet weights,
torch-format ``.pth`` files written by a minimal writer of the legacy format (the reference
ResNet-18 ``.pth`` fixture is used for the architecture-mismatch rows).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import io
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 192
ERROR_LINE = re.compile(r"^(python -m dnet_jax\.[\w.]+: )?error: ")


# ------------------------------------------------------------------------------------------
# A minimal writer of torch's legacy .pth format (magic, protocol, sys-info, object, storage keys,
# then per storage an int64 element count and its bytes; tensors as _rebuild_tensor_v2 calls).


class _Global:
    """Pickled as GLOBAL ``module.name``."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def __call__(self, *a):  # pickle wants reduce functions callable; never called here
        raise AssertionError


class _Storage:
    def __init__(self, key: str, flat: np.ndarray):
        self.key, self.flat = key, np.ascontiguousarray(flat, np.float32).reshape(-1)


class _Tensor:
    def __init__(self, storage: _Storage, shape):
        self.storage, self.shape = storage, tuple(shape)

    def __reduce__(self):
        stride = tuple(int(np.prod(self.shape[i + 1 :])) for i in range(len(self.shape)))
        return (
            _Global("torch._utils", "_rebuild_tensor_v2"),
            (self.storage, 0, self.shape, stride, False, collections.OrderedDict()),
        )


class _Pickler(pickle._Pickler):
    def save(self, obj, save_persistent_id=True):
        if isinstance(obj, _Global):
            self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
            return
        super().save(obj, save_persistent_id)

    def persistent_id(self, obj):
        if isinstance(obj, _Storage):
            return ("storage", _Global("torch", "FloatStorage"), obj.key, "cpu", obj.flat.size)
        return None


def write_legacy_pth(path: Path, state: dict) -> None:
    storages, obj = [], collections.OrderedDict()
    for k, v in state.items():
        if isinstance(v, np.ndarray):
            st = _Storage(str(len(storages)), v)
            storages.append(st)
            obj[k] = _Tensor(st, v.shape)
        else:
            obj[k] = v
    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(obj)
    with open(path, "wb") as f:
        for head in (
            0x1950A86A20F9469CFC6C,
            1001,
            {
                "protocol_version": 1001,
                "little_endian": True,
                "type_sizes": {"short": 2, "int": 4, "long": 4},
            },
        ):
            f.write(pickle.dumps(head, protocol=2))
        f.write(buf.getvalue())
        f.write(pickle.dumps([s.key for s in storages], protocol=2))
        for s in storages:
            f.write(np.int64(s.flat.size).tobytes() + s.flat.tobytes())


class _Payload:
    """Unpickling this runs ``os.system(cmd)``: what a malicious checkpoint carries."""

    def __init__(self, cmd: str):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def write_malicious_pth(path: Path, marker: Path) -> None:
    with open(path, "wb") as f:
        for head in (
            0x1950A86A20F9469CFC6C,
            1001,
            {"protocol_version": 1001, "little_endian": True},
        ):
            f.write(pickle.dumps(head, protocol=2))
        f.write(pickle.dumps({"encoder.conv1.weight": _Payload(f"touch {marker}")}, protocol=2))
        f.write(pickle.dumps([], protocol=2))


def resnet50_encoder_state(rng) -> dict:
    """torchvision ResNet-50 names and shapes under Monodepth2's ``encoder.`` prefix."""
    sd: dict = {}

    def conv(name, o, i, k):
        sd[f"encoder.{name}.weight"] = rng.normal(0, 0.05, (o, i, k, k)).astype(np.float32)

    def bn(name, c):
        for leaf, v in (
            ("weight", 1.0),
            ("bias", 0.0),
            ("running_mean", 0.0),
            ("running_var", 1.0),
        ):
            sd[f"encoder.{name}.{leaf}"] = np.full(c, v, np.float32)

    conv("conv1", 64, 3, 7), bn("bn1", 64)
    inplanes = 64
    for stage, (n, planes) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512)), start=1):
        for b in range(n):
            p = f"layer{stage}.{b}"
            conv(f"{p}.conv1", planes, inplanes, 1), bn(f"{p}.bn1", planes)
            conv(f"{p}.conv2", planes, planes, 3), bn(f"{p}.bn2", planes)
            conv(f"{p}.conv3", planes * 4, planes, 1), bn(f"{p}.bn3", planes * 4)
            if b == 0:
                (
                    conv(f"{p}.downsample.0", planes * 4, inplanes, 1),
                    bn(f"{p}.downsample.1", planes * 4),
                )
            inplanes = planes * 4
    return sd


# ------------------------------------------------------------------------------------------
# The world the rows draw their inputs from (built once per module, lazily).


def _random_depthnet(num_layers: int, seed: int = 0):
    import jax
    import jax.numpy as jnp
    from dnet_jax.models import DepthNet

    abstract = jax.eval_shape(
        DepthNet(num_layers, True).init, jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))
    )
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "var" in name or "scale" in name:
            return np.ones(leaf.shape, np.float32)
        if "kernel" in name:
            return (
                rng.standard_normal(leaf.shape) * np.sqrt(2.0 / np.prod(leaf.shape[:-1]))
            ).astype(np.float32)
        return np.zeros(leaf.shape, np.float32)

    return jax.tree_util.tree_map_with_path(fill, abstract)


def _truncate(path: Path, frac: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * frac)])


class World:
    def __init__(self, root: Path, fixtures: Path | None):
        from dnet_jax.data import synthetic

        self.root, self.fixtures = root, fixtures
        self.syn = root / "syn"
        synthetic.ensure_dataset(self.syn, drives=2, frames=4, height=H, width=W, workers=1)
        self.n = 0

    def tmp(self, name: str) -> Path:
        self.n += 1
        p = self.root / f"{self.n:03d}_{name}"
        p.mkdir()
        return p

    # --- datasets -------------------------------------------------------------------------
    def lines(self, split: str) -> list[str]:
        return (
            (self.syn / "splits" / "synthetic" / f"{split}_files.txt").read_text().split("\n")[:-1]
        )

    def syn_copy(self, name: str) -> Path:
        dst = self.tmp(name) / "syn"
        shutil.copytree(self.syn, dst)
        return dst

    def image(self, root: Path, line: str) -> Path:
        folder, frame, side = line.split()
        return (
            root / folder / f"image_0{2 if side == 'l' else 3}" / "data" / f"{int(frame):010d}.jpg"
        )

    def splits(self, name: str, **files: list[str]) -> Path:
        d = self.tmp(name) / "splits"
        (d / "synthetic").mkdir(parents=True)
        for split in ("train", "val", "test"):
            ls = files.get(split, self.lines(split))
            (d / "synthetic" / f"{split}_files.txt").write_text("\n".join(ls) + "\n")
        return d

    # --- weights --------------------------------------------------------------------------
    @functools.cached_property
    def weights(self) -> Path:
        from dnet_jax.weights.store import save_weights

        p = self.root / "weights18"
        save_weights(
            p,
            {
                "depth": _random_depthnet(18),
                "pose": None,
                "meta": {
                    "num_layers": 18,
                    "dcp": True,
                    "height": H,
                    "width": W,
                    "use_stereo": False,
                    "pose": None,
                },
            },
        )
        return p

    @functools.cached_property
    def weights50(self) -> Path:
        from dnet_jax.weights.store import save_weights

        p = self.root / "weights50"
        save_weights(
            p,
            {
                "depth": _random_depthnet(50),
                "pose": None,
                "meta": {
                    "num_layers": 50,
                    "dcp": True,
                    "height": H,
                    "width": W,
                    "use_stereo": False,
                    "pose": None,
                },
            },
        )
        return p

    def truncated_weights(self) -> Path:
        """A copy of ``weights`` whose biggest array file lost its second half."""
        dst = self.tmp("trunc_orbax") / "weights"
        shutil.copytree(self.weights, dst)
        _truncate(max((p for p in dst.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size))
        return dst

    def pth_folder(self, name: str, encoder=None, depth=None) -> Path:
        d = self.tmp(name) / "pth"
        d.mkdir()
        for fname, src in (("encoder.pth", encoder), ("depth.pth", depth)):
            if isinstance(src, Path):
                shutil.copy(src, d / fname)
            elif callable(src):
                src(d / fname)
        return d

    def reference_pth(self, name: str) -> Path:
        if self.fixtures is None:
            pytest.skip("the reference .pth fixtures are absent")
        ref = self.fixtures / "dnet_reference"
        return self.pth_folder(name, ref / "encoder.pth", ref / "depth.pth")

    def truncated_pth(self, fmt: str) -> Path:
        if fmt == "legacy":

            def enc(p):
                write_legacy_pth(
                    p,
                    {
                        "encoder.conv1.weight": np.ones((64, 3, 7, 7), np.float32),
                        "encoder.bn1.weight": np.ones(64, np.float32),
                    },
                )
                _truncate(p, 0.6)

            return self.pth_folder("trunc_legacy", enc, enc)
        if self.fixtures is None:
            pytest.skip("the reference .pth fixtures are absent")
        d = self.reference_pth("trunc_zip")
        shutil.copy(self.fixtures / "torch_zip" / "depth.pth", d / "depth.pth")
        _truncate(d / "depth.pth", 0.5)
        return d

    def malicious_pth(self) -> Path:
        d = self.tmp("malicious") / "pth"
        d.mkdir()
        self.marker = d.parent / "PWNED"
        write_malicious_pth(d / "encoder.pth", self.marker)
        write_malicious_pth(d / "depth.pth", self.marker)
        return d

    # --- images ---------------------------------------------------------------------------
    def img(self, kind: str) -> Path:
        d = self.tmp("img_" + kind)
        rng = np.random.default_rng(0)
        rgb = (rng.random((H * 2, W * 2, 3)) * 255).astype(np.uint8)
        if kind == "missing":
            return d / "missing.jpg"
        if kind == "zero":
            (d / "zero.jpg").write_bytes(b"")
            return d / "zero.jpg"
        if kind in ("trunc_jpg", "trunc_png"):
            p = d / ("t.jpg" if kind == "trunc_jpg" else "t.png")
            cv2.imwrite(str(p), rgb)
            _truncate(p)
            return p
        if kind == "gray":
            cv2.imwrite(str(d / "gray.png"), rgb[..., 0])
            return d / "gray.png"
        if kind == "png16":
            cv2.imwrite(str(d / "deep.png"), rgb.astype(np.uint16) * 257)
            return d / "deep.png"
        if kind == "odd_size":
            cv2.imwrite(str(d / "odd.jpg"), rgb[:53, :77])
            return d / "odd.jpg"
        raise KeyError(kind)


# ------------------------------------------------------------------------------------------
# Argument builders.


def train_args(w: World, name: str, *extra, data=None, splits=None) -> list[str]:
    log = w.tmp("train_" + name)
    args = [
        "--data_path",
        str(data or w.syn),
        "--height",
        str(H),
        "--width",
        str(W),
        "--batch_size",
        "2",
        "--steps",
        "1",
        "--log_dir",
        str(log),
        "--num_workers",
        "1",
        "--no_progress",
        "--weights_init",
        "scratch",
        *extra,
    ]
    if splits is not None:
        args += ["--splits_dir", str(splits)]
    return args


def eval_ext(w: World, name: str, disp_fn=None, *extra, data=None, splits=None) -> list[str]:
    d = w.tmp("eval_" + name)
    n = len(w.lines("test"))
    disps = np.full((n, H, W), 0.1, np.float32)
    if disp_fn is not None:
        disp_fn(disps)
    np.save(d / "disps.npy", disps)
    args = [
        "--data_path",
        str(data or w.syn),
        "--ext_disp_to_eval",
        str(d / "disps.npy"),
        "--out_dir",
        str(d / "out"),
        "--quiet",
        *extra,
    ]
    if splits is not None:
        args += ["--splits_dir", str(splits)]
    return args


def eval_net(w: World, name: str, weights: Path, *extra, data=None) -> list[str]:
    return [
        "--data_path",
        str(data or w.syn),
        "--load_weights_folder",
        str(weights),
        "--quiet",
        "--out_dir",
        str(w.tmp("evalnet_" + name) / "out"),
        *extra,
    ]


def predict_args(w: World, image: Path, *extra, weights=None) -> list[str]:
    return [
        "--image_path",
        str(image),
        "--load_weights_folder",
        str(weights or w.weights),
        "--no_progress",
        "--out_dir",
        str(w.tmp("pred") / "out"),
        *extra,
    ]


def convert_args(w: World, folder: Path, *extra) -> list[str]:
    return ["--load_weights_folder", str(folder), "--out", str(w.tmp("conv") / "ckpt"), *extra]


def set_frame0(value):
    def fn(d):
        d[0, 10:20, 30:60] = value

    return fn


def without_calib_key(w: World, key: str) -> Path:
    root = w.syn_copy("calib")
    for c in root.glob("*/calib_cam_to_cam.txt"):
        c.write_text(
            "".join(ln + "\n" for ln in c.read_text().splitlines() if not ln.startswith(key + ":"))
        )
    return root


def corrupt_images(w: World, how: str) -> Path:
    root = w.syn_copy(how)
    for p in root.rglob("image_0*/data/*.jpg"):
        if how == "zero":
            p.write_bytes(b"")
        else:
            _truncate(p)
    return root


def missing_target_frame(w: World) -> tuple[Path, Path]:
    root = w.syn_copy("missing_frame")
    victim = w.image(root, w.lines("train")[0])
    victim.unlink()
    return root, victim


def bad_velodyne(w: World) -> tuple[Path, Path]:
    """A copy whose drives have no exact-truth folder (so ground truth comes from the velodyne
    scans) and whose first val scan holds 4001 floats."""
    root = w.syn_copy("velodyne")
    for t in root.glob("*/*/truth"):
        shutil.rmtree(t)
    folder, frame, _ = w.lines("val")[0].split()
    scan = root / folder / "velodyne_points" / "data" / f"{int(frame):010d}.bin"
    scan.write_bytes(np.ones(4001, np.float32).tobytes())
    return root, scan


def eigen_split_of(w: World, root: Path) -> Path:
    d = w.tmp("eigen") / "splits"
    (d / "eigen").mkdir(parents=True)
    (d / "eigen" / "test_files.txt").write_text("\n".join(w.lines("val")[:2]) + "\n")
    return d


# ------------------------------------------------------------------------------------------
# Checks of 'ok' / 'flagged' outcomes.


def predict_outputs_finite(w: World, argv, out: str, err: str):
    out_dir = Path(argv[argv.index("--out_dir") + 1])
    npys = list(out_dir.glob("*_depth*.npy"))
    assert npys and all(np.isfinite(np.load(p)).all() for p in npys)
    frame_lines = [ln for ln in out.splitlines() if ln.startswith("frame=")]
    assert len(frame_lines) == len(npys)
    return frame_lines


def predict_flagged(w, argv, out, err):
    lines = predict_outputs_finite(w, argv, out, err)
    assert all(
        "valid=False" in ln and "units=relative" in ln and "scale=1.0000" in ln for ln in lines
    ), lines


def eval_metrics_equal_masked_truth(w: World, argv, out, err):
    """Bad ground-truth values are no measurements: the metrics equal those of the same truth with
    those pixels set to 0 (Monodepth2's 'no data'), computed by a second evaluation."""
    out_dir = Path(argv[argv.index("--out_dir") + 1])
    got = json.loads((out_dir / "metrics.json").read_text())["metrics"]
    assert all(np.isfinite(v) for v in got.values()), got
    from dnet_jax import evaluate

    splits = Path(argv[argv.index("--splits_dir") + 1])
    with np.load(splits / "synthetic" / "gt_depths.npz", allow_pickle=True) as z:
        gt = [np.asarray(g, np.float32) for g in z["data"]]
    gt = [np.where(np.isfinite(g) & (g > 0), g, 0).astype(np.float32) for g in gt]
    clean = w.splits("clean")
    np.savez(clean / "synthetic" / "gt_depths.npz", data=np.array(gt, dtype=object))
    argv2 = list(argv)
    argv2[argv2.index("--splits_dir") + 1] = str(clean)
    argv2[argv2.index("--out_dir") + 1] = str(out_dir.parent / "clean_out")
    assert evaluate.main(argv2) == 0
    want = json.loads((out_dir.parent / "clean_out" / "metrics.json").read_text())["metrics"]
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-9), k


def gt_with(w: World, value) -> Path:
    from dnet_jax.data import synthetic

    splits = w.splits("gt")
    gt = [
        synthetic.load_truth(w.syn, ln.split()[0], int(ln.split()[1]))["depth"].astype(np.float32)
        for ln in w.lines("test")
    ]
    gt[0][30:40, 40:100] = value
    np.savez(splits / "synthetic" / "gt_depths.npz", data=np.array(gt, dtype=object))
    return splits


# ------------------------------------------------------------------------------------------
# API calls (dgc, inference).

KITTI_K = np.array([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1]], np.float32)


def plane_depth():
    """A road plane 1.65 m below the camera, closed at 50 m, in pixels of H x W with KITTI_K."""
    v = np.arange(H, dtype=np.float64)[:, None] + np.zeros((1, W))
    ry = (v - KITTI_K[1, 2]) / KITTI_K[1, 1]
    with np.errstate(divide="ignore"):
        d = np.where(ry > 0, 1.65 / np.where(ry > 0, ry, 1), np.inf)
    return np.minimum(d, 50.0).astype(np.float32)[None]


def dgc_call(depth_edit=None, K=KITTI_K, cam_height=1.65):
    def call(w):
        from dnet_jax import dgc

        depth = plane_depth()
        if depth_edit is not None:
            depth_edit(depth)
        return dgc.dgc_scale(depth, K, cam_height)

    return call


def dgc_flagged(reason_bit_name: str):
    def check(res):
        from dnet_jax import dgc

        bit = getattr(dgc, reason_bit_name)
        assert not bool(res.valid[0]) and int(res.reason[0]) & bit, (res.valid, res.reason)
        assert float(res.scale[0]) == dgc.INVALID_SCALE
        for x in (res.scale, res.cam_height_est, res.ground_ratio):
            assert np.isfinite(np.asarray(x)).all()

    return check


def dgc_loss_nan(w):
    import jax
    from dnet_jax import dgc

    depth = plane_depth()
    depth[0, 40:50, 10:30] = np.nan
    (loss, aux), grad = jax.value_and_grad(
        lambda d: dgc.dgc_scale_loss(d, KITTI_K, 1.65), has_aux=True
    )(depth)
    return loss, aux, grad


def dgc_loss_flagged(res):
    loss, aux, grad = res
    assert np.isfinite(float(loss)) and float(loss) == 0.0
    assert not bool(aux.valid[0])
    assert np.isfinite(np.asarray(grad)).all()


def infer_call(image=None, K=KITTI_K, cam_height=1.65, weights=None):
    def call(w):
        from dnet_jax.inference.predictor import make_predictor

        if weights is not None:
            return make_predictor(weights(w))
        from dnet_jax.weights.store import load_weights

        p = _shared_predictor_from(load_weights(w.weights))
        x = np.zeros((H, W, 3), np.uint8) if image is None else image
        return p(x, K=K, cam_height=cam_height)

    return call


def infer_flagged(res):
    assert not bool(res["dgc"].valid[0])
    for k in ("disp", "depth", "depth_metric"):
        assert np.isfinite(np.asarray(res[k])).all(), k
    np.testing.assert_array_equal(np.asarray(res["depth_metric"]), np.asarray(res["depth"]))


def resume_past_truncated_step(w: World):
    """What ``train`` does on start-up (``Checkpointer.restore_latest``) when the newest training
    checkpoint is truncated: it walks back to the previous step, saying so."""
    import contextlib
    import jax
    from dnet_jax.training.checkpoint import Checkpointer

    d = w.tmp("resume") / "models"

    def state(k):
        return {"step": np.int32(k), "w": np.full((256, 64), float(k), np.float32)}

    ckpt = Checkpointer(d)
    for k in (1, 2):
        ckpt.save(k, state(k), {"step": k})
    ckpt.close()
    _truncate(max((p for p in (d / "2").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size))
    err = io.StringIO()
    ckpt = Checkpointer(d)
    with contextlib.redirect_stderr(err):
        out = ckpt.restore_latest(
            jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), state(0))
        )
    ckpt.close()
    return out, err.getvalue(), d


def resumed_from_previous(res):
    (state, meta, step), err, d = res
    assert step == 1 == meta["step"] and float(np.asarray(state["w"])[0, 0]) == 1.0
    warning = err.strip().splitlines()[-1]
    assert (
        warning.startswith(f"warning: checkpoint step 2 under {d} is unreadable")
        and "Traceback" not in err
    )
    return f"resumed from step 1; {warning[:120]}"


# ------------------------------------------------------------------------------------------
# The table.


@dataclasses.dataclass
class Case:
    id: str
    entry: str  # train | evaluate | predict | convert | export_gt | dgc | inference | train-resume
    inp: Callable[[World], Any]  # argv (CLIs) or a callable(World) (APIs)
    expect: str  # error | flagged | ok
    needles: Callable[[World, Any], list[str]] | tuple = ()
    check: Callable | None = None
    sub: bool = False  # also run as a subprocess


def N(*xs):
    """Needles that are fixed strings."""
    return lambda w, argv: list(xs)


def arg(flag):
    return lambda w, argv: [argv[argv.index(flag) + 1]]


CASES = [
    # ---- images ---------------------------------------------------------------------------
    Case(
        "missing image file",
        "predict",
        lambda w: predict_args(w, w.img("missing")),
        "error",
        lambda w, a: [a[1], "does not exist"],
    ),
    Case(
        "missing image file (split names an absent frame)",
        "train",
        lambda w: (lambda r: train_args(w, "miss", data=r[0]) + ["#", str(r[1])])(
            missing_target_frame(w)
        ),
        "error",
        lambda w, a: [a[-1], "missing files"],
    ),
    Case(
        "zero-byte image",
        "predict",
        lambda w: predict_args(w, w.img("zero")),
        "error",
        lambda w, a: [a[1], "is empty"],
    ),
    Case(
        "zero-byte images",
        "train",
        lambda w: train_args(w, "zero", data=corrupt_images(w, "zero")),
        "error",
        N("image ", "is empty", ".jpg"),
    ),
    Case(
        "truncated JPEG",
        "predict",
        lambda w: predict_args(w, w.img("trunc_jpg")),
        "error",
        lambda w, a: [a[1], "truncated JPEG"],
        sub=True,
    ),
    Case(
        "truncated JPEGs",
        "train",
        lambda w: train_args(w, "trunc", data=corrupt_images(w, "trunc")),
        "error",
        N("image ", "truncated JPEG", ".jpg"),
    ),
    Case(
        "truncated JPEGs",
        "evaluate",
        lambda w: eval_net(w, "trunc", w.weights, data=corrupt_images(w, "trunc")),
        "error",
        N("image ", "truncated JPEG", ".jpg"),
    ),
    Case(
        "truncated PNG",
        "predict",
        lambda w: predict_args(w, w.img("trunc_png")),
        "error",
        lambda w, a: [a[1], "truncated PNG"],
    ),
    Case(
        "grayscale image",
        "predict",
        lambda w: predict_args(w, w.img("gray")),
        "ok",
        check=predict_outputs_finite,
    ),
    Case(
        "16-bit PNG",
        "predict",
        lambda w: predict_args(w, w.img("png16")),
        "ok",
        check=predict_outputs_finite,
    ),
    Case(
        "wrong-size image (53x77)",
        "predict",
        lambda w: predict_args(w, w.img("odd_size")),
        "ok",
        check=predict_outputs_finite,
    ),
    Case(
        "grayscale array",
        "inference",
        infer_call(image=np.zeros((H, W), np.uint8)),
        "error",
        N("(H, W, 3)", f"({H}, {W})"),
    ),
    Case(
        "float image in 0-255",
        "inference",
        infer_call(image=np.full((H, W, 3), 200.0, np.float32)),
        "error",
        N("[0, 1]", "200"),
    ),
    Case(
        "image with NaN",
        "inference",
        infer_call(image=np.full((H, W, 3), np.nan, np.float32)),
        "error",
        N("NaN"),
    ),
    # ---- data layout ----------------------------------------------------------------------
    Case(
        "split line with too few fields",
        "train",
        lambda w: train_args(
            w, "fields", splits=w.splits("fields", train=["2030_01_01/only_a_folder"])
        ),
        "error",
        N("train_files.txt", "2030_01_01/only_a_folder", "expected 'folder frame [side]'"),
    ),
    Case(
        "split line with too few fields",
        "evaluate",
        lambda w: eval_ext(
            w,
            "fields",
            None,
            splits=w.splits(
                "fields", test=["2030_01_02/2030_01_02_drive_0002_sync"] + w.lines("test")[1:]
            ),
        ),
        "error",
        N(
            "test_files.txt",
            "line 1",
            "2030_01_02/2030_01_02_drive_0002_sync",
            "expected 'folder frame [side]'",
        ),
    ),
    Case(
        "split line naming a missing drive",
        "train",
        lambda w: train_args(
            w,
            "drive",
            splits=w.splits(
                "drive", train=["2030_01_01/2030_01_01_drive_0099_sync 1 l"] + w.lines("train")
            ),
        ),
        "error",
        N("2030_01_01_drive_0099_sync", "missing files"),
    ),
    Case(
        "split line naming a missing drive",
        "evaluate",
        lambda w: eval_ext(
            w,
            "drive",
            None,
            splits=w.splits(
                "drive", test=["2030_01_02/2030_01_02_drive_0099_sync 1 l"] + w.lines("test")[1:]
            ),
        ),
        "error",
        N("2030_01_02_drive_0099_sync", "does not exist"),
    ),
    Case(
        "calib file missing P_rect_02",
        "train",
        lambda w: train_args(
            w, "calib", "--use_calib_intrinsics", data=without_calib_key(w, "P_rect_02")
        ),
        "error",
        N("calib_cam_to_cam.txt", "P_rect_02"),
    ),
    Case(
        "calib file missing P_rect_02",
        "evaluate",
        lambda w: eval_ext(
            w,
            "calib",
            None,
            "--scaling",
            "dgc",
            "--dgc_intrinsics",
            "calib",
            data=without_calib_key(w, "P_rect_02"),
        ),
        "error",
        N("--dgc_intrinsics calib", "calib_cam_to_cam.txt", "P_rect_02"),
    ),
    Case(
        "velodyne file of the wrong length (val ground truth)",
        "train",
        lambda w: (lambda r: train_args(w, "velo", data=r[0]) + ["#", str(r[1])])(bad_velodyne(w)),
        "error",
        lambda w, a: [a[-1], "4001 floats"],
    ),
    Case(
        "velodyne file of the wrong length",
        "export_gt",
        lambda w: (
            lambda r: [
                "--data_path",
                str(r[0]),
                "--split",
                "eigen",
                "--splits_dir",
                str(eigen_split_of(w, r[0])),
                "#",
                str(r[1]),
            ]
        )(bad_velodyne(w)),
        "error",
        lambda w, a: [a[-1], "4001 floats"],
    ),
    # ---- geometry -------------------------------------------------------------------------
    Case(
        "depth with NaN",
        "dgc",
        dgc_call(lambda d: d.__setitem__((0, 50, 20), np.nan)),
        "flagged",
        check=dgc_flagged("REASON_BAD_DEPTH"),
    ),
    Case(
        "depth with inf",
        "dgc",
        dgc_call(lambda d: d.__setitem__((0, 50, 20), np.inf)),
        "flagged",
        check=dgc_flagged("REASON_BAD_DEPTH"),
    ),
    Case(
        "depth with negative values",
        "dgc",
        dgc_call(lambda d: d.__setitem__((0, 50, slice(0, 40)), -3.0)),
        "flagged",
        check=dgc_flagged("REASON_BAD_DEPTH"),
    ),
    Case("depth with NaN (training loss)", "dgc", dgc_loss_nan, "flagged", check=dgc_loss_flagged),
    Case(
        "K singular",
        "dgc",
        dgc_call(K=np.zeros((3, 3), np.float32)),
        "flagged",
        check=dgc_flagged("REASON_BAD_K"),
    ),
    Case(
        "K with NaN",
        "dgc",
        dgc_call(K=np.full((3, 3), np.nan, np.float32)),
        "flagged",
        check=dgc_flagged("REASON_BAD_K"),
    ),
    Case(
        "K of the wrong shape (2x3)",
        "dgc",
        dgc_call(K=np.ones((2, 3), np.float32)),
        "error",
        N("K", "(2, 3)"),
    ),
    Case("camera height 0", "dgc", dgc_call(cam_height=0.0), "error", N("camera height", "0.0")),
    Case(
        "camera height -1.65",
        "dgc",
        dgc_call(cam_height=-1.65),
        "error",
        N("camera height", "-1.65"),
    ),
    Case(
        "camera height NaN",
        "dgc",
        dgc_call(cam_height=float("nan")),
        "error",
        N("camera height", "nan"),
    ),
    Case(
        "K singular",
        "inference",
        infer_call(K=np.zeros((3, 3), np.float32)),
        "flagged",
        check=infer_flagged,
    ),
    Case(
        "K of the wrong shape (3x4)",
        "inference",
        infer_call(K=np.ones((3, 4), np.float32)),
        "error",
        N("K must be 3x3 or 4x4", "(3, 4)"),
    ),
    Case(
        "camera height 0", "inference", infer_call(cam_height=0.0), "error", N("cam_height", "0.0")
    ),
    Case(
        "K singular (--intrinsics 0 0 0 0)",
        "predict",
        lambda w: predict_args(w, w.img("odd_size"), "--intrinsics", "0", "0", "0", "0"),
        "flagged",
        check=predict_flagged,
    ),
    Case(
        "K with NaN (--intrinsics nan ...)",
        "predict",
        lambda w: predict_args(w, w.img("odd_size"), "--intrinsics", "nan", "100", "40", "20"),
        "flagged",
        check=predict_flagged,
    ),
    Case(
        "camera height 0",
        "predict",
        lambda w: predict_args(w, w.img("odd_size"), "--cam_height", "0"),
        "error",
        N("--cam_height", "0.0"),
    ),
    Case(
        "camera height -1",
        "evaluate",
        lambda w: eval_ext(w, "camh", None, "--cam_height", "-1"),
        "error",
        N("--cam_height", "-1.0"),
    ),
    Case(
        "camera height 0",
        "train",
        lambda w: train_args(w, "camh", "--cam_height", "0"),
        "error",
        N("--cam_height", "0.0"),
    ),
    Case(
        "predicted disparity with NaN",
        "evaluate",
        lambda w: eval_ext(w, "nan", set_frame0(np.nan)),
        "error",
        lambda w, a: [a[a.index("--ext_disp_to_eval") + 1], "frame 0", "NaN"],
        sub=True,
    ),
    Case(
        "predicted disparity with inf",
        "evaluate",
        lambda w: eval_ext(w, "inf", set_frame0(np.inf)),
        "error",
        lambda w, a: [a[a.index("--ext_disp_to_eval") + 1], "frame 0", "inf"],
    ),
    Case(
        "predicted disparity negative",
        "evaluate",
        lambda w: eval_ext(w, "neg", set_frame0(-0.1)),
        "error",
        lambda w, a: [a[a.index("--ext_disp_to_eval") + 1], "frame 0", "negative"],
    ),
    Case(
        "predicted disparity all zero",
        "evaluate",
        lambda w: eval_ext(w, "zero", lambda d: d.fill(0.0)),
        "error",
        N("frame 0", "no positive value"),
    ),
    Case(
        "ground-truth depth with NaN",
        "evaluate",
        lambda w: eval_ext(w, "gtnan", None, splits=gt_with(w, np.nan)),
        "ok",
        check=eval_metrics_equal_masked_truth,
    ),
    Case(
        "ground-truth depth with inf",
        "evaluate",
        lambda w: eval_ext(w, "gtinf", None, splits=gt_with(w, np.inf)),
        "ok",
        check=eval_metrics_equal_masked_truth,
    ),
    Case(
        "ground-truth depth negative",
        "evaluate",
        lambda w: eval_ext(w, "gtneg", None, splits=gt_with(w, -5.0)),
        "ok",
        check=eval_metrics_equal_masked_truth,
    ),
    # ---- checkpoints ----------------------------------------------------------------------
    Case(
        "truncated orbax checkpoint",
        "predict",
        lambda w: predict_args(w, w.img("odd_size"), weights=w.truncated_weights()),
        "error",
        lambda w, a: [a[a.index("--load_weights_folder") + 1]],
        sub=True,
    ),
    Case(
        "truncated orbax checkpoint",
        "evaluate",
        lambda w: eval_net(w, "trunc_ckpt", w.truncated_weights()),
        "error",
        lambda w, a: [a[a.index("--load_weights_folder") + 1]],
        sub=True,
    ),
    Case(
        "truncated orbax checkpoint",
        "train",
        lambda w: train_args(w, "trunc_ckpt", "--load_weights_folder", str(w.truncated_weights())),
        "error",
        lambda w, a: [a[a.index("--load_weights_folder") + 1]],
    ),
    Case(
        "truncated orbax checkpoint",
        "inference",
        infer_call(weights=lambda w: w.truncated_weights()),
        "error",
        N("weights", "trunc_orbax"),
    ),
    Case(
        "truncated newest training checkpoint (resume)",
        "train-resume",
        resume_past_truncated_step,
        "flagged",
        check=resumed_from_previous,
    ),
    Case(
        "truncated .pth (legacy)",
        "convert",
        lambda w: convert_args(w, w.truncated_pth("legacy")),
        "error",
        N("encoder.pth", "truncated"),
    ),
    Case(
        "truncated .pth (zip)",
        "convert",
        lambda w: convert_args(w, w.truncated_pth("zip")),
        "error",
        N("depth.pth", "zip"),
    ),
    Case(
        "truncated .pth (legacy)",
        "predict",
        lambda w: predict_args(w, w.img("odd_size"), weights=w.truncated_pth("legacy")),
        "error",
        N("encoder.pth", "truncated"),
    ),
    Case(
        ".pth with a foreign global (os.system)",
        "convert",
        lambda w: convert_args(w, w.malicious_pth()),
        "error",
        N("encoder.pth", "refusing to load global", "system"),
        sub=True,
    ),
    Case(
        ".pth with a foreign global (os.system)",
        "evaluate",
        lambda w: eval_net(w, "malicious", w.malicious_pth()),
        "error",
        N("encoder.pth", "refusing to load global", "system"),
    ),
    Case(
        ".pth with a foreign global (os.system)",
        "train",
        lambda w: train_args(w, "malicious", "--load_weights_folder", str(w.malicious_pth())),
        "error",
        N("encoder.pth", "refusing to load global", "system"),
    ),
    Case(
        "ResNet-50 weights into a ResNet-18 config",
        "train",
        lambda w: train_args(
            w, "r50", "--num_layers", "18", "--load_weights_folder", str(w.weights50)
        ),
        "error",
        N("--load_weights_folder", "weights50", "--num_layers 18"),
    ),
    Case(
        "ResNet-50 weights into a ResNet-18 config",
        "evaluate",
        lambda w: eval_net(w, "r50", w.weights50, "--num_layers", "18"),
        "error",
        N("weights50", "ResNet-50", "num_layers=18"),
    ),
    Case(
        "ResNet-50 .pth into --num_layers 18",
        "convert",
        lambda w: convert_args(
            w,
            w.pth_folder(
                "r50pth",
                lambda p: write_legacy_pth(p, resnet50_encoder_state(np.random.default_rng(0))),
                w.reference_pth("r18") / "depth.pth",
            ),
            "--num_layers",
            "18",
        ),
        "error",
        N("encoder.pth", "different architecture", "--num_layers"),
    ),
    Case(
        "ResNet-18 .pth into --num_layers 50",
        "convert",
        lambda w: convert_args(w, w.reference_pth("r18to50"), "--num_layers", "50"),
        "error",
        N("encoder.pth", "does not match this architecture"),
    ),
    # ---- flags ----------------------------------------------------------------------------
    Case(
        "--height 100 (not a multiple of 32)",
        "train",
        lambda w: train_args(w, "h100", "--height", "100"),
        "error",
        N("--height 100", "multiple of 32", "96 or 128"),
        sub=True,
    ),
    Case(
        "--width 200 (not a multiple of 32)",
        "predict",
        lambda w: predict_args(w, w.img("odd_size"), "--width", "200"),
        "error",
        N("--height/--width", "width 200", "192 or 224"),
    ),
    Case(
        "--height 100 (not a multiple of 32)",
        "evaluate",
        lambda w: eval_net(w, "h100", w.weights, "--height", "100"),
        "error",
        N("--height/--width", "height 100", "96 or 128"),
    ),
    Case(
        "image of 100x192 (not a multiple of 32)",
        "inference",
        infer_call(image=np.zeros((100, W, 3), np.uint8)),
        "error",
        N("100x192", "96 or 128"),
    ),
]


# ------------------------------------------------------------------------------------------
# The runner.


@pytest.fixture(scope="module")
def world(tmp_path_factory, request):
    fixtures = None
    try:
        fixtures = request.getfixturevalue("fixtures_dir")
    except pytest.skip.Exception:
        pass
    return World(tmp_path_factory.mktemp("bad_inputs"), fixtures)


@pytest.fixture(scope="module", autouse=True)
def shared_predict_compile():
    """``predict`` builds a new jitted predictor per call; the rows share one per weights file so
    the network compiles once (the predictor is the real one, only reused)."""
    import dnet_jax.inference.predictor as inference

    original = inference.make_predictor

    def cached(weights, **kw):
        meta = weights.get("meta", {}) if isinstance(weights, dict) else {}
        if (
            kw == {"min_depth": 0.1, "max_depth": 100.0}
            and meta.get("num_layers") == 18
            and meta.get("height") == H
            and meta.get("width") == W
        ):
            return _shared_predictor_from(weights)
        return original(weights, **kw)

    inference.make_predictor = cached
    yield
    inference.make_predictor = original


_PREDICTORS: dict = {}


def _shared_predictor_from(weights):
    from dnet_jax.inference.predictor import Predictor

    if "p" not in _PREDICTORS:
        _PREDICTORS["p"] = Predictor(weights["depth"], num_layers=18, dcp=True)
    return _PREDICTORS["p"]


MAINS = {
    "train": "dnet_jax.train",
    "evaluate": "dnet_jax.evaluate",
    "predict": "dnet_jax.predict",
    "convert": "dnet_jax.convert",
    "export_gt": "dnet_jax.data.export_gt",
}


def _check_error_text(err: str, needles: list[str]):
    assert "Traceback" not in err, err[-3000:]
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines, "no message on stderr"
    last = lines[-1]
    assert ERROR_LINE.match(last), f"last stderr line is not 'error: ...': {last!r}"
    assert sum(bool(ERROR_LINE.match(ln)) for ln in lines) == 1, err[-2000:]
    for n in needles:
        assert n in last, f"{n!r} not in {last!r}"
    return last


def _split_marker(argv):
    """Rows may append ``# <path>`` to remember a needle; it is not passed to the command."""
    return argv[: argv.index("#")] if "#" in argv else argv


RESULTS: list[dict] = []


@pytest.mark.parametrize("case", CASES, ids=[f"{c.entry}: {c.id}" for c in CASES])
def test_bad_input(case: Case, world: World, capsys, tmp_path):
    import importlib

    inp = case.inp(world) if case.entry in MAINS else case.inp
    needles = case.needles(world, inp) if callable(case.needles) else list(case.needles)
    record = {"entry": case.entry, "input": case.id, "expect": case.expect}
    if case.entry in MAINS:
        argv = _split_marker(inp)
        main = importlib.import_module(MAINS[case.entry]).main
        capsys.readouterr()
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse
            rc = e.code
        out, err = capsys.readouterr()
        if case.expect == "error":
            assert rc == 2, (rc, err[-2000:])
            record["message"] = _check_error_text(err, needles)
        else:
            assert rc == 0, err[-3000:]
            assert "Traceback" not in err
            case.check(world, argv, out, err)
            record["message"] = (out.strip().splitlines() or [""])[-1][:160]
        if case.sub:
            env = dict(
                os.environ,
                JAX_PLATFORMS="cpu",
                PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
            )
            again = case.inp(world)  # fresh inputs (outputs of the first run must not exist)
            p = subprocess.run(
                [sys.executable, "-m", MAINS[case.entry], *_split_marker(again)],
                capture_output=True,
                text=True,
                env=env,
                cwd=REPO,
                timeout=300,
            )
            assert p.returncode == 2, p.stderr[-3000:]
            _check_error_text(
                p.stderr,
                case.needles(world, again) if callable(case.needles) else list(case.needles),
            )
            record["subprocess"] = "exit 2, one error line, no traceback"
        if getattr(world, "marker", None) is not None:
            assert not world.marker.exists(), "the malicious pickle ran its payload"
    else:
        if case.expect == "error":
            with pytest.raises((ValueError, FileNotFoundError)) as ei:
                inp(world)
            msg = str(ei.value)
            assert "\n" not in msg.strip(), msg
            for n in needles:
                assert n in msg, f"{n!r} not in {msg!r}"
            record["message"] = f"{type(ei.value).__name__}: {msg}"
        else:
            res = inp(world)
            note = case.check(res)
            record["message"] = note or (
                "valid=False, finite values" if case.expect == "flagged" else "ok"
            )
    RESULTS.append(record)


def test_write_the_record(tmp_path_factory):
    """The table's outcomes as JSON (for the README's Reliability section); runs last."""
    if not RESULTS:
        pytest.skip("no row ran")
    out = tmp_path_factory.getbasetemp() / "bad_inputs_record.json"
    out.write_text(json.dumps(RESULTS, indent=1))
    print(f"\n{len(RESULTS)} bad-input rows -> {out}")
