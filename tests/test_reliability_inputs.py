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

import json
import re

import numpy as np
import pytest

from _bad_inputs_checks import (
    BAD_DEPTH,
    BAD_K,
    Case,
    DISP,
    FIELDS,
    FOREIGN,
    IMAGE,
    K_2X3,
    K_3X4,
    K_NAN,
    K_SINGULAR,
    WEIGHTS,
    _shared_predictor_from,
    dgc_call,
    dgc_loss_flagged,
    dgc_loss_nan,
    equals_masked_truth,
    error,
    eval_disp,
    eval_gt,
    eval_split,
    eval_with,
    export_gt_marked,
    flagged,
    infer_call,
    infer_flagged,
    marked,
    needles_of,
    ok,
    on_image,
    predict_flagged,
    predict_outputs_finite,
    predict_with,
    r50_pth,
    resume_past_truncated_step,
    resumed_from_previous,
    set_at,
    train_corrupt,
    train_marked,
    train_split,
)
from _bad_inputs_world import (
    ERROR_LINE,
    H,
    W,
    World,
    bad_velodyne,
    convert_args,
    corrupt_images,
    eval_ext,
    missing_target_frame,
    set_frame0,
    train_args,
    without_calib_key,
)
from _train_helpers import run_module, subprocess_env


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
            assert ERROR_LINE.match(msg) or re.match(r"[A-Za-z]\w*Error: ", msg), r
    out = tmp_path_factory.getbasetemp() / "bad_inputs_record.json"
    out.write_text(json.dumps(RESULTS, indent=1))
    print(f"\n{len(RESULTS)} bad-input rows -> {out}")
