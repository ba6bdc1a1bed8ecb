"""The synthetic dataset on disk: generate it, reuse it when complete, and its split files.

Layout, truth keys, calibration and splits: ``docs/synthetic.md``. Drive d draws everything from
``default_rng([seed, d])``; the marker file :data:`MARKER` (generation parameters) is written last.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import shutil
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from dnet_jax.data.synthetic_kitti.drive import Drive, date_name, drive_folder, render_drive
from dnet_jax.data.synthetic_kitti.rig import date_calib, write_date_calib
from dnet_jax.camera import KITTI_CAMERA_HEIGHT

VERSION = 3
MARKER = "synthetic_dataset.json"
SPLIT_NAME = "synthetic"
JAM_SPLIT_NAME = "synthetic_jam"  # the traffic-jam stress drive, an evaluation split of its own
DEFAULTS = dict(
    drives=24,
    frames=40,
    height=188,
    width=620,
    seed=0,
    camera_height=KITTI_CAMERA_HEIGHT,
    png=False,
    test_drives=8,
)
JAM_SHARE_TEST = 0.25  # the share of the test drives with moving traffic just ahead


def _params(drives, frames, height, width, seed, camera_height, png, test_drives) -> dict:
    ch = (
        [float(camera_height)] * drives
        if np.isscalar(camera_height)
        else [float(c) for c in camera_height]
    )
    if len(ch) != drives:
        raise ValueError(f"camera_height has {len(ch)} values for {drives} drives")
    if drives < 1 or frames < 3 or height < 8 or width < 8:
        raise ValueError(
            f"need drives >= 1, frames >= 3, height/width >= 8; got {drives}, {frames}, {height}x{width}"
        )
    if test_drives < 1:
        raise ValueError(f"test_drives must be >= 1, got {test_drives}")
    return dict(
        version=VERSION,
        drives=int(drives),
        frames=int(frames),
        height=int(height),
        width=int(width),
        seed=int(seed),
        camera_height=ch,
        png=bool(png),
        test_drives=int(test_drives),
    )


def split_drives(drives: int, test_drives: int = DEFAULTS["test_drives"]) -> dict[str, list[int]]:
    """Drive indices of the splits, every drive in one of them, as KITTI's Eigen split holds whole
    drives out of training.

    With ``drives >= test_drives + 3``: test = the last ``test_drives`` drives, jam (the
    traffic-jam stress drive) = the one before them, val = the one before that, train = the
    rest. With fewer drives: test = jam = the last drive, val = the one before, train = the rest
    (with fewer than 3 drives the splits share).
    """
    if drives >= test_drives + 3:
        t0 = drives - test_drives
        return dict(
            train=list(range(t0 - 2)), val=[t0 - 2], jam=[t0 - 1], test=list(range(t0, drives))
        )
    if drives >= 3:
        return dict(
            train=list(range(drives - 2)), val=[drives - 2], jam=[drives - 1], test=[drives - 1]
        )
    if drives == 2:
        return dict(train=[0], val=[0], jam=[1], test=[1])
    return dict(train=[0], val=[0], jam=[0], test=[0])


def jam_drives(drives: int, seed: int, test_drives: int = DEFAULTS["test_drives"]) -> set[int]:
    """The drives with a truck and a van driving just ahead: each training drive with
    probability 1/2, drive 0 and the jam split's drive always; of a test split of several
    drives, ``max(1, round(JAM_SHARE_TEST * n))`` drawn ones (KITTI's Eigen test drives are
    mostly parked cars and free road, some moving traffic)."""
    rng = np.random.default_rng([seed, 999_999])
    jam = {d for d in range(drives) if rng.random() < 0.5}
    s = split_drives(drives, test_drives)
    jam |= {0, *s["jam"]}
    test = s["test"]
    if len(test) > 1:
        n = max(1, round(JAM_SHARE_TEST * len(test)))
        pick = np.random.default_rng([seed, 999_998]).choice(test, size=n, replace=False)
        jam = (jam - set(test)) | {int(d) for d in pick}
    return jam


def generate(
    out_dir: str | os.PathLike,
    drives: int = DEFAULTS["drives"],
    frames: int = DEFAULTS["frames"],
    height: int = DEFAULTS["height"],
    width: int = DEFAULTS["width"],
    seed: int = DEFAULTS["seed"],
    camera_height: float | Sequence[float] = DEFAULTS["camera_height"],
    png: bool = DEFAULTS["png"],
    test_drives: int = DEFAULTS["test_drives"],
    jpeg_quality: int = 95,
    workers: int | None = None,
    attitude_deg: float = 0.0,
    grade_pct: float = 0.0,
    parked_trucks: float = 0.0,
) -> Path:
    """Write the dataset under ``out_dir`` (``docs/synthetic.md``) and return its path.

    With ``parked_trucks`` p > 0 the training drives (only: the validation, test and stress
    drives stay as without it, where they are not training drives too) also hold trucks and
    vans parked in their kerb gaps, each place with probability p (``scene.parked_trucks``):
    the kinds of the jam's moving vehicles, standing still, as KITTI's are also parked.

    Drives render in parallel in ``workers`` processes (default: min(drives, cpu count)); the
    result does not depend on it. The marker file is written last.
    """
    root = Path(out_dir)
    params = _params(drives, frames, height, width, seed, camera_height, png, test_drives)
    if not 0.0 <= attitude_deg <= 10.0:
        raise ValueError(f"attitude_deg must be in [0, 10] degrees, got {attitude_deg}")
    if not 0.0 <= grade_pct <= 15.0:
        raise ValueError(f"grade_pct must be in [0, 15] %, got {grade_pct}")
    if not 0.0 <= parked_trucks <= 1.0:
        raise ValueError(f"parked_trucks must be in [0, 1], got {parked_trucks}")
    # only when set: a level set keeps the marker (and cache) it always had
    for name, v in (
        ("attitude_deg", attitude_deg),
        ("grade_pct", grade_pct),
        ("parked_trucks", parked_trucks),
    ):
        if v > 0:
            params[name] = float(v)
    root.mkdir(parents=True, exist_ok=True)
    (root / MARKER).unlink(missing_ok=True)
    jam = jam_drives(drives, seed, test_drives)
    calibs = {}
    for d in range(min(2, drives)):
        calibs[d] = date_calib(seed, d, height, width)
        write_date_calib(root / date_name(d), calibs[d])
    s = split_drives(drives, test_drives)
    train = set(s["train"]) - set(s["test"])
    jobs = [
        Drive(
            d,
            date_name(d % 2),
            drive_folder(d),
            params["camera_height"][d],
            frames,
            d in jam,
            parked_trucks if d in train else 0.0,
        )
        for d in range(drives)
    ]
    for j in jobs:
        shutil.rmtree(root / j.folder, ignore_errors=True)
    workers = min(drives, os.cpu_count() or 1) if workers is None else max(1, int(workers))

    args = [(root, j, calibs[j.index % 2], seed, png, jpeg_quality, attitude_deg, grade_pct)
            for j in jobs]  # fmt: skip
    if workers == 1:
        infos = [render_drive(*a) for a in args]
    else:  # processes: the renderer is numpy-bound Python, which threads serialise on the GIL
        spawn = multiprocessing.get_context("spawn")  # no fork of a process that runs JAX
        with cf.ProcessPoolExecutor(workers, mp_context=spawn) as pool:
            infos = list(pool.map(render_drive, *zip(*args)))
    split_dir = root / "splits" / SPLIT_NAME
    split_dir.mkdir(parents=True, exist_ok=True)
    for name, ds in split_drives(drives, test_drives).items():
        if name in ("test", "jam"):  # every frame of the held-out drives, the left camera
            lines = [f"{drive_folder(d)} {f} l" for d in ds for f in range(frames)]
        else:  # frames with both neighbours, both cameras
            lines = [
                f"{drive_folder(d)} {f} {s}" for d in ds for f in range(1, frames - 1) for s in "lr"
            ]
        folder = split_dir if name != "jam" else root / "splits" / JAM_SPLIT_NAME
        folder.mkdir(parents=True, exist_ok=True)
        (folder / ("test_files.txt" if name == "jam" else f"{name}_files.txt")).write_text(
            "\n".join(lines) + "\n"
        )
    summary = dict(
        params,
        splits=split_drives(drives, test_drives),
        drives_info=[
            dict(
                folder=i["folder"],
                jam=i["jam"],
                camera_height=i["camera_height"],
                camera_pitch_deg=i["camera_pitch_deg"],
                camera_roll_deg=i["camera_roll_deg"],
                ground_ratio_min=min(i["ground_ratio"]),
                ground_ratio_max=max(i["ground_ratio"]),
                parked_trucks_vans=sum(
                    1 for r in i["instances"] if r["parked"] and r["kind"] != "car"
                ),
                **{k: i[k] for k in ("road_grade_pct", "grade_break_z") if k in i},
            )
            for i in infos
        ],
    )
    (root / MARKER).write_text(json.dumps(summary, indent=1))
    return root


def read_marker(root: str | os.PathLike) -> dict | None:
    """The generation parameters recorded in ``root``, or None when absent/incomplete."""
    p = Path(root) / MARKER
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


def ensure_dataset(root: str | os.PathLike, *, workers: int | None = None, **params) -> Path:
    """:func:`generate` under ``root`` with ``params`` (keys of :data:`DEFAULTS`, the rest at
    their defaults) unless a complete set made with these parameters is there already."""
    unknown = sorted(set(params) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"ensure_dataset() got unexpected keyword arguments {unknown}")
    params = dict(DEFAULTS, **params)
    if _matches(read_marker(root), _params(**params)):
        return Path(root)
    return generate(root, **params, workers=workers)


def _matches(marker: dict | None, params: dict) -> bool:
    return marker is not None and all(marker.get(k) == v for k, v in params.items())


def prepare(root: str | os.PathLike, default: bool, log=None) -> Path:
    """Make the set under ``root`` ready for training or evaluation.

    The default set is generated where no complete set is. At the default location
    (``default``: dnet_jax's own cache, no ``--data_path``) a set made with other parameters than
    today's :data:`DEFAULTS` is replaced; a set at a user's ``--data_path`` never is.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    marker = read_marker(root)
    if marker is None:
        log(f"generating the synthetic dataset under {root} ...")
        return generate(root, **DEFAULTS)
    if default and not _matches(marker, _params(**DEFAULTS)):
        log(
            f"the default synthetic set is now {DEFAULTS['drives']} drives (found "
            f"{marker.get('drives')}): regenerating {root} ..."
        )
        return generate(root, **DEFAULTS)
    return Path(root)
