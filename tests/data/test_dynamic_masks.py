"""Dynamic-object masks: the synthetic set's writer, their pyramid, the loader's ``static_{s}``
and the errors on bad mask input."""

import cv2
import jax
import numpy as np
import pytest

from dnet_jax import losses

from dnet_jax.data import dynamic_masks as DM
from dnet_jax.data import kitti, synthetic_kitti
from dnet_jax.data.images import CorruptImageError, MissingFrameError
from dnet_jax.training.step import device_batch
from experiments import dynamic_masks as write

JAM = "2030_01_01/2030_01_01_drive_0001_sync"  # drive 1 of every set is a jam drive


@pytest.fixture(scope="module")
def masked_set(synthetic_set, tmp_path_factory):
    root = synthetic_set(21)
    out = tmp_path_factory.mktemp("masks")
    shares = write.write_masks(root, out)
    return root, out, shares


def test_written_masks_are_the_moving_vehicles_of_the_truth(masked_set):
    """Every frame of both cameras gets a mask; on the jam drive it is exactly the truth's truck
    and van pixels (instance kinds from drive.json), elsewhere empty."""
    root, out, shares = masked_set
    info = synthetic_kitti.load_drive_info(root, JAM)
    moving = {
        i["id"] for i in info["instances"] if i["kind"] in ("truck", "van") and not i["parked"]
    }
    assert moving and shares[JAM]["moving_share_mean"] > 0.01
    assert all(v["frames"] == 10 for v in shares.values())  # 5 frames x 2 cameras
    for side, cam in (("l", 2), ("r", 3)):
        for frame in range(5):
            inst = synthetic_kitti.load_truth(root, JAM, frame, side)["instance"]
            png = cv2.imread(str(out / JAM / f"image_0{cam}" / f"{frame:010d}.png"), -1)
            np.testing.assert_array_equal(png != 0, np.isin(inst, list(moving)))
    for folder, v in shares.items():  # a drive without a jam has nothing moving
        if not synthetic_kitti.load_drive_info(root, folder)["jam"]:
            assert v["moving_share_mean"] == 0.0


def test_static_pyramid_is_the_static_share_of_each_pixel():
    """Scale 0 at the native size is 1 − mask; scale s the mean over 2^s x 2^s blocks (numpy
    reshape-mean, the area filter's value at an integer factor); flip mirrors every scale."""
    rng = np.random.default_rng(0)
    dynamic = rng.random((32, 64)) < 0.3
    pyr = DM.static_pyramid(dynamic, 32, 64, 3)
    for s, m in enumerate(pyr):
        k = 2**s
        expect = (~dynamic).reshape(32 // k, k, 64 // k, k).mean(axis=(1, 3))
        assert m.shape == (32 // k, 64 // k, 1) and m.dtype == np.float32
        np.testing.assert_allclose(m[..., 0], expect, atol=1e-6)
    for m, f in zip(pyr, DM.static_pyramid(dynamic, 32, 64, 3, flip=True)):
        np.testing.assert_array_equal(f, m[:, ::-1])


def test_loader_gives_the_target_frames_static_weights(masked_set):
    root, out, _ = masked_set
    lines = [f"{JAM} 2 l", f"{JAM} 2 r"]
    ds = kitti.KITTIRAWDataset(root, lines, 64, 192, num_scales=4, dynamic_mask_dir=out)
    for i, side in enumerate("lr"):
        truth = synthetic_kitti.load_moving_mask(root, JAM, 2, side)
        plain, flipped = ds.get(i), ds.get(i, flip=True)
        np.testing.assert_array_equal(plain["static_0"][..., 0], (~truth).astype(np.float32))
        np.testing.assert_array_equal(flipped["static_0"][..., 0], (~truth[:, ::-1]).astype(float))
        assert plain["static_3"].shape == (8, 24, 1)
    assert "static_0" not in kitti.KITTIRAWDataset(root, lines, 64, 192).get(0)


def test_bad_mask_input_is_named(masked_set, tmp_path):
    root, out, _ = masked_set
    with pytest.raises(FileNotFoundError, match="--dynamic_mask_dir .* is not a directory"):
        kitti.KITTIRAWDataset(root, [f"{JAM} 2 l"], 64, 192, dynamic_mask_dir=tmp_path / "none")
    with pytest.raises(FileNotFoundError, match="image_02/0000000002.png"):
        kitti.KITTIRAWDataset(root, [f"{JAM} 2 l"], 64, 192, dynamic_mask_dir=tmp_path)
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(MissingFrameError, match="single-channel"):
        DM.read_mask(colour)
    with pytest.raises(MissingFrameError, match="does not exist"):
        DM.read_mask(tmp_path / "absent.png")
    # a mask of another size than its image (a segmenter's crop): named with both sizes
    small = tmp_path / "small"
    p = DM.mask_path(small, JAM, 2, cam=2)
    p.parent.mkdir(parents=True)
    cv2.imwrite(str(p), np.zeros((32, 96), np.uint8))
    ds = kitti.KITTIRAWDataset(root, [f"{JAM} 2 l"], 64, 192, dynamic_mask_dir=small)
    with pytest.raises(CorruptImageError, match=r"0000000002.png is 32x96, its image 64x192"):
        ds.get(0)


def test_the_train_step_receives_the_static_weights():
    """The batch the step consumes keeps every ``static_{s}``, as float32."""
    batch = {"color_0": np.zeros((1, 3, 4, 4, 3)), "static_0": np.ones((1, 4, 4, 1), bool),
             "static_3": np.ones((1, 1, 1, 1)), "index": np.zeros(1), "depth_gt": np.zeros(1)}  # fmt: skip
    out = device_batch(batch)
    assert set(out) == {"color_0", "static_0", "static_3"}
    assert out["static_0"].dtype == np.float32


# ---------------------------------------------------------------------------------------------
# the loss's static weights
# ---------------------------------------------------------------------------------------------
TB, TH, TW = 2, 32, 64
ALL = (0, 1, 2, 3)
_total = jax.jit(losses.total_loss, static_argnames=("config",))


def pyramid(x, scales):
    """2^s box means of (..., H, W, C) arrays, one per scale."""
    out = []
    for s in scales:
        k, sh = 2**s, x.shape
        y = x.reshape(sh[:-3] + (sh[-3] // k, k, sh[-2] // k, k, sh[-1])).mean(axis=(-4, -2))
        out.append(y.astype(np.float32))
    return tuple(out)


def intrinsics():
    K = np.tile(np.eye(4, dtype=np.float32), (TB, 1, 1))
    K[:, 0, 0] = K[:, 1, 1] = 40.0
    K[:, 0, 2], K[:, 1, 2] = TW / 2, TH / 2
    return K


@pytest.mark.parametrize("full_res", [False, True], ids=["dnet", "monodepth2"])
def test_static_weights_leave_dynamic_pixels_out_of_the_photometric_term(full_res):
    """Sources = target + c on the static pixels and + c2 on a dynamic block (aligned to 8 px, so
    every scale's box pyramid of the mask is exact), identity pose, L1, no auto-mask. With the
    block's weight 0: L_p,s = c at every scale; with weight ½ on it: the weighted mean
    (c·A + ½·c2·B) / (A + ½·B) of the block's share B; without weights: c·A + c2·B."""
    rng = np.random.default_rng(8)
    c, c2 = 0.125, 0.25
    target = rng.uniform(0.2, 0.6, (TB, 1, TH, TW, 3)).astype(np.float32)
    block = np.zeros((TB, TH, TW, 1), np.float32)
    block[0, 8:24, 16:48] = 1.0  # sample 0 only: the weights' sum runs over the batch
    shift = c + (c2 - c) * block[:, None]
    frames = np.concatenate([target, target + shift, target - shift], axis=1)
    poses = np.tile(np.eye(4, dtype=np.float32), (TB, 2, 1, 1))
    disp = rng.uniform(0.05, 0.95, (TB, TH, TW, 1)).astype(np.float32)
    cfg = losses.LossConfig(
        scales=ALL, no_ssim=True, disable_automasking=True, full_res_multiscale=full_res
    )
    disps, colors = pyramid(disp, ALL), pyramid(frames, ALL)
    b = block.mean()
    for weight, expect in ((None, c * (1 - b) + c2 * b),
                           (0.0, c),
                           (0.5, (c * (1 - b) + 0.5 * c2 * b) / (1 - b + 0.5 * b))):  # fmt: skip
        static = None if weight is None else pyramid(1.0 - (1.0 - weight) * block, ALL)
        _, aux = _total(disps, colors, poses, intrinsics(), None, config=cfg, static=static)
        np.testing.assert_allclose(np.asarray(aux["photometric"]), expect, rtol=1e-4)
    with pytest.raises(ValueError, match="static at scale 1"):
        bad = pyramid(1.0 - block, ALL)
        _total(disps, colors, poses, intrinsics(), None, config=cfg, static=(bad[0],) * 4)
