"""The reference loader's resize: PIL's antialiased Lanczos, each scale made from the one above.

Independent truth: a separable float64 Lanczos-3 resampler written here from the published
algorithm (output pixel i centred at ``(i + 0.5)·r`` in the input, ``r = n_in / n_out``, taps
``sinc(x)·sinc(x/3)`` stretched by ``max(r, 1)``, normalised; rows first, then columns, rounding to
8 bits between the passes), chained over the scales as the reference's ``preprocess`` does.
"""

import numpy as np
import pytest

from dnet_jax.config import Config
from dnet_jax.data import pipeline


def _lanczos(x):
    x = np.abs(x)
    return np.where(x < 3.0, np.sinc(x) * np.sinc(x / 3.0), 0.0)


def _weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) resampling matrix of one axis."""
    r = n_in / n_out
    stretch = max(r, 1.0)
    support = 3.0 * stretch
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        centre = (i + 0.5) * r
        lo = max(int(centre - support + 0.5), 0)
        hi = min(int(centre + support + 0.5), n_in)
        j = np.arange(lo, hi)
        w = _lanczos((j - centre + 0.5) / stretch)
        m[i, lo:hi] = w / w.sum()
    return m


def _resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """uint8 (H0, W0, 3) -> uint8 (h, w, 3): horizontal pass, 8-bit rounding, vertical pass."""
    x = np.einsum("wj,hjc->hwc", _weights(img.shape[1], w), img.astype(np.float64))
    x = np.clip(np.round(x), 0, 255)
    y = np.einsum("hi,iwc->hwc", _weights(img.shape[0], h), x)
    return np.clip(np.round(y), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def raw():
    """A textured 150x500 frame: smooth gradients plus sharp edges and noise."""
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:150, 0:500]
    img = np.stack(
        [127 + 100 * np.sin(u / 7.0), 255 * ((u // 13 + v // 9) % 2), 127 + 100 * np.cos(v / 5.0)],
        -1,
    ) + rng.normal(0, 12, (150, 500, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_lanczos_pyramid_is_pil_lanczos_chained_over_the_scales(raw):
    got = pipeline.lanczos_pyramid(raw, 64, 192, 4)
    level = raw
    for s, g in enumerate(got):
        h, w = 64 >> s, 192 >> s
        level = _resize(level, h, w)
        assert g.shape == (h, w, 3) and g.dtype == np.float32
        diff = np.abs(g * 255.0 - level)
        assert diff.max() <= 1.0 + 1e-3, (s, diff.max())  # one 8-bit level at most
        assert diff.mean() < 0.01, (s, diff.mean())


def test_chained_and_area_pyramids_differ_from_it(raw):
    """The check tells the filters apart: resizing scale 2 straight from the raw frame, or by
    area, lands far further from the chained Lanczos than its own rounding."""
    got = pipeline.lanczos_pyramid(raw, 64, 192, 3)[2] * 255.0
    direct = _resize(raw, 16, 48)
    area = pipeline.area_pyramid(raw, 64, 192, 3)[2] * 255.0
    assert np.abs(got - direct).mean() > 0.5
    assert np.abs(got - area).mean() > 0.5


def test_lanczos_flip_mirrors_the_raw_frame_first(raw):
    flipped = pipeline.lanczos_pyramid(raw, 64, 192, 2, flip=True)
    ref = pipeline.lanczos_pyramid(np.ascontiguousarray(raw[:, ::-1]), 64, 192, 2)
    for a, b in zip(flipped, ref):
        np.testing.assert_array_equal(a, b)


def test_resize_pyramid_dispatches_and_rejects_an_unknown_filter(raw):
    np.testing.assert_array_equal(
        pipeline.resize_pyramid(raw, 64, 192, 1, resize_filter="area")[0],
        pipeline.area_pyramid(raw, 64, 192, 1)[0],
    )
    with pytest.raises(ValueError, match="'cubic'.*area, lanczos"):
        pipeline.resize_pyramid(raw, 64, 192, 1, resize_filter="cubic")


def test_resize_filter_default_follows_the_dataset():
    assert Config(dataset="kitti").resolved_resize_filter == "lanczos"
    assert Config(dataset="kitti_odom").resolved_resize_filter == "lanczos"
    assert Config().resolved_resize_filter == "area"
    assert Config(resize_filter="lanczos").resolved_resize_filter == "lanczos"
