"""The synthetic KITTI-format dataset: layout, determinism, exact truth, and its use for learning."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from dnet_jax.data import synthetic_kitti as S

H, W, FRAMES = 64, 192, 5


@pytest.fixture(scope="module")
def root(synthetic_set):
    return synthetic_set(seed=3, frames=FRAMES, height=H, width=W)


def _drive(d):
    return S.drive_folder(d)


def test_layout_and_splits(root):
    for d in range(2):
        base = root / _drive(d)
        for f in range(FRAMES):
            for rel in (
                f"image_02/data/{f:010d}.jpg",
                f"image_03/data/{f:010d}.jpg",
                f"velodyne_points/data/{f:010d}.bin",
                f"truth/image_02/{f:010d}.npz",
                f"truth/image_03/{f:010d}.npz",
                f"object_masks/image_02/{f:010d}.png",
            ):
                assert (base / rel).is_file(), rel
        img = cv2.imread(str(base / "image_02/data/0000000000.jpg"))
        assert img.shape == (H, W, 3)
    for date in ("2030_01_01", "2030_01_02"):
        assert (root / date / "calib_cam_to_cam.txt").is_file()
        assert (root / date / "calib_velo_to_cam.txt").is_file()
    splits = {
        n: (root / "splits/synthetic" / f"{n}_files.txt").read_text().split("\n")[:-1]
        for n in ("train", "val", "test")
    }
    assert len(splits["test"]) == FRAMES and all(
        ln.startswith(_drive(1)) and ln.endswith(" l") for ln in splits["test"]
    )
    assert len(splits["train"]) == (FRAMES - 2) * 2
    assert {ln.split()[0] for ln in splits["train"]} == {_drive(0)}
    marker = json.loads((root / S.MARKER).read_text())
    assert marker["drives"] == 2 and marker["height"] == H and marker["seed"] == 3


def test_default_test_split_is_built_like_eigen():
    """The default set holds whole drives out of training, as KITTI's Eigen split does: at least
    8 test drives and 300 test frames, none of them in train or val, the jam drive apart."""
    d = S.DEFAULTS
    s = S.split_drives(d["drives"], d["test_drives"])
    assert len(s["test"]) >= 8 and len(s["test"]) * d["frames"] >= 300
    assert sorted(sum(s.values(), [])) == list(range(d["drives"]))  # each drive in one split
    assert len(s["jam"]) == 1 and len(s["val"]) == 1
    jam = S.jam_drives(d["drives"], d["seed"], d["test_drives"])
    assert s["jam"][0] in jam
    moving = [t for t in s["test"] if t in jam]  # mostly free road, some moving traffic
    assert 1 <= len(moving) <= len(s["test"]) // 3


EIGEN_LIKE = dict(drives=11, frames=4, height=24, width=72, test_drives=8)


def test_eigen_like_split_files(synthetic_set):
    """The files of a set with 8 test drives: frame counts, drives held out, the mix."""
    root = synthetic_set(seed=4, **EIGEN_LIKE)
    read = lambda p: (root / "splits" / p).read_text().split("\n")[:-1]  # noqa: E731
    test, train, val = (read(f"synthetic/{n}_files.txt") for n in ("test", "train", "val"))
    jam = read("synthetic_jam/test_files.txt")
    folders = lambda lines: {ln.split()[0] for ln in lines}  # noqa: E731
    assert folders(test) == {_drive(d) for d in range(3, 11)}
    assert len(test) == 8 * 4 and all(ln.endswith(" l") for ln in test)
    assert sorted(int(ln.split()[1]) for ln in test) == sorted(list(range(4)) * 8)
    assert folders(jam) == {_drive(2)} and len(jam) == 4
    assert folders(val) == {_drive(1)} and folders(train) == {_drive(0)}
    assert len(train) == (4 - 2) * 2  # frames with both neighbours, both cameras
    assert not folders(train + val) & folders(test + jam)
    info = {i["folder"]: i for i in S.read_marker(root)["drives_info"]}
    assert info[_drive(2)]["jam"]
    assert sum(info[_drive(d)]["jam"] for d in range(3, 11)) == 2  # round(0.25 * 8)
    marker = S.read_marker(root)
    assert marker["test_drives"] == 8 and marker["splits"]["test"] == list(range(3, 11))


def test_jam_split_is_an_evaluation_split(synthetic_set, tmp_path):
    """``--eval_split synthetic_jam`` reads the jam drive's frames and their exact depth."""
    from dnet_jax.evaluation.split import EvalSplit

    root = synthetic_set(seed=4, **EIGEN_LIKE)
    shutil.copytree(root / "splits", tmp_path / "splits")  # the export writes beside the list
    split = EvalSplit.open("synthetic_jam", str(root), str(tmp_path / "splits"), log=print)
    assert split.synthetic and [ln.split()[0] for ln in split.lines] == [_drive(2)] * 4
    gt = split.gt_depths(log=print)
    truth = S.load_truth(root, _drive(2), 3)["depth"]
    np.testing.assert_array_equal(gt[3], truth)


def test_truth_depth_matches_the_ground_plane(root):
    """Ground pixels' depth follows the plane n·X = h from the stored pose and height."""
    K = S.intrinsics(H, W)
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    checked = 0
    for d in range(2):
        for f in range(FRAMES):
            for side in "lr":
                t = S.load_truth(root, _drive(d), f, side)
                n_cam = t["pose"][:3, :3].T @ np.array(
                    [0.0, 1.0, 0.0]
                )  # world "down" in camera axes
                h = t["camera_height"]
                assert h == pytest.approx(1.65, abs=2e-3)
                g = t["ground"]
                expected = h / (rays[g] @ n_cam)
                np.testing.assert_allclose(t["depth"][g], expected, rtol=1e-5)
                # the camera centre stored in the pose sits h above the ground plane y = 0
                assert -t["pose"][1, 3] == pytest.approx(h, abs=1e-9)
                assert t["ground_ratio"] == pytest.approx(g.mean())
                assert (t["depth"][t["instance"] > 0] > 0).all()
                checked += g.sum()
    assert checked > 1000


def test_object_masks_match_truth_and_instances(root):
    seen = set()
    for d in range(2):
        info = json.loads((root / _drive(d) / "truth/drive.json").read_text())
        ids = {i["id"] for i in info["instances"]}
        for f in range(FRAMES):
            m = S.load_object_mask(root, _drive(d), f)
            t = S.load_truth(root, _drive(d), f, "l")
            np.testing.assert_array_equal(m, t["instance"])
            present = set(np.unique(m)) - {0}
            assert present <= ids
            seen |= {(d, i) for i in present}
    assert len(seen) >= 3


def test_stereo_truth_is_photometrically_consistent(root):
    """Warping the right image into the left view with the true depth reproduces the left image
    far better than with a wrong depth: the data can teach depth by view synthesis."""

    def warp(src, depth, T, K):
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        X = np.stack(
            [
                (u - K[0, 2]) / K[0, 0] * depth,
                (v - K[1, 2]) / K[1, 1] * depth,
                depth,
                np.ones_like(depth),
            ],
            -1,
        )
        Y = X @ T.T
        us = K[0, 0] * Y[..., 0] / Y[..., 2] + K[0, 2]
        vs = K[1, 1] * Y[..., 1] / Y[..., 2] + K[1, 2]
        inside = (us >= 0) & (us <= W - 1) & (vs >= 0) & (vs <= H - 1)
        out = cv2.remap(
            src,
            us.astype(np.float32),
            vs.astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        return out, inside

    errs_true, errs_wrong = [], []
    for f in range(FRAMES):
        folder = _drive(0)
        L = cv2.imread(str(root / folder / f"image_02/data/{f:010d}.jpg")).astype(np.float32) / 255
        R = cv2.imread(str(root / folder / f"image_03/data/{f:010d}.jpg")).astype(np.float32) / 255
        tl, tr = S.load_truth(root, folder, f, "l"), S.load_truth(root, folder, f, "r")
        T = np.linalg.inv(tr["pose"]) @ tl["pose"]  # left camera -> right camera
        assert T[0, 3] == pytest.approx(-S.BASELINE, abs=1e-6)
        depth = np.where(tl["depth"] > 0, tl["depth"], 1e4)
        for scale, errs in ((1.0, errs_true), (0.5, errs_wrong)):
            out, inside = warp(R, depth * scale, T, tl["K"])
            errs.append(np.abs(out - L).mean(-1)[inside & (tl["depth"] > 0)].mean())
    assert np.mean(errs_true) < 0.05
    assert np.mean(errs_true) < 0.5 * np.mean(errs_wrong)


def test_determinism_and_seed(tmp_path):
    kw = dict(drives=1, frames=3, height=32, width=96, workers=1)
    a = S.generate(tmp_path / "a", seed=5, **kw)
    b = S.generate(tmp_path / "b", seed=5, **kw)
    c = S.generate(tmp_path / "c", seed=6, **kw)
    rel = _drive(0)
    for name in ("image_02/data/0000000002.jpg", "velodyne_points/data/0000000001.bin"):
        assert (a / rel / name).read_bytes() == (b / rel / name).read_bytes()
        assert (a / rel / name).read_bytes() != (c / rel / name).read_bytes()
    ta, tb = S.load_truth(a, rel, 1), S.load_truth(b, rel, 1)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k])
    # two drives rendered by two worker processes: the same bytes as one after the other
    one = S.generate(tmp_path / "one", seed=5, **dict(kw, drives=2))
    two = S.generate(tmp_path / "two", seed=5, **dict(kw, drives=2, workers=2))
    for d in (0, 1):
        for name in ("image_02/data/0000000002.jpg", "velodyne_points/data/0000000001.bin"):
            assert (one / _drive(d) / name).read_bytes() == (two / _drive(d) / name).read_bytes()
    assert (a / "2030_01_01/calib_cam_to_cam.txt").read_text() == (
        b / "2030_01_01/calib_cam_to_cam.txt"
    ).read_text()


def test_camera_height_per_drive(tmp_path):
    r = S.generate(
        tmp_path,
        drives=2,
        frames=3,
        height=24,
        width=72,
        seed=1,
        camera_height=[1.3, 2.1],
        workers=2,
    )
    for d, h in ((0, 1.3), (1, 2.1)):
        assert S.load_truth(r, _drive(d), 1)["camera_height"] == pytest.approx(h, abs=2e-3)
    with pytest.raises(ValueError, match="camera_height has 3 values for 2 drives"):
        S.generate(tmp_path / "x", drives=2, frames=3, height=24, width=72, camera_height=[1, 2, 3])


def test_ground_ratio_spans_the_robustness_range(tmp_path):
    """Jam frames (truck close ahead) leave little ground (< 5 %); open road shows > 30 %."""
    r = S.generate(tmp_path, drives=6, frames=9, height=36, width=120, seed=0, workers=2)
    ratios = [
        x
        for i in json.loads((r / S.MARKER).read_text())["drives_info"]
        for x in (i["ground_ratio_min"], i["ground_ratio_max"])
    ]
    assert min(ratios) < 0.05
    assert max(ratios) > 0.30


def test_ensure_dataset_regenerates_only_when_needed(tmp_path):
    kw = dict(drives=1, frames=3, height=24, width=72, seed=2, workers=1)
    r = S.ensure_dataset(tmp_path, **kw)
    marker = r / S.MARKER
    stamp = marker.stat().st_mtime_ns
    img = r / _drive(0) / "image_02/data/0000000000.jpg"
    img.write_bytes(b"sentinel")  # a reused dataset is not rewritten
    S.ensure_dataset(tmp_path, **kw)
    assert marker.stat().st_mtime_ns == stamp and img.read_bytes() == b"sentinel"
    marker.unlink()  # interrupted generation: no marker -> regenerate
    S.ensure_dataset(tmp_path, **kw)
    assert img.read_bytes() != b"sentinel" and marker.is_file()
    S.ensure_dataset(tmp_path, **dict(kw, seed=9))  # other parameters -> regenerate
    assert json.loads(marker.read_text())["seed"] == 9


def test_prepare_replaces_an_outdated_set_only_at_the_default_location(tmp_path, monkeypatch):
    small = dict(S.DEFAULTS, drives=1, frames=3, height=24, width=72)
    monkeypatch.setattr(S.dataset, "DEFAULTS", small)
    root, said = tmp_path / "set", []
    S.generate(root, **dict(small, drives=2), workers=1)  # made with an older default
    sentinel = root / _drive(0) / "image_02/data/0000000000.jpg"
    sentinel.write_bytes(b"sentinel")
    S.prepare(root, default=False, log=said.append)  # a user's --data_path: kept as it is
    assert json.loads((root / S.MARKER).read_text())["drives"] == 2 and said == []
    S.prepare(root, default=True, log=said.append)  # dnet_jax's own cache: brought up to date
    assert json.loads((root / S.MARKER).read_text())["drives"] == 1
    assert sentinel.read_bytes() != b"sentinel"
    assert len(said) == 1 and "1 drives (found 2)" in said[0] and str(root) in said[0]
    sentinel.write_bytes(b"sentinel")
    S.prepare(root, default=True, log=said.append)  # up to date: not rewritten
    assert sentinel.read_bytes() == b"sentinel" and len(said) == 1
    fresh = tmp_path / "fresh"
    S.prepare(fresh, default=False, log=said.append)  # nothing there: the default set
    assert json.loads((fresh / S.MARKER).read_text())["drives"] == 1 and len(said) == 2


def test_cli(tmp_path):
    ok = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.synthetic",
            "--out",
            str(tmp_path / "d"),
            "--drives",
            "1",
            "--frames",
            "3",
            "--height",
            "16",
            "--width",
            "48",
            "--seed",
            "1",
        ],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "d" / S.MARKER).is_file()
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "dnet_jax.synthetic",
            "--out",
            str(tmp_path / "e"),
            "--frames",
            "1",
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2
    assert (
        bad.stderr.strip().startswith("error:")
        and "--frames 1 must be >= 3" in bad.stderr
        and "Traceback" not in bad.stderr
    )


def _rig_variant(root, synthetic_set, name: str, value: float):
    """The set made with ``name=value`` and its marker, which records it where the level set's
    (``root``) does not."""
    assert name not in S.read_marker(root)
    varied = synthetic_set(seed=3, frames=FRAMES, height=H, width=W, **{name: value})
    marker = S.read_marker(varied)
    assert marker[name] == value
    return varied, marker


def test_attitude_pitches_and_rolls_the_rig(root, synthetic_set):
    """``attitude_deg``: the road's normal in the camera frame is R_x(p) R_z(r) (0, 1, 0) for the
    drive's (p, r) (the trajectory adds its own small pitch, never roll); the same scene is
    rendered otherwise, and a level set records no attitude in its marker."""
    tilted, marker = _rig_variant(root, synthetic_set, "attitude_deg", 4.0)
    checked = 0
    for d, info in enumerate(marker["drives_info"]):
        p, r = info["camera_pitch_deg"], info["camera_roll_deg"]
        assert (p, r) == S.attitude(3, d, 4.0) and abs(p) <= 4 and abs(r) <= 4 and (p or r)
        for f in range(FRAMES):
            t = S.load_truth(tilted, _drive(d), f)
            K = t["K"][:3, :3]
            v, u = np.nonzero(t["ground"])
            if len(v) < 50:  # a car can hide the road
                continue
            checked += 1
            z = t["depth"][v, u].astype(np.float64)
            P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
            # least-squares plane n·P = h through the ground pixels (numpy, closed form)
            c = P.mean(0)
            n = np.linalg.svd(P - c, full_matrices=False)[2][-1]
            n = n if n[1] > 0 else -n
            roll = np.degrees(np.arcsin(-n[0]))
            pitch = np.degrees(np.arctan2(n[2], n[1]))
            assert abs(roll - r) < 0.05, (d, f, roll, r)
            assert abs(pitch - p) < 0.8, (d, f, pitch, p)  # the trajectory's own pitch: ±0.7°
            assert abs(n @ c - float(t["camera_height"])) < 1e-3
    assert checked >= FRAMES
    level = S.load_truth(root, _drive(0), 0)
    assert level["depth"].shape == S.load_truth(tilted, _drive(0), 0)["depth"].shape


def test_grade_breaks_the_road_ahead(root, synthetic_set):
    """``grade_pct``: every ground pixel, back-projected with the truth depth and pose, lies on
    the road y_w = −g · max(0, z_w − z_b) of its drive's ``(z_b, g)`` (drawn by ``rig.grade``),
    some of them past the break, and the camera height above the level piece is unchanged."""
    sloped, marker = _rig_variant(root, synthetic_set, "grade_pct", 8.0)
    past = 0
    for d, info in enumerate(marker["drives_info"]):
        z_b, g = info["grade_break_z"], info["road_grade_pct"] / 100.0
        assert abs(g) <= 0.08 and g != 0
        last = S.load_truth(sloped, _drive(d), FRAMES - 1)
        assert 3.0 <= z_b - last["pose"][2, 3] <= 15.0 + 0.06  # the rig's camera offset
        for f in range(FRAMES):
            t = S.load_truth(sloped, _drive(d), f)
            K, pose = t["K"][:3, :3], t["pose"]
            v, u = np.nonzero(t["ground"])
            z = t["depth"][v, u].astype(np.float64)
            P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 0)
            Pw = pose[:3, :3] @ P + pose[:3, 3:4]
            road = np.where(Pw[2] > z_b, -g * (Pw[2] - z_b), 0.0)
            err = np.abs(Pw[1] - road) / np.maximum(1.0, z / 10.0)  # float32 depth
            assert err.max(initial=0.0) < 2e-3, (d, f, err.max())
            past += int((Pw[2] > z_b + 1).sum())
            assert abs(float(t["camera_height"]) + pose[1, 3]) < 1e-9
    assert past > 100  # the graded piece is in view, not only the level one


def test_jam_traffic_never_drives_backwards():
    """A jam's truck and van drive ahead of the camera as traffic does: in the world their rear
    never moves backwards (the gap closes slower than the rig drives), and it stays >= 3 m ahead
    of the camera (a roof camera's bonnet and a queue's gap), over many drawn drives."""
    from dnet_jax.data.synthetic_kitti.drive import Drive, drive_layout
    from dnet_jax.data.synthetic_kitti.scene import jam_gap

    frames = 40
    for seed in (0, 5):
        for d in range(12):
            drive = Drive(d, "", "", 1.65, frames, True)
            _, _, poses, _, scene, _ = drive_layout(drive, seed)
            rig_z = np.array([p[2] for p, _ in poses])
            gap = np.array([jam_gap(scene.jam, f) for f in range(frames)])
            for g in (gap, gap * scene.jam["van_ratio"] + 1.0):  # the truck's, the van's
                world_z = rig_z + g
                assert np.diff(world_z).min() > 0.0, (seed, d)
                assert g.min() >= 3.0, (seed, d)
            assert gap.max() - gap.min() > 1.0  # the queue does move


def test_jam_truck_is_rendered_at_least_3_m_ahead(root):
    """In the rendered truth the jam drive's truck and van are nowhere nearer than 3 m."""
    info = S.load_drive_info(root, _drive(0))
    assert info["jam"]
    ids = [i["id"] for i in info["instances"] if i["kind"] in ("truck", "van") and not i["parked"]]
    seen = 0
    for f in range(FRAMES):
        t = S.load_truth(root, _drive(0), f)
        on = np.isin(t["instance"], ids)
        seen += int(on.sum())
        if on.any():
            assert t["depth"][on].min() >= 3.0
    assert seen > 0


def test_parked_trucks_fill_kerb_gaps_only():
    """``scene.parked_trucks``: nothing at share 0; at share 1 every vehicle lies in a kerb gap,
    >= 1 m from the parked cars' intervals and from each other, inside the road at its kerb, and
    its inner side no nearer the centre than ``lane_clear`` (which leaves some out)."""
    from dnet_jax.data.synthetic_kitti.scene import parked_trucks

    taken = {-1: [(0.0, 4.5), (20.0, 24.0)], 1: [(10.0, 14.0)]}
    rng = np.random.default_rng(0)
    assert parked_trucks(rng, taken, -10.0, 60.0, 6.0, 0.0, 1) == ([], [])
    boxes, records = parked_trucks(np.random.default_rng(1), taken, -10.0, 60.0, 6.0, 1.0, 7)
    assert len(boxes) >= 6 and [r["id"] for r in records] == list(range(7, 7 + len(boxes)))
    assert all(r["parked"] and r["kind"] in ("truck", "van") for r in records)
    spans = {-1: [], 1: []}
    for b in boxes:
        x0, x1 = b["lo"][:, 0].min(), b["hi"][:, 0].max()
        side = 1 if x0 > 0 else -1
        assert 6.0 - 2.7 <= min(abs(x0), abs(x1)) and max(abs(x0), abs(x1)) <= 6.0 - 0.05 + 1e-9
        assert (b["lo"][:, 1] >= -3.9).all() and np.allclose(b["hi"][:, 1].max(), 0.0, atol=0.16)
        spans[side].append((b["lo"][:, 2].min(), b["hi"][:, 2].max()))
    for side, sp in spans.items():
        for i, (z0, z1) in enumerate(sp):
            assert -10.0 + 1.0 <= z0 and z1 + 1.0 <= 60.0
            for a0, a1 in taken[side] + sp[:i]:
                assert z1 + 1.0 <= a0 or a1 + 1.0 <= z0, (side, (z0, z1), (a0, a1))
    inner = [min(abs(b["lo"][:, 0]).min(), abs(b["hi"][:, 0]).min()) for b in boxes]
    clear = float(np.median(inner))  # between the trucks' inner sides and the vans'
    kept, _ = parked_trucks(np.random.default_rng(1), taken, -10.0, 60.0, 6.0, 1.0, 7, clear)
    kept_inner = [min(abs(b["lo"][:, 0]).min(), abs(b["hi"][:, 0]).min()) for b in kept]
    assert 0 < len(kept) < len(boxes) and min(kept_inner) >= clear
    assert sorted(kept_inner) == sorted(i for i in inner if i >= clear)  # the others as before


def test_parked_trucks_only_in_the_training_drives(synthetic_set):
    """``parked_trucks``: the held-out drive is byte for byte the set without them; in the
    training drive the records and the truth are those without them plus still trucks and vans:
    their pixels only hide what was behind them (depth no larger, elsewhere equal), their world
    points stand at the kerb (|x| within the road's half-width) on the road, the same place in
    every frame, and they are not moving (the dynamic masks' ids stay the jam's two). Seed 4:
    some are in view of the 5 frames."""
    root = synthetic_set(seed=4, frames=FRAMES, height=H, width=W)
    assert "parked_trucks" not in S.read_marker(root)
    varied = synthetic_set(seed=4, frames=FRAMES, height=H, width=W, parked_trucks=1.0)
    marker = S.read_marker(varied)
    assert marker["parked_trucks"] == 1.0
    train, test = S.split_drives(2)["train"], S.split_drives(2)["test"]
    assert train == [0] and test == [1]
    for f in sorted((root / _drive(1)).rglob("*")):
        if f.is_file():
            assert f.read_bytes() == (varied / f.relative_to(root)).read_bytes(), f
    assert [i["parked_trucks_vans"] for i in marker["drives_info"]][1] == 0
    old, new = S.load_drive_info(root, _drive(0)), S.load_drive_info(varied, _drive(0))
    n = len(old["instances"])
    assert new["instances"][:n] == old["instances"] and len(new["instances"]) > n
    added = {i["id"] for i in new["instances"][n:]}
    assert all(i["parked"] and i["kind"] in ("truck", "van") for i in new["instances"][n:])
    assert S.moving_instance_ids(new) == S.moving_instance_ids(old) and len(added) > 0
    half = new["road_half_width"]
    world = {}
    for f in range(FRAMES):
        a, b = S.load_truth(root, _drive(0), f), S.load_truth(varied, _drive(0), f)
        on = np.isin(b["instance"], list(added))
        np.testing.assert_array_equal(b["depth"][~on], a["depth"][~on])
        np.testing.assert_array_equal(b["instance"][~on], a["instance"][~on])
        da = np.where(a["depth"][on] > 0, a["depth"][on], np.inf)  # sky: infinitely far
        assert (b["depth"][on] <= da + 1e-4).all()
        v, u = np.nonzero(on)
        K, pose = b["K"][:3, :3], b["pose"]
        z = b["depth"][v, u].astype(np.float64)
        P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 0)
        Pw = pose[:3, :3] @ P + pose[:3, 3:4]
        assert (np.abs(Pw[0]) <= half - 0.05 + 0.02).all() and (np.abs(Pw[0]) >= half - 2.7).all()
        assert (Pw[1] <= 0.02).all() and (Pw[1] >= -3.92).all()
        for i in np.unique(b["instance"][on]):
            world.setdefault(int(i), []).append(Pw[:, b["instance"][v, u] == i])
    assert sum(np.concatenate(p, 1).shape[1] for p in world.values()) > 500  # some in view
    for i, pts in world.items():  # standing still: every frame's points on one box's faces
        allp = np.concatenate(pts, 1)
        lo, hi = allp.min(1, keepdims=True), allp.max(1, keepdims=True)
        body = allp[:, allp[1] < -0.46]  # above the chassis (an inset box below the body)
        d_face = np.minimum(np.abs(body - lo), np.abs(body - hi)).min(0)
        assert d_face.max(initial=0.0) < 0.02, (i, d_face.max())


def test_parked_trucks_out_of_range_is_refused(tmp_path):
    with pytest.raises(ValueError, match="parked_trucks must be in"):
        S.generate(tmp_path, drives=2, frames=3, height=16, width=48, parked_trucks=1.5)
