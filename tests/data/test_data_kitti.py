"""KITTI raw/odometry loading, calibration, velodyne projection and ground-truth export."""

import shutil
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest

from dnet_jax.data import calibration, images, velodyne
from dnet_jax.data import kitti as Kt
from dnet_jax.data import synthetic_kitti as S
from dnet_jax.data.gt_depths import export
from dnet_jax.data.pipeline import Loader

H, W, FRAMES = 64, 192, 5
REAL_CALIB = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02

S_rect_02: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03

P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


@pytest.fixture(scope="module")
def root(synthetic_set):
    return synthetic_set(seed=11, frames=FRAMES, height=H, width=W)


@pytest.fixture
def copy(root, tmp_path):
    """A private copy of the dataset that a test may damage."""
    dst = tmp_path / "data"
    shutil.copytree(root, dst)
    return dst


def _lines(root, name="train"):
    return (root / "splits/synthetic" / f"{name}_files.txt").read_text().strip().split("\n")


# ---- calibration ----------------------------------------------------------------------------


def test_calib_parsing_real_kitti_lines(tmp_path):
    p = tmp_path / "calib_cam_to_cam.txt"
    p.write_text(REAL_CALIB)
    c = calibration.read_calib_file(p)
    assert c["calib_time"] == "09-Jan-2012 13:57:47"
    P = calibration.calib_matrix(c, "P_rect_02", (3, 4), p)
    assert (
        P[0, 0] == 721.5377 and P[0, 2] == 609.5593 and P[0, 3] == 44.85728 and P[1, 2] == 172.854
    )
    assert P[1, 3] == 0.2163791 and P[2, 3] == 0.002745884 and P[2, 2] == 1.0
    assert c["S_rect_02"].tolist() == [1242.0, 375.0]
    assert calibration.calib_matrix(c, "R_rect_00", (3, 3), p)[2, 2] == 0.9999631
    with pytest.raises(ValueError, match=r"calib_cam_to_cam.txt: no 'P_rect_01'"):
        calibration.calib_matrix(c, "P_rect_01", (3, 4), p)
    with pytest.raises(ValueError, match=r"'S_rect_02' must hold 12 numbers"):
        calibration.calib_matrix(c, "S_rect_02", (3, 4), p)
    bad = tmp_path / "bad.txt"
    bad.write_text("P_rect_02 1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.txt:1: expected 'key: values'"):
        calibration.read_calib_file(bad)
    with pytest.raises(FileNotFoundError, match="nothere.txt"):
        calibration.read_calib_file(tmp_path / "nothere.txt")


def test_calib_intrinsics_normalise_real_P(tmp_path):
    d = tmp_path / "2011_09_26"
    d.mkdir()
    (d / "calib_cam_to_cam.txt").write_text(REAL_CALIB)
    ds = Kt.KITTIRAWDataset.__new__(Kt.KITTIRAWDataset)
    ds.data_path = tmp_path
    K = ds._native_K("2011_09_26/2011_09_26_drive_0001_sync", "r", (375, 1242))
    np.testing.assert_allclose(
        K[:2, :3],
        [[721.5377 / 1242, 0, 609.5593 / 1242], [0, 721.5377 / 375, 172.854 / 375]],
        rtol=1e-6,
    )


# ---- velodyne -> depth map ------------------------------------------------------------------


def _reference_projection(points, P, shape, vel_depth):
    """The devkit procedure written out point by point (independent of the vectorised code)."""
    h, w = shape
    depth = np.zeros(shape)
    hits = {}
    for x, y, z, _ in points:
        if x < 0:
            continue
        u, v, d = P @ np.array([x, y, z, 1.0])
        if d == 0:
            continue
        u, v = u / d, v / d
        if vel_depth:
            d = x
        c, r = int(np.round(u) - 1), int(np.round(v) - 1)
        if 0 <= c < w and 0 <= r < h:
            hits.setdefault((r, c), []).append(d)
    for (r, c), ds in hits.items():
        depth[r, c] = max(min(ds), 0.0)
    return depth


@pytest.mark.parametrize("vel_depth", [False, True])
def test_project_velodyne_semantics(vel_depth):
    rng = np.random.default_rng(0)
    P = np.array(
        [[50.0, -20.0, 0.0, 1.0], [0.0, 0.0, -40.0, 2.0], [1.0, 0.01, 0.02, 0.3]]
    )  # velo x forward
    pts = rng.uniform([-5, -8, -4, 0], [40, 8, 3, 1], (3000, 4)).astype(np.float32)
    shape = (30, 40)
    got = velodyne.project_velodyne(pts, P, shape, vel_depth)
    want = _reference_projection(pts.astype(np.float64), P, shape, vel_depth)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert (got > 0).sum() > 100
    # collisions: with no translation column, p and 2p land on the same pixel; the nearer wins
    P0 = P.copy()
    P0[:, 3] = 0
    near = np.array(
        [[6.0, 0.5, -1.0, 0.0], [12.0, 1.0, -2.0, 0.0], [9.0, 0.75, -1.5, 0.0]], np.float32
    )
    one = velodyne.project_velodyne(near, P0, (40, 60), vel_depth)
    assert (one > 0).sum() == 1 and one.max() == pytest.approx(
        6.0 if vel_depth else P0[2] @ [6, 0.5, -1, 0]
    )
    # a hand-checked point
    one = velodyne.project_velodyne(
        np.array([[4.0, 0.0, -1.0, 0.0]], np.float32), P, (40, 60), vel_depth
    )
    # (u, v, z) = (201, 42, 4.28) -> (46.96, 9.81) -> pixel (round − 1) = (46, 9)
    assert one[9, 46] == pytest.approx(4.0 if vel_depth else 4.28) and (one > 0).sum() == 1


def test_velodyne_projection_agrees_with_rendered_truth(root):
    """≥ 95 % of LiDAR pixels within 1 % of the rendered truth.

    Rounding tolerance: the devkit convention stores a point at (round(u) − 1, round(v) − 1), so
    the point's exact projection lies within half a pixel of (c + 1, r + 1) for a LiDAR pixel
    (r, c). We compare with the range of truth depths over the 3×3 pixels r..r+2, c..c+2 (those
    whose centres are within one pixel of the projection) and accept ±1 % around that range.
    """
    fractions, counts = [], []
    for d in range(2):
        folder = S.drive_folder(d)
        for f in range(FRAMES):
            D = velodyne.generate_depth_map(
                root / folder.split("/")[0], root / folder / f"velodyne_points/data/{f:010d}.bin", 2
            )
            T = S.load_truth(root, folder, f, "l")["depth"]
            assert D.shape == T.shape
            r, c = np.nonzero(D)
            Tp = np.pad(T, ((0, 2), (0, 2)))
            block = np.stack([Tp[r + i, c + j] for i in range(3) for j in range(3)], 1)
            block = np.where(block > 0, block, np.nan)
            with warnings.catch_warnings():  # all-sky blocks give NaN (and count as misses)
                warnings.simplefilter("ignore", RuntimeWarning)
                lo, hi = np.nanmin(block, 1), np.nanmax(block, 1)
            ok = (D[r, c] >= 0.99 * lo) & (D[r, c] <= 1.01 * hi)
            fractions.append(ok.mean())
            counts.append(len(r))
    assert min(counts) > 0.05 * H * W  # a real scan, not a handful of points
    assert np.mean(fractions) >= 0.95 and min(fractions) >= 0.9


# ---- datasets -------------------------------------------------------------------------------


def _resize(img, h, w):
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255


def test_sample_frames_scales_and_intrinsics(root):
    lines = _lines(root)
    ds = Kt.KITTIRAWDataset(root, lines, 32, 96, frame_ids=(0, -1, 1, "s"), num_scales=3)
    s = ds[0]
    folder, frame, side = lines[0].split()
    frame = int(frame)
    cams = {"l": "image_02", "r": "image_03"}
    other = {"l": "r", "r": "l"}[side]
    expect = [
        (cams[side], frame),
        (cams[side], frame - 1),
        (cams[side], frame + 1),
        (cams[other], frame),
    ]
    assert s["color_aug"].shape == (4, 32, 96, 3) and s["color_aug"].dtype == np.float32
    for sc, (h, w) in enumerate([(32, 96), (16, 48), (8, 24)]):
        assert s[f"color_{sc}"].shape == (4, h, w, 3)
        for i, (cam, fr) in enumerate(expect):
            raw = cv2.cvtColor(
                cv2.imread(str(root / folder / cam / "data" / f"{fr:010d}.jpg")), cv2.COLOR_BGR2RGB
            )
            np.testing.assert_allclose(s[f"color_{sc}"][i], _resize(raw, h, w), atol=1e-6)
        np.testing.assert_allclose(
            s[f"K_{sc}"],
            [[0.58 * w, 0, 0.5 * w, 0], [0, 1.92 * h, 0.5 * h, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
            rtol=1e-6,
        )
    np.testing.assert_array_equal(s["color_aug"], s["color_0"])  # not training: no jitter
    assert s["stereo_T"][0, 3] == pytest.approx(-0.1 if side == "l" else 0.1)
    np.testing.assert_array_equal(s["depth_gt"], S.load_truth(root, folder, frame, side)["depth"])
    assert s["index"].dtype == np.int64 and int(s["index"]) == 0
    assert set(ds[1]) == set(s)


def test_depth_from_velodyne_and_calib_intrinsics(copy):
    lines = [f"{S.drive_folder(0)} 2 l"]
    ds = Kt.KITTIRAWDataset(
        copy, lines, 32, 96, frame_ids=(0,), depth_source="velodyne", gt_shape=None
    )
    want = velodyne.generate_depth_map(
        copy / "2030_01_01", copy / S.drive_folder(0) / "velodyne_points/data/0000000002.bin", 2
    )
    np.testing.assert_array_equal(ds[0]["depth_gt"], want)
    ds = Kt.KITTIRAWDataset(copy, lines, 32, 96, frame_ids=(0,), depth_source="velodyne")
    assert ds[0]["depth_gt"].shape == Kt.FULL_RES_SHAPE
    # calib intrinsics: change the date's P_rect_02 and read it back, normalised and rescaled
    calib_path = copy / "2030_01_01/calib_cam_to_cam.txt"
    calib = calibration.read_calib_file(calib_path)
    P = calib["P_rect_02"].reshape(3, 4).copy()
    P[0, 0], P[0, 2], P[1, 1], P[1, 2] = 150.0, 90.0, 140.0, 30.0
    calib["P_rect_02"] = P
    calibration.write_calib_file(calib_path, calib)
    ds = Kt.KITTIRAWDataset(
        copy, lines, 32, 96, frame_ids=(0,), use_calib_intrinsics=True, load_depth=False
    )
    K = ds[0]["K_1"]
    np.testing.assert_allclose(
        K[:2, :3], [[150 / W * 48, 0, 90 / W * 48], [0, 140 / H * 16, 30 / H * 16]], rtol=1e-5
    )
    assert "depth_gt" not in ds[0]


def test_missing_frame_reported_or_skipped(copy):
    lines = _lines(copy)
    victim = copy / S.drive_folder(0) / "image_02/data/0000000002.jpg"
    victim.unlink()
    with pytest.raises(FileNotFoundError) as e:
        Kt.KITTIRAWDataset(copy, lines, 32, 96, frame_ids=(0, -1, 1))
    msg = str(e.value)
    assert (
        f"1 of {len(lines)} split lines reference missing files" in msg
        and str(victim) in msg
        and "skip_bad" in msg
    )
    with pytest.warns(UserWarning, match="missing files"):
        ds = Kt.KITTIRAWDataset(copy, lines, 32, 96, frame_ids=(0, -1, 1), skip_bad=True)
    assert ds.report.count == 1 and ds.report.first() == [str(victim)]
    # frames 1 and 3 (side l) lose a neighbour: dropped as sequence-end-like lines, counted apart
    assert sorted(ln for ln, _ in ds.report.missing_neighbours) == [
        f"{S.drive_folder(0)} {f} l" for f in (1, 3)
    ]
    assert len(ds) == len(lines) - 3
    assert f"{S.drive_folder(0)} 2 l" not in ds.filenames
    ds[len(ds) - 1]  # loads


def test_sequence_end_neighbours_dropped_with_warning(root):
    lines = [
        f"{S.drive_folder(0)} 0 l",
        f"{S.drive_folder(0)} {FRAMES - 1} r",
        f"{S.drive_folder(0)} 2 l",
    ]
    with pytest.warns(UserWarning, match="2 lines lack a neighbour frame"):
        ds = Kt.KITTIRAWDataset(root, lines, 32, 96, frame_ids=(0, -1, 1))
    assert ds.filenames == [f"{S.drive_folder(0)} 2 l"] and ds.report.count == 0
    ds0 = Kt.KITTIRAWDataset(root, lines, 32, 96, frame_ids=(0,))  # evaluation needs no neighbours
    assert len(ds0) == 3


def test_truncated_jpeg_error_or_skip(copy):
    lines = [f"{S.drive_folder(0)} {f} l" for f in (1, 2, 3)]
    bad = copy / S.drive_folder(0) / "image_02/data/0000000002.jpg"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    ds = Kt.KITTIRAWDataset(copy, lines, 32, 96, frame_ids=(0,))
    with pytest.raises(images.CorruptImageError, match=r"0000000002.jpg is a truncated JPEG") as e:
        ds[1]
    assert e.value.path.endswith("0000000002.jpg")
    with pytest.raises(images.CorruptImageError):
        next(iter(Loader(ds, 3, shuffle=False, seed=0, num_workers=0)))
    ds = Kt.KITTIRAWDataset(copy, lines, 32, 96, frame_ids=(0,), skip_bad=True)
    loader = Loader(ds, 3, shuffle=False, seed=0, num_workers=2)
    batch = next(iter(loader))
    assert batch["color_0"].shape[0] == 3 and loader.skipped == 1 and loader.bad_files == [str(bad)]
    assert sorted(batch["index"].tolist()) == [0, 2, 2]  # the bad sample replaced by the next one
    bad.write_bytes(b"")
    with pytest.raises(images.CorruptImageError, match="is empty"):
        images.read_image(bad)
    bad.write_bytes(b"\xff\xd8 not a jpeg at all \xff\xd9")
    with pytest.raises(images.CorruptImageError, match="could not be decoded"):
        images.read_image(bad)


def test_extension_case_insensitive(copy):
    d = copy / S.drive_folder(0) / "image_02/data"
    for p in d.glob("*.jpg"):
        p.rename(p.with_suffix(".JPEG"))
    ds = Kt.KITTIRAWDataset(
        copy, [f"{S.drive_folder(0)} 2 l"], 32, 96, frame_ids=(0, -1, 1), img_ext=".jpg"
    )
    assert ds[0]["color_0"].shape == (3, 32, 96, 3)


def test_bad_arguments(root):
    with pytest.raises(ValueError, match="frame 'x' is not an integer"):
        Kt.KITTIRAWDataset(root, ["a x l"], 32, 96)
    with pytest.raises(ValueError, match="side must be one of"):
        Kt.KITTIRAWDataset(root, ["a 1 q"], 32, 96)
    with pytest.raises(FileNotFoundError, match="is not a directory"):
        Kt.KITTIRAWDataset(root / "nope", [], 32, 96)
    with pytest.raises(ValueError, match="frame_ids has 's' but split lines have no side"):
        Kt.KITTIRAWDataset(root, [f"{S.drive_folder(0)} 2"], 32, 96, frame_ids=(0, "s"))


def test_odometry_layout(root, tmp_path):
    seq = tmp_path / "sequences" / "09"
    for cam, src in ((2, "image_02"), (3, "image_03")):
        (seq / f"image_{cam}").mkdir(parents=True)
        for f in range(FRAMES):
            img = cv2.imread(str(root / S.drive_folder(0) / src / "data" / f"{f:010d}.jpg"))
            cv2.imwrite(str(seq / f"image_{cam}" / f"{f:06d}.png"), img)
    P2 = S.intrinsics(H, W) @ np.hstack([np.eye(3), [[0.06], [0], [0]]])
    calibration.write_calib_file(seq / "calib.txt", {"P2": P2, "P3": P2, "Tr": np.eye(4)[:3]})
    ds = Kt.KITTIOdomDataset(
        tmp_path, ["9 2 l"], 32, 96, frame_ids=(0, -1, 1, "s"), use_calib_intrinsics=True
    )
    s = ds[0]
    raw = cv2.cvtColor(cv2.imread(str(seq / "image_3/000002.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_allclose(s["color_0"][3], _resize(raw, 32, 96), atol=1e-6)
    np.testing.assert_allclose(s["K_0"][0, 0], 0.58 * 96, rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="000009.png"):
        Kt.KITTIOdomDataset(tmp_path, ["9 9 l"], 32, 96, frame_ids=(0,))


# ---- ground-truth export --------------------------------------------------------------------


def test_export_synthetic_truth(root, tmp_path):
    out = export(root, "synthetic", output=tmp_path / "gt.npz")
    z = np.load(out, allow_pickle=False)
    lines = (root / "splits/synthetic/test_files.txt").read_text().split("\n")[:-1]
    assert z["data"].shape == (len(lines), H, W) and z["data"].dtype == np.float32
    for i, line in enumerate(lines):
        folder, f, side = line.split()
        t = S.load_truth(root, folder, int(f), side)
        np.testing.assert_array_equal(z["data"][i], t["depth"])
        np.testing.assert_array_equal(z["instances"][i], S.load_object_mask(root, folder, int(f)))
        assert z["camera_height"][i] == t["camera_height"]
    assert (root / "splits/synthetic/gt_depths.npz").exists() is False


def test_export_eigen_velodyne_object_array_and_benchmark_png(root, tmp_path):
    """eigen uses velodyne (cam 2, vel_depth); mixed image sizes give an object array."""
    data = tmp_path / "kitti"
    shutil.copytree(root / "2030_01_01", data / "2030_01_01")
    small = S.generate(
        tmp_path / "small", drives=1, frames=3, height=40, width=120, seed=4, workers=1
    )
    shutil.copytree(small / "2030_01_01", data / "2030_01_05")
    moved = data / "2030_01_05" / "2030_01_01_drive_0001_sync"
    moved.rename(data / "2030_01_05" / "2030_01_05_drive_0001_sync")
    lines = [
        f"{S.drive_folder(0)} 0000000001 l",
        "2030_01_05/2030_01_05_drive_0001_sync 0000000002 l",
    ]
    (tmp_path / "splits/eigen").mkdir(parents=True)
    (tmp_path / "splits/eigen/test_files.txt").write_text("\n".join(lines) + "\n")
    out = export(data, "eigen", splits_dir=tmp_path / "splits")
    assert out == tmp_path / "splits/eigen/gt_depths.npz"
    z = np.load(out, allow_pickle=True)["data"]
    assert z.dtype == object and z[0].shape == (H, W) and z[1].shape == (40, 120)
    for arr, (date, drive, frame) in zip(
        z,
        [
            ("2030_01_01", S.drive_folder(0), 1),
            ("2030_01_05", "2030_01_05/2030_01_05_drive_0001_sync", 2),
        ],
    ):
        want = velodyne.generate_depth_map(
            data / date, data / drive / f"velodyne_points/data/{frame:010d}.bin", 2, vel_depth=True
        )
        np.testing.assert_array_equal(arr, want)
    # eigen_benchmark: annotated uint16 PNGs / 256
    rng = np.random.default_rng(0)
    png = (rng.integers(0, 20000, (H, W))).astype(np.uint16)
    p = data / S.drive_folder(0) / "proj_depth/groundtruth/image_02/0000000001.png"
    p.parent.mkdir(parents=True)
    cv2.imwrite(str(p), png)
    (tmp_path / "splits/eigen_benchmark").mkdir()
    (tmp_path / "splits/eigen_benchmark/test_files.txt").write_text(f"{S.drive_folder(0)} 1 l\n")
    z = np.load(export(data, "eigen_benchmark", splits_dir=tmp_path / "splits"))["data"]
    np.testing.assert_array_equal(z[0], png.astype(np.float32) / 256)


def test_export_cli_errors(root, tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.export_gt",
            "--data_path",
            str(tmp_path / "none"),
            "--split",
            "eigen",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "is not a directory" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "splits/eigen").mkdir(parents=True)
    (tmp_path / "splits/eigen/test_files.txt").write_text(
        "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n"
    )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.export_gt",
            "--data_path",
            str(root),
            "--split",
            "eigen",
            "--splits_dir",
            str(tmp_path / "splits"),
        ],
        capture_output=True,
        text=True,
    )
    assert (
        r.returncode == 2
        and "1 of 1 ground-truth files" in r.stderr
        and "0000000069.bin" in r.stderr
    )
