"""Monodepth2's K in pixels, against the values written out by hand."""

import numpy as np

from dnet_jax import camera
from dnet_jax.data import pipeline, synthetic_kitti


def test_intrinsics_at_192x640_by_hand():
    # f_x = 0.58 · 640, f_y = 1.92 · 192, c = (320, 96)
    want = np.array([[371.2, 0, 320], [0, 368.64, 96], [0, 0, 1]])
    np.testing.assert_allclose(camera.intrinsics(192, 640), want, rtol=1e-7)
    K4 = camera.intrinsics(192, 640, homogeneous=True)
    assert K4.shape == (4, 4) and K4.dtype == np.float32
    np.testing.assert_allclose(K4[:3, :3], want, rtol=1e-7)
    np.testing.assert_array_equal(K4[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(K4[:3, 3], [0, 0, 0])


def test_every_user_reads_the_same_K():
    np.testing.assert_allclose(
        pipeline.MONODEPTH2_K[:3, :3], [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], rtol=1e-7
    )
    # the synthetic set's own camera at its 188x620: 0.58 · 620, 1.92 · 188, (310, 94)
    np.testing.assert_allclose(
        synthetic_kitti.intrinsics(188, 620),
        [[359.6, 0, 310], [0, 360.96, 94], [0, 0, 1]],
        rtol=1e-7,
    )
    K = camera.intrinsics(375, 1242, np.array([[0.5, 0, 0.25], [0, 1.5, 0.75], [0, 0, 1]]))
    np.testing.assert_allclose(K, [[621, 0, 310.5], [0, 562.5, 281.25], [0, 0, 1]], rtol=1e-7)
