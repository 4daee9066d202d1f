import math

import numpy as np
import pytest
import torch

from msdc_ext import metrics
from msdc_ext.inference import _signed_error


def test_disparity_metrics_hand_computed():
    gt = torch.tensor([[10.0, 20.0, 0.0], [5.0, 7.0, 3.0]])  # 0 = unlabelled
    pred = torch.tensor([[10.5, 22.5, 99.0], [5.0, 1.0, 4.0]])
    # labelled errors: 0.5, 2.5, 0, 6, 1
    m = metrics.disparity_metrics(pred, gt)
    assert m["pixels"] == 5
    assert m["epe"] == pytest.approx(10 / 5) and m["mae"] == m["epe"]
    assert m["rms"] == pytest.approx(math.sqrt((0.25 + 6.25 + 0 + 36 + 1) / 5))
    assert m["bad_1"] == pytest.approx(40.0)  # 2.5 and 6 (an error of exactly 1 is not > 1)
    assert m["bad_2"] == pytest.approx(40.0) and m["bad_3"] == pytest.approx(20.0) and m["bad_5"] == pytest.approx(20.0)


def test_labelled_mask_with_max_disp_and_inf():
    gt = np.array([[0.0, 5.0, 192.0], [np.inf, 191.5, -1.0]])
    np.testing.assert_array_equal(metrics.labelled_mask(gt, max_disp=192).numpy(), [[0, 1, 0], [0, 1, 0]])
    m = metrics.disparity_metrics(np.zeros((2, 3)), gt, valid=metrics.labelled_mask(gt, 192))
    assert m["pixels"] == 2 and m["epe"] == pytest.approx((5 + 191.5) / 2)


def test_empty_valid_gives_nan_not_error():
    m = metrics.disparity_metrics(torch.ones(2, 2), torch.zeros(2, 2))
    assert m["pixels"] == 0 and math.isnan(m["epe"])


def test_a_nan_prediction_is_bad_at_every_threshold():
    gt = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    pred = torch.tensor([[10.0, float("nan"), 30.0, 40.0]])
    m = metrics.disparity_metrics(pred, gt)
    assert math.isnan(m["epe"]) and m["bad_1"] == m["bad_5"] == pytest.approx(25.0)
    kitti2015 = metrics.KITTI2015Metrics()
    kitti2015.update(pred, gt)
    assert kitti2015.compute()["d1_all"] == pytest.approx(25.0)
    assert metrics.KITTI2012Metrics().update(pred, gt, gt)["out_all_5"] == pytest.approx(25.0)
    assert _signed_error(torch.tensor([0.5, float("nan")]))["bad_1"] == pytest.approx(50.0)  # the shift test's


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="same shape"):
        metrics.disparity_metrics(torch.ones(2, 2), torch.ones(2, 3))


def test_kitti2015_d1_sums_counts_over_images():
    acc = metrics.KITTI2015Metrics()
    gt = torch.tensor([[100.0, 100.0, 10.0, 10.0]])
    # errors: 4 (> 3 but < 5 % of 100: not an outlier), 6 (outlier), 3.5 (outlier: > 3 and > 0.5), 0
    pred = torch.tensor([[104.0, 106.0, 13.5, 10.0]])
    fg = torch.tensor([[False, True, False, False]])
    acc.update(pred, gt, foreground=fg)
    acc.update(torch.tensor([[0.0]]), torch.tensor([[50.0]]))  # one more background outlier
    result = acc.compute()
    assert result["d1_fg"] == pytest.approx(100.0)  # 1 of 1
    assert result["d1_bg"] == pytest.approx(50.0)  # 2 of 4: summed, not averaged per image
    assert result["d1_all"] == pytest.approx(60.0)  # 3 of 5


def test_kitti2012_averages_per_image():
    acc = metrics.KITTI2012Metrics()
    gt = torch.tensor([[10.0, 10.0, 10.0, 10.0]])
    noc = torch.tensor([[10.0, 10.0, 0.0, 0.0]])  # only the first two are non-occluded
    acc.update(torch.tensor([[10.0, 13.0, 16.0, 10.0]]), noc, gt)  # errors 0, 3, 6, 0
    acc.update(torch.tensor([[10.0, 10.0, 10.0, 10.0]]), noc, gt)
    result = acc.compute()
    assert result["out_noc_2"] == pytest.approx((50 + 0) / 2)
    assert result["out_all_3"] == pytest.approx((25 + 0) / 2)  # error 3 is not > 3
    assert result["out_all_5"] == pytest.approx((25 + 0) / 2)
    assert result["avg_noc"] == pytest.approx((1.5 + 0) / 2)
    assert result["avg_all"] == pytest.approx((9 / 4 + 0) / 2)
    with pytest.raises(ValueError, match="no image"):
        metrics.KITTI2012Metrics().compute()


def test_fill_holes_row_min_and_border_extension():
    disparity = np.array([[0, 8, 0, 0, 3, 0], [0, 0, 0, 0, 0, 0], [5, 0, 0, 0, 0, 9]], dtype=np.float32)
    valid = disparity > 0
    filled, density = metrics.fill_holes(disparity, valid)
    np.testing.assert_array_equal(filled, [[8, 8, 3, 3, 3, 3], [0, 0, 0, 0, 0, 0], [5, 5, 5, 5, 5, 9]])
    assert density == pytest.approx(4 / 18)
