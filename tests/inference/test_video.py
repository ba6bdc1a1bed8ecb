"""Metric depth over a sequence (``dnet_jax.inference.video``, ``python -m dnet_jax.predict`` on a video),
and ``--intrinsics`` in all its forms."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from dnet_jax import predict

from dnet_jax.inference import video
from dnet_jax.camera import intrinsics
from dnet_jax.data import planar_scene as ps
from dnet_jax.data import synthetic_kitti
from dnet_jax.data.intrinsics_file import parse_intrinsics

NET_H, NET_W = 64, 192
FRAMES = 10
REL = 5.0  # the oracle's depth is the truth divided by this: DGC must find 5


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A short synthetic drive written as an mp4, with its exact depths."""
    from _jam_scene import crowding_jam

    tmp = tmp_path_factory.mktemp("video")
    with crowding_jam():  # its jam's truck hides the road in a few frames, not in most
        root = synthetic_kitti.generate(
            tmp / "syn", drives=1, frames=FRAMES, height=96, width=320, seed=3, workers=1
        )
    folder = next(p for p in root.glob("*/*") if (p / "image_02").is_dir())
    rel = folder.relative_to(root).as_posix()
    images = sorted((folder / "image_02" / "data").glob("*.jpg"))
    rgb = [cv2.imread(str(p))[..., ::-1] for p in images]
    truths = [synthetic_kitti.load_truth(root, rel, i) for i in range(len(images))]
    truth = [t["depth"] for t in truths]
    ground = [float(t["ground_ratio"]) for t in truths]
    path = tmp / "drive.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (320, 96))
    for im in rgb:
        w.write(np.ascontiguousarray(im[..., ::-1]))
    w.release()
    return {"path": path, "rgb": rgb, "truth": truth, "ground": ground, "tmp": tmp}


class Oracle:
    """A depth network that returns the frames' true depth / REL at the network size (sky at
    80 m), in order: the pipeline around the network is what is under test."""

    def __init__(self, depths):
        self.depths, self.next = depths, 0

    def __call__(self, x):
        b = x.shape[0]
        out = []
        for k in range(b):
            d = self.depths[min(self.next + k, len(self.depths) - 1)]
            d = np.where(d > 0, d, 80.0).astype(np.float32)
            out.append(cv2.resize(d, (x.shape[2], x.shape[1]), interpolation=cv2.INTER_NEAREST))
        self.next += b
        depth = np.stack(out)[..., None] / REL
        return 1.0 / depth, depth


def oracle_sequence(frames, depths, K_fn, out_dir, **kw):
    """``video.predict_sequence`` of ``frames`` with the ``Oracle`` of ``depths`` as the network
    (NET_H x NET_W, robust DGC); ``kw`` are its other arguments."""
    return video.predict_sequence(
        frames, Oracle(depths), K_fn, out_dir, height=NET_H, width=NET_W, dgc_method="robust", **kw
    )


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_video_pipeline_gives_metric_depth_of_the_truth(drive, tmp_path):
    frames = [(f"f{i:03d}", im) for i, im in enumerate(drive["rgb"])]
    out_mp4 = tmp_path / "out.mp4"
    rows = oracle_sequence(
        frames,
        drive["truth"],
        lambda h, w: intrinsics(h, w),
        tmp_path,
        batch_size=4,  # 10 frames: the last batch is padded
        video_path=out_mp4,
    )
    assert [r["frame"] for r in rows] == [n for n, _ in frames]
    cap = cv2.VideoCapture(str(out_mp4))
    n = 0
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        assert fr.shape == (96, 2 * 320 + video.BAR_WIDTH, 3)
        n += 1
    assert n == FRAMES
    table = read_csv(tmp_path / "scales.csv")
    assert [r["frame"] for r in table] == [n for n, _ in frames]
    assert list(table[0]) == list(video.CSV_FIELDS)
    # Frames whose road covers >= 5 % of the image (in a traffic jam a car can hide it all;
    # DGC's scale is then the filter's, checked through the depth below).
    seen = [i for i, g in enumerate(drive["ground"]) if g >= 0.05]
    assert len(seen) >= FRAMES // 2
    for i in seen:
        assert table[i]["valid"] == "1", (i, table, drive["ground"])
        assert abs(float(table[i]["raw_scale"]) / REL - 1) < 0.01  # DGC on the exact depth / REL
    for i in seen:
        assert table[i]["units"] == "m"
        got = np.load(tmp_path / f"f{i:03d}_depth.npy")
        gt = drive["truth"][i]
        m = (gt > 1) & (gt < 60)
        err = np.median(np.abs(got[m] - gt[m]) / gt[m])
        assert err < 0.05, (i, err)  # metres within 5 % (median over the pixels with truth)


def test_units_never_mix(tmp_path):
    """No ground before the first valid frame: relative files; a frame without ground or an
    outlier later: the carried scale, in metres, flagged."""
    K = ps.KITTI_K
    size = (96, 320)
    Ks = K * np.array([[320 / 1242], [96 / 375], [1]])
    ground = ps.render(Ks, size, 1.65, 1.0, 0.0, (4.0, 4.0)).depth
    fronto = np.full(size, 10.0)
    kinds = ["none", "none", "g", "g", "g", "g", "none", "x3", "g"]
    depths = [fronto if k == "none" else (ground / 3.0 if k == "x3" else ground) for k in kinds]
    frames = [(f"t{i}", np.zeros(size + (3,), np.uint8)) for i in range(len(kinds))]
    for temporal in ("median", "none"):
        out = tmp_path / temporal
        out.mkdir()
        rows = oracle_sequence(
            frames, depths, lambda h, w: Ks, out, batch_size=3, temporal=temporal
        )
        for i, r in enumerate(rows):
            metric = (out / f"t{i}_depth.npy").exists()
            assert metric != (out / f"t{i}_depth_rel.npy").exists()
            assert (r["units"] == "m") == metric
        units = [r["units"] for r in rows]
        if temporal == "median":
            assert units == ["relative"] * 2 + ["m"] * 7
            assert [r["carried"] for r in rows][6:8] == [1, 1]
            s = [r["smoothed_scale"] for r in rows]
            assert s[6] == s[5] and s[7] == s[5]  # the outlier (scale x3) moves nothing
            assert abs(s[5] / REL - 1) < 0.01
            assert np.isnan(rows[0]["pitch_deg"])  # no plane at all: no attitude
        else:
            assert units == ["relative"] * 2 + ["m"] * 4 + ["relative"] + ["m"] * 2
            assert all(r["carried"] == 0 for r in rows)


def test_learned_scale_makes_every_frame_metric(drive, tmp_path):
    """A model's learned metric scale (here the oracle's exact REL) on every frame, with or without
    visible road: metres within 5 % of the truth, never carried, DGC's own scale still reported."""
    frames = [(f"f{i:03d}", im) for i, im in enumerate(drive["rgb"])]
    rows = oracle_sequence(
        frames,
        drive["truth"],
        lambda h, w: intrinsics(h, w),
        tmp_path,
        batch_size=4,
        learned_scale=REL,
    )
    assert [r["smoothed_scale"] for r in rows] == [REL] * FRAMES
    assert all(r["units"] == "m" and r["carried"] == 0 for r in rows)
    for i, r in enumerate(rows):
        got, gt = np.load(tmp_path / f"f{i:03d}_depth.npy"), drive["truth"][i]
        m = (gt > 1) & (gt < 60)
        assert np.median(np.abs(got[m] - gt[m]) / gt[m]) < 0.05, i
        if drive["ground"][i] >= 0.05:
            assert abs(r["raw_scale"] / REL - 1) < 0.05


@pytest.mark.slow  # a second video command line
def test_scale_source_learned_needs_a_learned_scale(drive, tmp_path, capsys):
    rc = predict.main(
        ["--image_path", str(drive["path"]), "--height", str(NET_H), "--width", str(NET_W)]
        + ["--out_dir", str(tmp_path), "--scale_source", "learned", "--no_progress"]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: --scale_source learned:") and "metric scale" in err[-1]


def test_predict_cli_on_a_video(drive, tmp_path, capsys):
    out = tmp_path / "out"
    rc = predict.main(
        [
            "--image_path",
            str(drive["path"]),
            "--height",
            str(NET_H),
            "--width",
            str(NET_W),
            "--out_dir",
            str(out),
            "--batch_size",
            "4",
            "--dgc_method",
            "robust",
            "--no_progress",
        ]
    )
    assert rc == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("frame=")]
    assert len(lines) == FRAMES
    table = read_csv(out / "scales.csv")
    assert len(table) == FRAMES
    cap = cv2.VideoCapture(str(out / "drive_metric.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 2 * 320 + video.BAR_WIDTH
    for r in table:
        suffix = "_depth.npy" if r["units"] == "m" else "_depth_rel.npy"
        assert (out / f"{r['frame']}{suffix}").is_file()


def test_intrinsics_in_every_form(tmp_path):
    want = np.array([[700.0, 0, 600.5], [0, 710.0, 180.25], [0, 0, 1]], np.float32)
    np.testing.assert_array_equal(parse_intrinsics(["700", "710", "600.5", "180.25"]), want)
    np.testing.assert_array_equal(parse_intrinsics(["700,710,600.5,180.25"]), want)
    txt = tmp_path / "K.txt"
    np.savetxt(txt, want)
    np.testing.assert_allclose(parse_intrinsics([str(txt)]), want)
    js = tmp_path / "K.json"
    js.write_text(json.dumps(want.tolist()))
    np.testing.assert_allclose(parse_intrinsics([str(js)]), want)
    jd = tmp_path / "Kd.json"
    jd.write_text(json.dumps({"fx": 700, "fy": 710, "cx": 600.5, "cy": 180.25}))
    np.testing.assert_allclose(parse_intrinsics([str(jd)]), want)
    P = np.hstack([want, [[44.8], [0.2], [0.003]]])
    cam = tmp_path / "calib_cam_to_cam.txt"
    cam.write_text(
        "calib_time: 09-Jan-2012 13:57:47\nP_rect_00: "
        + " ".join(["1"] * 12)
        + "\nP_rect_02: "
        + " ".join(f"{v:.6f}" for v in P.ravel())
        + "\n"
    )
    np.testing.assert_allclose(parse_intrinsics([str(cam)]), want, rtol=1e-6)
    odo = tmp_path / "calib.txt"
    odo.write_text("P2: " + " ".join(f"{v:.6f}" for v in P.ravel()) + "\n")
    np.testing.assert_allclose(parse_intrinsics([str(odo)]), want, rtol=1e-6)


@pytest.mark.parametrize(
    "spec, match",
    [
        (["1", "2", "3"], "give FX FY CX CY"),
        (["a", "b", "c", "d"], "four numbers"),
        (["/nonexistent/K.txt"], "no such file"),
        (["1,2,3"], "four numbers"),
    ],
)
def test_bad_intrinsics_name_the_flag(spec, match):
    with pytest.raises(ValueError, match=match) as e:
        parse_intrinsics(spec)
    assert "--intrinsics" in str(e.value) and "\n" not in str(e.value)


def test_bad_intrinsics_files(tmp_path):
    bad = tmp_path / "K.txt"
    bad.write_text("1 2\n3 4\n")
    with pytest.raises(ValueError, match="3x3"):
        parse_intrinsics([str(bad)])
    calib = tmp_path / "calib.txt"
    calib.write_text("P0: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(ValueError, match="P_rect_02 or P2"):
        parse_intrinsics([str(calib)])
