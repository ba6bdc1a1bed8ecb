"""Augmentation (jitter, flip with its geometry) and the Loader (determinism, sharding, resume)."""

import shutil

import numpy as np
import pytest

from dnet_jax.data import synthetic_kitti as S
from dnet_jax.data.kitti import KITTIRAWDataset
from dnet_jax.data.pipeline import Jitter, Loader, apply_jitter, sample_jitter, scaled_intrinsics

H, W = 32, 96


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return S.generate(
        tmp_path_factory.mktemp("syn"), drives=1, frames=6, height=48, width=144, seed=21, workers=1
    )


@pytest.fixture(scope="module")
def lines(root):
    return (root / "splits/synthetic/train_files.txt").read_text().strip().split("\n")


@pytest.fixture(scope="module")
def ds(root, lines):
    return KITTIRAWDataset(
        root, lines, H, W, frame_ids=(0, -1, 1, "s"), num_scales=3, is_train=True
    )


# ---- colour jitter --------------------------------------------------------------------------


def _j(order=(0, 1, 2, 3), b=1.0, c=1.0, s=1.0, h=0.0):
    return Jitter(tuple(order), b, c, s, h)


def test_jitter_closed_forms():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (8, 10, 3)).astype(np.float32)
    gray = 0.299 * img[..., 0] + 0.587 * img[..., 1] + 0.114 * img[..., 2]
    np.testing.assert_allclose(apply_jitter(img, _j(b=1.2)), np.clip(img * 1.2, 0, 1), atol=1e-6)
    np.testing.assert_allclose(
        apply_jitter(img, _j(c=0.0)), np.full_like(img, gray.mean()), atol=1e-6
    )
    np.testing.assert_allclose(
        apply_jitter(img, _j(s=0.0)), np.repeat(gray[..., None], 3, -1), atol=1e-6
    )
    np.testing.assert_allclose(
        apply_jitter(img, _j(c=0.8)), np.clip(0.8 * img + 0.2 * gray.mean(), 0, 1), atol=1e-6
    )
    red = np.zeros((2, 2, 3), np.float32)
    red[..., 0] = 1
    np.testing.assert_allclose(
        apply_jitter(red, _j(h=0.5)), np.broadcast_to([0, 1, 1], red.shape), atol=1e-4
    )
    np.testing.assert_allclose(
        apply_jitter(red, _j(h=1 / 3)), np.broadcast_to([0, 1, 0], red.shape), atol=1e-4
    )
    # order matters: brightness then contrast differs from contrast then brightness once clipping bites
    a = apply_jitter(img, _j(order=(0, 1, 2, 3), b=1.2, c=0.8))
    bb = apply_jitter(img, _j(order=(1, 0, 2, 3), b=1.2, c=0.8))
    assert not np.allclose(a, bb)


def test_jitter_parameter_ranges():
    rng = np.random.default_rng(1)
    draws = [sample_jitter(rng) for _ in range(500)]
    for name, lo, hi in (
        ("brightness", 0.8, 1.2),
        ("contrast", 0.8, 1.2),
        ("saturation", 0.8, 1.2),
        ("hue", -0.1, 0.1),
    ):
        v = np.array([getattr(d, name) for d in draws])
        assert v.min() >= lo and v.max() <= hi and v.max() - v.min() > 0.9 * (hi - lo)
    assert (
        all(sorted(d.order) == [0, 1, 2, 3] for d in draws) and len({d.order for d in draws}) > 10
    )


def test_jitter_identical_across_frames(root, tmp_path):
    """Make frames −1, 0, +1 and the stereo partner byte-identical: the jittered frames must be
    identical too (one draw per sample), and differ from the unaugmented ones."""
    data = tmp_path / "same"
    shutil.copytree(root, data)
    folder = data / S.drive_folder(0)
    src = folder / "image_02/data/0000000002.jpg"
    for p in (
        folder / "image_02/data/0000000001.jpg",
        folder / "image_02/data/0000000003.jpg",
        folder / "image_03/data/0000000002.jpg",
    ):
        shutil.copy(src, p)
    d = KITTIRAWDataset(
        data, [f"{S.drive_folder(0)} 2 l"], H, W, frame_ids=(0, -1, 1, "s"), is_train=True
    )
    augmented = 0
    for seed in range(12):
        s = d.__getitem__(0, np.random.default_rng(seed))
        for f in range(1, 4):
            np.testing.assert_array_equal(s["color_aug"][f], s["color_aug"][0])
        if not np.array_equal(s["color_aug"], s["color_0"]):
            augmented += 1
    assert 2 <= augmented <= 10  # p = 0.5


# ---- flip -----------------------------------------------------------------------------------


def test_flip_is_consistent_across_outputs(ds):
    a, b = ds.get(3, flip=False), ds.get(3, flip=True)
    for s in range(3):
        np.testing.assert_array_equal(b[f"color_{s}"], a[f"color_{s}"][:, :, ::-1])
        w = W // 2**s
        assert b[f"K_{s}"][0, 2] == pytest.approx(w - 1 - a[f"K_{s}"][0, 2])
        np.testing.assert_array_equal(
            np.delete(b[f"K_{s}"].ravel(), 2), np.delete(a[f"K_{s}"].ravel(), 2)
        )
    np.testing.assert_array_equal(b["depth_gt"], a["depth_gt"][:, ::-1])
    assert b["stereo_T"][0, 3] == -a["stereo_T"][0, 3] != 0


def _pose(rx, ry, rz, t):
    import cv2

    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]
    T[:3, 3] = t
    return T


def test_flip_commutes_with_warping(ds, root):
    """warp(flip(I), flip(D), F·T·F, K_flipped) == flip(warp(I, D, T, K)), F = diag(−1, 1, 1, 1).

    With Monodepth2's unadjusted K (c_x kept) the two differ by a one-pixel shift; this test
    checks the exact c_x → W−1−c_x form.
    """
    geometry = pytest.importorskip("dnet_jax.geometry")
    import cv2

    a, b = ds.get(2, flip=False), ds.get(2, flip=True)
    folder, frame, side = ds.filenames[2].split()
    depth = S.load_truth(root, folder, int(frame), side)["depth"]
    depth = cv2.resize(np.where(depth > 0, depth, 80.0), (W, H), interpolation=cv2.INTER_NEAREST)[
        None, :, :, None
    ]
    F = np.diag([-1.0, 1.0, 1.0, 1.0]).astype(np.float32)
    poses = [a["stereo_T"], _pose(0.01, -0.03, 0.005, [0.05, -0.02, 0.9])]
    flipped_poses = [b["stereo_T"], F @ poses[1] @ F]
    np.testing.assert_allclose(
        flipped_poses[0], F @ poses[0] @ F
    )  # stereo_T sign = mirrored baseline
    src_index = {0: 3, 1: 2}  # stereo partner, frame +1
    naive = []
    for i, (T, Tf) in enumerate(zip(poses, flipped_poses)):
        src, srcf = a["color_0"][src_index[i]][None], b["color_0"][src_index[i]][None]
        warped = np.asarray(geometry.inverse_warp(src, depth, T[None], a["K_0"][None]))
        warped_f = np.asarray(
            geometry.inverse_warp(srcf, depth[:, :, ::-1], Tf[None], b["K_0"][None])
        )
        np.testing.assert_allclose(warped_f, warped[:, :, ::-1], atol=2e-5)
        naive.append(
            np.abs(
                np.asarray(geometry.inverse_warp(srcf, depth[:, :, ::-1], Tf[None], a["K_0"][None]))
                - warped[:, :, ::-1]
            ).max()
        )
    assert max(naive) > 1e-2  # an unadjusted K would not commute


def test_scaled_intrinsics_flip_per_scale():
    Ks = scaled_intrinsics(
        np.array([[0.58, 0, 0.5, 0], [0, 1.92, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        192,
        640,
        4,
        flip=True,
    )
    assert [K[0, 2] for K in Ks] == [319.0, 159.0, 79.0, 39.0]
    assert [K[1, 2] for K in Ks] == [96.0, 48.0, 24.0, 12.0]


# ---- loader ---------------------------------------------------------------------------------


def _all(loader):
    return [b for b in loader]


def test_loader_determinism_and_epochs(ds):
    kw = dict(batch_size=3, shuffle=True, seed=7, num_workers=2)
    a = _all(Loader(ds, epoch=0, **kw))
    b = _all(
        Loader(ds, epoch=0, num_workers=0, **{k: v for k, v in kw.items() if k != "num_workers"})
    )
    c = _all(Loader(ds, epoch=1, **kw))
    assert len(a) == len(ds) // 3 == len(Loader(ds, **kw))
    for x, y in zip(a, b):
        assert set(x) == set(ds[0])
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert (
        x["color_aug"].shape == (3, 4, H, W, 3)
        and x["K_0"].shape == (3, 4, 4)
        and x["index"].dtype == np.int64
    )
    assert [z["index"].tolist() for z in a] != [z["index"].tolist() for z in c]
    seen = np.concatenate([z["index"] for z in a])
    assert len(set(seen.tolist())) == len(seen)


def test_augmentation_keyed_by_sample_index(ds):
    """A sample's augmentation depends on (seed, epoch, index), not on its batch position."""
    shuffled = {
        int(i): x
        for b in Loader(ds, 2, True, seed=3, num_workers=2)
        for i, x in zip(b["index"], b["color_aug"])
    }
    ordered = {
        int(i): x
        for b in Loader(ds, 2, False, seed=3, num_workers=2)
        for i, x in zip(b["index"], b["color_aug"])
    }
    common = sorted(set(shuffled) & set(ordered))
    assert len(common) >= 4
    for i in common:
        np.testing.assert_array_equal(shuffled[i], ordered[i])
    other = {
        int(i): x
        for b in Loader(ds, 2, False, seed=4, num_workers=2)
        for i, x in zip(b["index"], b["color_aug"])
    }
    assert any(not np.array_equal(other[i], ordered[i]) for i in common)


def test_loader_resume_mid_epoch(ds):
    full = _all(Loader(ds, 2, True, seed=5, epoch=2, num_workers=2))
    tail = _all(Loader(ds, 2, True, seed=5, epoch=2, num_workers=2, start_step=3))
    assert len(tail) == len(full) - 3
    for x, y in zip(full[3:], tail):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    loader = Loader(ds, 2, True, seed=5)
    loader.set_epoch(2, start_step=3)
    np.testing.assert_array_equal(next(iter(loader))["color_aug"], full[3]["color_aug"])


def test_loader_host_sharding(ds):
    single = _all(Loader(ds, 4, True, seed=9, num_workers=0))
    hosts = [
        _all(Loader(ds, 2, True, seed=9, num_workers=1, process_index=p, process_count=2))
        for p in range(2)
    ]
    assert len(hosts[0]) == len(hosts[1]) == len(single)
    for step, g in enumerate(single):
        np.testing.assert_array_equal(
            g["index"], np.concatenate([hosts[0][step]["index"], hosts[1][step]["index"]])
        )
        np.testing.assert_array_equal(g["color_aug"][2:], hosts[1][step]["color_aug"])
    with pytest.raises(ValueError, match="process_index must be in"):
        Loader(ds, 2, True, seed=0, process_index=2, process_count=2)


def test_loader_drop_last(ds):
    n = len(ds)
    keep = _all(Loader(ds, 4, False, seed=0, drop_last=False, num_workers=0))
    assert len(keep) == -(-n // 4) and sum(len(b["index"]) for b in keep) == n
    with pytest.raises(ValueError, match="gives no batch"):
        Loader(ds, n + 1, False, seed=0)


def test_data_side_never_imports_jax():
    import subprocess
    import sys

    code = (
        "import sys, dnet_jax.data.kitti, dnet_jax.data.pipeline, dnet_jax.data.split_files, "
        "dnet_jax.data.synthetic_kitti, dnet_jax.data.gt_depths, dnet_jax.synthetic, dnet_jax.splits, "
        "dnet_jax.export_gt; print('jax' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


def test_pad_batch_repeats_the_last_item_up_to_the_compiled_size():
    from dnet_jax.data.pipeline import pad_batch

    x = np.arange(6.0).reshape(3, 2)
    k = np.arange(3)
    px, pk = pad_batch(5, x, k)
    np.testing.assert_array_equal(px, [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    np.testing.assert_array_equal(pk, [0, 1, 2, 2, 2])
    (full,) = pad_batch(3, x)  # already the size: the same array back
    assert full is x
