"""The depth metrics against an independent loop-based numpy implementation, and the crop."""

import math

import numpy as np
import pytest

from dnet_jax import metrics


def _reference_errors(gt, pred):
    """Seven metrics written pixel by pixel from their definitions (independent of the module)."""
    n = len(gt)
    s_abs = s_sq = s_se = s_le = 0.0
    c1 = c2 = c3 = 0
    for g, p in zip(gt.tolist(), pred.tolist()):
        s_abs += abs(g - p) / g
        s_sq += (g - p) * (g - p) / g
        s_se += (g - p) * (g - p)
        s_le += (math.log(g) - math.log(p)) ** 2
        delta = max(g / p, p / g)
        c1 += delta < 1.25
        c2 += delta < 1.5625
        c3 += delta < 1.953125
    return [s_abs / n, s_sq / n, math.sqrt(s_se / n), math.sqrt(s_le / n), c1 / n, c2 / n, c3 / n]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_metrics_match_independent_implementation(seed):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 80.0, 500)
    pred = gt * rng.lognormal(0.0, 0.3, 500)  # spread across all three delta thresholds
    got = metrics.compute_errors(gt, pred)
    np.testing.assert_allclose(got, _reference_errors(gt, pred), rtol=1e-12)
    # the thresholds are populated non-trivially, so a swapped threshold would fail
    assert 0.2 < got[4] < got[5] < got[6] < 1.0


def test_metrics_perfect_prediction():
    gt = np.linspace(1, 50, 100)
    np.testing.assert_allclose(metrics.compute_errors(gt, gt), [0, 0, 0, 0, 1, 1, 1], atol=1e-15)


def test_garg_crop_indices_at_kitti_size():
    h, w = 375, 1242
    expected = (int(0.40810811 * h), int(0.99189189 * h), int(0.03594771 * w), int(0.96405229 * w))
    assert expected == (153, 371, 44, 1197)
    assert metrics.garg_crop(h, w) == expected
    m = metrics.crop_mask(h, w)
    rows, cols = np.nonzero(m)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == expected
    assert m.sum() == (371 - 153) * (1197 - 44)


def test_valid_mask_eigen_and_other_splits():
    gt = np.zeros((375, 1242))
    gt[200, 100] = 5.0  # inside the crop, valid
    gt[200, 10] = 5.0  # outside the crop (left)
    gt[100, 100] = 5.0  # outside the crop (top)
    gt[300, 300] = 85.0  # beyond MAX_DEPTH
    gt[300, 301] = 5e-4  # below MIN_DEPTH
    eigen = metrics.valid_mask(gt, use_crop=True)
    assert np.argwhere(eigen).tolist() == [[200, 100]]
    other = metrics.valid_mask(gt, use_crop=False)
    assert other.sum() == 5


def test_median_scale_and_clip():
    gt = np.array([1.0, 2.0, 3.0, 100.0])
    pred = gt / 7.0
    assert metrics.median_scale(gt, pred) == pytest.approx(7.0)
    np.testing.assert_array_equal(metrics.clip_depth([1e-5, 5.0, 90.0]), [1e-3, 5.0, 80.0])
    assert math.isnan(metrics.median_scale(np.array([]), np.array([])))


def test_compute_errors_rejects_bad_input():
    with pytest.raises(ValueError, match="same number"):
        metrics.compute_errors(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="at least one"):
        metrics.compute_errors(np.ones(0), np.ones(0))


def test_format_table_matches_reference_layout():
    text = metrics.format_table([0.1, 0.2, 3.0, 0.25, 0.9, 0.95, 0.99])
    header, values = text.splitlines()
    assert [h.strip() for h in header.split("|")][:7] == list(metrics.METRIC_NAMES)
    assert [float(v) for v in values.rstrip("\\").split("&")[1:]] == [
        0.1,
        0.2,
        3.0,
        0.25,
        0.9,
        0.95,
        0.99,
    ]
