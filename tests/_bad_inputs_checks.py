"""The bad-input table's checks, its Python-API rows, its row constructors and the predictor
the rows share (``tests/test_reliability_inputs.py``)."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from _bad_inputs_world import (
    H,
    W,
    World,
    _truncate,
    bad_velodyne,
    corrupt_images,
    eigen_split_of,
    eval_ext,
    eval_net,
    predict_args,
    resnet50_encoder_state,
    train_args,
    write_legacy_pth,
)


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
    from dnet_jax.data import synthetic_kitti

    splits = w.splits("gt")
    gt = [
        synthetic_kitti.load_truth(w.syn, ln.split()[0], int(ln.split()[1]))["depth"].astype(
            np.float32
        )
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


_PREDICTORS: dict = {}


def _shared_predictor_from(weights):
    from dnet_jax.inference.predictor import Predictor

    if "p" not in _PREDICTORS:
        _PREDICTORS["p"] = Predictor(weights["depth"], num_layers=18, dcp=True)
    return _PREDICTORS["p"]
