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
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest

from _train_helpers import run_module, subprocess_env, tiny_train_args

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
    from dnet_jax.models import random_depth_variables

    return random_depth_variables(num_layers, True, seed)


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
    def random_weights(self, num_layers: int) -> Path:
        """Random DNet depth weights (ResNet-``num_layers``, H x W) saved under ``root``."""
        from dnet_jax.weights.store import save_weights

        p = self.root / f"weights{num_layers}"
        meta = dict(num_layers=num_layers, dcp=True, height=H, width=W, use_stereo=False, pose=None)
        save_weights(p, {"depth": _random_depthnet(num_layers), "pose": None, "meta": meta})
        return p

    @functools.cached_property
    def weights(self) -> Path:
        return self.random_weights(18)

    @functools.cached_property
    def weights50(self) -> Path:
        return self.random_weights(50)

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
    args = tiny_train_args(
        data or w.syn,
        w.tmp("train_" + name),
        *extra,
        module=False,
        height=H,
        width=W,
        steps=1,
        num_workers=1,
    )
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


def equals_masked_truth(w: World, argv, out, err):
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
    needles: tuple = ()  # strings, or callables (World, argv) -> string
    check: Callable | None = None
    sub: bool = False  # also run as a subprocess


def error(entry: str, id: str, inp, needles: tuple, sub: bool = False) -> Case:
    """A row whose input must be refused with one ``error:`` line holding every needle."""
    return Case(id, entry, inp, "error", needles, sub=sub)


def ok(entry: str, id: str, inp, check: Callable) -> Case:
    return Case(id, entry, inp, "ok", check=check)


def flagged(entry: str, id: str, inp, check: Callable) -> Case:
    return Case(id, entry, inp, "flagged", check=check)


def arg(flag: str):
    """The needle that is the value of ``flag`` on the command line."""
    return lambda w, argv: argv[argv.index(flag) + 1]


def marked(w: World, argv) -> str:
    """The needle a row appended after ``#`` (the path of the bad file)."""
    return argv[-1]


def needles_of(case: Case, w: World, inp) -> list[str]:
    return [n(w, inp) if callable(n) else n for n in case.needles]


IMAGE, DISP, WEIGHTS = arg("--image_path"), arg("--ext_disp_to_eval"), arg("--load_weights_folder")
FOREIGN = ("encoder.pth", "refusing to load global", "system")
FIELDS = "expected 'folder frame [side]'"
BAD_DEPTH, BAD_K = dgc_flagged("REASON_BAD_DEPTH"), dgc_flagged("REASON_BAD_K")
# Bad intrinsics: singular, NaN, and of the wrong shapes.
K_SINGULAR, K_NAN = np.zeros((3, 3), np.float32), np.full((3, 3), np.nan, np.float32)
K_2X3, K_3X4 = np.ones((2, 3), np.float32), np.ones((3, 4), np.float32)


def on_image(kind: str, *extra, weights: Callable[[World], Path] | None = None):
    """``predict`` on ``World.img(kind)``; ``weights(w)`` replaces the default weights."""
    return lambda w: predict_args(w, w.img(kind), *extra, weights=weights and weights(w))


def predict_with(*extra, weights: Callable[[World], Path] | None = None):
    """``predict`` on the odd-size image with the flags ``extra`` (and weights)."""
    return on_image("odd_size", *extra, weights=weights)


def eval_with(name: str, *extra, weights=None, data=None):
    """``evaluate`` of the network ``weights(w)`` (else ``w.weights``) on ``data(w)`` (else the
    synthetic dataset)."""
    return lambda w: eval_net(
        w, name, weights(w) if weights else w.weights, *extra, data=data and data(w)
    )


def train_marked(name: str, broken: Callable[[World], tuple[Path, Path]]):
    """``train`` on the dataset ``broken(w)`` returns, with its bad file after ``#``."""

    def argv(w: World) -> list[str]:
        root, bad = broken(w)
        return train_args(w, name, data=root) + ["#", str(bad)]

    return argv


def export_gt_marked(w: World) -> list[str]:
    """``export_gt`` of an eigen split of ``bad_velodyne``'s dataset, its bad scan after ``#``."""
    root, scan = bad_velodyne(w)
    splits = eigen_split_of(w, root)
    return [
        "--data_path",
        str(root),
        "--split",
        "eigen",
        "--splits_dir",
        str(splits),
        "#",
        str(scan),
    ]


def train_corrupt(how: str):
    return lambda w: train_args(w, how, data=corrupt_images(w, how))


def train_split(name: str, *lines: str, rest: bool = False):
    """``train`` on a train split of ``lines`` (followed by the real ones if ``rest``)."""
    return lambda w: train_args(
        w, name, splits=w.splits(name, train=[*lines, *(w.lines("train") if rest else [])])
    )


def eval_split(name: str, first: str):
    """``evaluate`` on the test split with its first line replaced by ``first``."""
    return lambda w: eval_ext(
        w, name, None, splits=w.splits(name, test=[first, *w.lines("test")[1:]])
    )


def set_at(index, value):
    return lambda d: d.__setitem__(index, value)


def eval_disp(name: str, edit):
    return lambda w: eval_ext(w, name, edit)


def eval_gt(name: str, value):
    return lambda w: eval_ext(w, name, None, splits=gt_with(w, value))


def r50_pth(w: World) -> Path:
    """A ResNet-50 encoder ``.pth`` beside the reference ResNet-18 depth decoder."""
    state = resnet50_encoder_state(np.random.default_rng(0))
    return w.pth_folder(
        "r50pth", lambda p: write_legacy_pth(p, state), w.reference_pth("r18") / "depth.pth"
    )


CASES = [
    # ---- images ---------------------------------------------------------------------------
    error("predict", "missing image file", on_image("missing"), (IMAGE, "does not exist")),
    error(
        "train",
        "missing image file (split names an absent frame)",
        train_marked("miss", missing_target_frame),
        (marked, "missing files"),
    ),
    error("predict", "zero-byte image", on_image("zero"), (IMAGE, "is empty")),
    error("train", "zero-byte images", train_corrupt("zero"), ("image ", "is empty", ".jpg")),
    error("predict", "truncated JPEG", on_image("trunc_jpg"), (IMAGE, "truncated JPEG"), sub=True),
    error("train", "truncated JPEGs", train_corrupt("trunc"), ("image ", "truncated JPEG", ".jpg")),
    error(
        "evaluate",
        "truncated JPEGs",
        eval_with("trunc", data=lambda w: corrupt_images(w, "trunc")),
        ("image ", "truncated JPEG", ".jpg"),
    ),
    error("predict", "truncated PNG", on_image("trunc_png"), (IMAGE, "truncated PNG")),
    ok("predict", "grayscale image", on_image("gray"), predict_outputs_finite),
    ok("predict", "16-bit PNG", on_image("png16"), predict_outputs_finite),
    ok("predict", "wrong-size image (53x77)", on_image("odd_size"), predict_outputs_finite),
    error(
        "inference",
        "grayscale array",
        infer_call(image=np.zeros((H, W), np.uint8)),
        ("(H, W, 3)", f"({H}, {W})"),
    ),
    error(
        "inference",
        "float image in 0-255",
        infer_call(image=np.full((H, W, 3), 200.0, np.float32)),
        ("[0, 1]", "200"),
    ),
    error(
        "inference",
        "image with NaN",
        infer_call(image=np.full((H, W, 3), np.nan, np.float32)),
        ("NaN",),
    ),
    # ---- data layout ----------------------------------------------------------------------
    error(
        "train",
        "split line with too few fields",
        train_split("fields", "2030_01_01/only_a_folder"),
        ("train_files.txt", "2030_01_01/only_a_folder", FIELDS),
    ),
    error(
        "evaluate",
        "split line with too few fields",
        eval_split("fields", "2030_01_02/2030_01_02_drive_0002_sync"),
        ("test_files.txt", "line 1", "2030_01_02/2030_01_02_drive_0002_sync", FIELDS),
    ),
    error(
        "train",
        "split line naming a missing drive",
        train_split("drive", "2030_01_01/2030_01_01_drive_0099_sync 1 l", rest=True),
        ("2030_01_01_drive_0099_sync", "missing files"),
    ),
    error(
        "evaluate",
        "split line naming a missing drive",
        eval_split("drive", "2030_01_02/2030_01_02_drive_0099_sync 1 l"),
        ("2030_01_02_drive_0099_sync", "does not exist"),
    ),
    error(
        "train",
        "calib file missing P_rect_02",
        lambda w: train_args(
            w, "calib", "--use_calib_intrinsics", data=without_calib_key(w, "P_rect_02")
        ),
        ("calib_cam_to_cam.txt", "P_rect_02"),
    ),
    error(
        "evaluate",
        "calib file missing P_rect_02",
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
        ("--dgc_intrinsics calib", "calib_cam_to_cam.txt", "P_rect_02"),
    ),
    error(
        "train",
        "velodyne file of the wrong length (val ground truth)",
        train_marked("velo", bad_velodyne),
        (marked, "4001 floats"),
    ),
    error(
        "export_gt", "velodyne file of the wrong length", export_gt_marked, (marked, "4001 floats")
    ),
    # ---- geometry -------------------------------------------------------------------------
    flagged("dgc", "depth with NaN", dgc_call(set_at((0, 50, 20), np.nan)), BAD_DEPTH),
    flagged("dgc", "depth with inf", dgc_call(set_at((0, 50, 20), np.inf)), BAD_DEPTH),
    flagged(
        "dgc",
        "depth with negative values",
        dgc_call(set_at((0, 50, slice(0, 40)), -3.0)),
        BAD_DEPTH,
    ),
    flagged("dgc", "depth with NaN (training loss)", dgc_loss_nan, dgc_loss_flagged),
    flagged("dgc", "K singular", dgc_call(K=K_SINGULAR), BAD_K),
    flagged("dgc", "K with NaN", dgc_call(K=K_NAN), BAD_K),
    error("dgc", "K of the wrong shape (2x3)", dgc_call(K=K_2X3), ("K", "(2, 3)")),
    error("dgc", "camera height 0", dgc_call(cam_height=0.0), ("camera height", "0.0")),
    error("dgc", "camera height -1.65", dgc_call(cam_height=-1.65), ("camera height", "-1.65")),
    error("dgc", "camera height NaN", dgc_call(cam_height=float("nan")), ("camera height", "nan")),
    flagged("inference", "K singular", infer_call(K=K_SINGULAR), infer_flagged),
    error(
        "inference",
        "K of the wrong shape (3x4)",
        infer_call(K=K_3X4),
        ("K must be 3x3 or 4x4", "(3, 4)"),
    ),
    error("inference", "camera height 0", infer_call(cam_height=0.0), ("cam_height", "0.0")),
    flagged(
        "predict",
        "K singular (--intrinsics 0 0 0 0)",
        predict_with("--intrinsics", "0", "0", "0", "0"),
        predict_flagged,
    ),
    flagged(
        "predict",
        "K with NaN (--intrinsics nan ...)",
        predict_with("--intrinsics", "nan", "100", "40", "20"),
        predict_flagged,
    ),
    error("predict", "camera height 0", predict_with("--cam_height", "0"), ("--cam_height", "0.0")),
    error(
        "evaluate",
        "camera height -1",
        lambda w: eval_ext(w, "camh", None, "--cam_height", "-1"),
        ("--cam_height", "-1.0"),
    ),
    error(
        "train",
        "camera height 0",
        lambda w: train_args(w, "camh", "--cam_height", "0"),
        ("--cam_height", "0.0"),
    ),
    error(
        "evaluate",
        "predicted disparity with NaN",
        eval_disp("nan", set_frame0(np.nan)),
        (DISP, "frame 0", "NaN"),
        sub=True,
    ),
    error(
        "evaluate",
        "predicted disparity with inf",
        eval_disp("inf", set_frame0(np.inf)),
        (DISP, "frame 0", "inf"),
    ),
    error(
        "evaluate",
        "predicted disparity negative",
        eval_disp("neg", set_frame0(-0.1)),
        (DISP, "frame 0", "negative"),
    ),
    error(
        "evaluate",
        "predicted disparity all zero",
        eval_disp("zero", lambda d: d.fill(0.0)),
        ("frame 0", "no positive value"),
    ),
    ok("evaluate", "ground-truth depth with NaN", eval_gt("gtnan", np.nan), equals_masked_truth),
    ok("evaluate", "ground-truth depth with inf", eval_gt("gtinf", np.inf), equals_masked_truth),
    ok("evaluate", "ground-truth depth negative", eval_gt("gtneg", -5.0), equals_masked_truth),
    # ---- checkpoints ----------------------------------------------------------------------
    error(
        "predict",
        "truncated orbax checkpoint",
        predict_with(weights=World.truncated_weights),
        (WEIGHTS,),
        sub=True,
    ),
    error(
        "evaluate",
        "truncated orbax checkpoint",
        eval_with("trunc_ckpt", weights=World.truncated_weights),
        (WEIGHTS,),
        sub=True,
    ),
    error(
        "train",
        "truncated orbax checkpoint",
        lambda w: train_args(w, "trunc_ckpt", "--load_weights_folder", str(w.truncated_weights())),
        (WEIGHTS,),
    ),
    error(
        "inference",
        "truncated orbax checkpoint",
        infer_call(weights=World.truncated_weights),
        ("weights", "trunc_orbax"),
    ),
    flagged(
        "train-resume",
        "truncated newest training checkpoint (resume)",
        resume_past_truncated_step,
        resumed_from_previous,
    ),
    error(
        "convert",
        "truncated .pth (legacy)",
        lambda w: convert_args(w, w.truncated_pth("legacy")),
        ("encoder.pth", "truncated"),
    ),
    error(
        "convert",
        "truncated .pth (zip)",
        lambda w: convert_args(w, w.truncated_pth("zip")),
        ("depth.pth", "zip"),
    ),
    error(
        "predict",
        "truncated .pth (legacy)",
        predict_with(weights=lambda w: w.truncated_pth("legacy")),
        ("encoder.pth", "truncated"),
    ),
    error(
        "convert",
        ".pth with a foreign global (os.system)",
        lambda w: convert_args(w, w.malicious_pth()),
        FOREIGN,
        sub=True,
    ),
    error(
        "evaluate",
        ".pth with a foreign global (os.system)",
        eval_with("malicious", weights=World.malicious_pth),
        FOREIGN,
    ),
    error(
        "train",
        ".pth with a foreign global (os.system)",
        lambda w: train_args(w, "malicious", "--load_weights_folder", str(w.malicious_pth())),
        FOREIGN,
    ),
    error(
        "train",
        "ResNet-50 weights into a ResNet-18 config",
        lambda w: train_args(
            w, "r50", "--num_layers", "18", "--load_weights_folder", str(w.weights50)
        ),
        ("--load_weights_folder", "weights50", "--num_layers 18"),
    ),
    error(
        "evaluate",
        "ResNet-50 weights into a ResNet-18 config",
        eval_with("r50", "--num_layers", "18", weights=lambda w: w.weights50),
        ("weights50", "ResNet-50", "num_layers=18"),
    ),
    error(
        "convert",
        "ResNet-50 .pth into --num_layers 18",
        lambda w: convert_args(w, r50_pth(w), "--num_layers", "18"),
        ("encoder.pth", "different architecture", "--num_layers"),
    ),
    error(
        "convert",
        "ResNet-18 .pth into --num_layers 50",
        lambda w: convert_args(w, w.reference_pth("r18to50"), "--num_layers", "50"),
        ("encoder.pth", "does not match this architecture"),
    ),
    # ---- flags ----------------------------------------------------------------------------
    error(
        "train",
        "--height 100 (not a multiple of 32)",
        lambda w: train_args(w, "h100", "--height", "100"),
        ("--height 100", "multiple of 32", "96 or 128"),
        sub=True,
    ),
    error(
        "predict",
        "--width 200 (not a multiple of 32)",
        predict_with("--width", "200"),
        ("--height/--width", "width 200", "192 or 224"),
    ),
    error(
        "evaluate",
        "--height 100 (not a multiple of 32)",
        eval_with("h100", "--height", "100"),
        ("--height/--width", "height 100", "96 or 128"),
    ),
    error(
        "inference",
        "image of 100x192 (not a multiple of 32)",
        infer_call(image=np.zeros((100, W, 3), np.uint8)),
        ("100x192", "96 or 128"),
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
    "export_gt": "dnet_jax.export_gt",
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
    needles = needles_of(case, world, inp)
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
            again = case.inp(world)  # fresh inputs (outputs of the first run must not exist)
            argv = ["-m", MAINS[case.entry], *_split_marker(again)]
            p = run_module(argv, subprocess_env(), timeout=300)
            assert p.returncode == 2, p.stderr[-3000:]
            _check_error_text(p.stderr, needles_of(case, world, again))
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


def test_the_record_holds_every_row_that_ran_with_one_line_each(request, tmp_path_factory):
    """The table's outcomes as JSON (for the README's Reliability section); runs last. Every
    collected row must have left its record (a row that failed did not), each a single non-empty
    line without a traceback, an ``error`` row's an ``error:`` line or an exception's name."""
    ran = [i for i in request.session.items if i.originalname == "test_bad_input"]
    if not ran:
        pytest.skip("no row was collected")
    assert len(RESULTS) == len(ran), f"{len(ran) - len(RESULTS)} rows left no record (failed)"
    for r in RESULTS:
        msg = r["message"].strip()
        assert msg and "\n" not in msg and "Traceback" not in msg, r
        if r["expect"] == "error":
            assert ERROR_LINE.match(msg) or msg.startswith(("ValueError:", "FileNotFoundError:")), r
    out = tmp_path_factory.getbasetemp() / "bad_inputs_record.json"
    out.write_text(json.dumps(RESULTS, indent=1))
    print(f"\n{len(RESULTS)} bad-input rows -> {out}")
