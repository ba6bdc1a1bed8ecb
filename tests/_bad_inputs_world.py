"""The bad-input table's world: a minimal writer of torch's legacy .pth format, the
``World`` the rows draw their inputs from (a tiny synthetic set, random weights, broken
copies of files) and the command lines the rows run (``tests/test_reliability_inputs.py``)."""

from __future__ import annotations

import collections
import functools
import io
import os
import pickle
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from _train_helpers import tiny_train_args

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
        from dnet_jax.data import synthetic_kitti

        self.root, self.fixtures = root, fixtures
        self.syn = root / "syn"
        synthetic_kitti.ensure_dataset(self.syn, drives=2, frames=4, height=H, width=W, workers=1)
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
