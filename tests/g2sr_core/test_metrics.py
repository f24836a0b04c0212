import math

import numpy as np
import pytest

from g2sr_core.metrics import depth_metrics, mean_metrics


def test_depth_metrics_known_values():
    gt = np.full((4, 5), 2.0, dtype=np.float32)
    gt[0, 0] = 0.3  # below 0.5 m: not scored, not in coverage
    gt[0, 1] = np.nan
    pred = np.full_like(gt, 2.2)
    pred[3, :] = 4.0  # ratio 2: fails delta
    opacity = np.ones_like(gt)
    opacity[2, 0] = 0.2  # uncovered
    m = depth_metrics(pred, opacity, gt)
    assert m.gt_pixels == 18
    assert m.scored_pixels == 17
    assert m.coverage == pytest.approx(17 / 18)
    assert m.abs_diff_m == pytest.approx((12 * 0.2 + 5 * 2.0) / 17, rel=1e-5)
    assert m.abs_rel == pytest.approx((12 * 0.1 + 5 * 1.0) / 17, rel=1e-5)
    assert m.delta_125 == pytest.approx(12 / 17)


def test_depth_metrics_no_scale_alignment():
    gt = np.linspace(1, 3, 100, dtype=np.float32).reshape(10, 10)
    m = depth_metrics(gt * 1.1, np.ones_like(gt), gt)
    assert m.abs_rel == pytest.approx(0.1, rel=1e-4)  # a median-scaled metric would give 0


def test_depth_metrics_empty_and_shape_errors():
    gt = np.full((3, 3), 2.0, dtype=np.float32)
    m = depth_metrics(np.full_like(gt, np.nan), np.zeros_like(gt), gt)
    assert m.coverage == 0.0 and math.isnan(m.abs_rel)
    with pytest.raises(ValueError, match="shape"):
        depth_metrics(np.zeros((2, 2)), np.zeros((3, 3)), gt)


def test_mean_metrics_ignores_nan_windows():
    gt = np.full((3, 3), 2.0, dtype=np.float32)
    good = depth_metrics(gt * 1.05, np.ones_like(gt), gt)
    empty = depth_metrics(np.full_like(gt, np.nan), np.zeros_like(gt), gt)
    mm = mean_metrics([good, empty])
    assert mm["abs_rel"] == pytest.approx(0.05, rel=1e-4)
    assert mm["coverage"] == pytest.approx(0.5)
