"""Disparity metrics against values computed by hand."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from evidential_fusion.metrics import (
    BadPixelRate,
    D1Error,
    DisparityMetrics,
    EndPointError,
    OcclusionMaskIoU,
    bad_pixel_rate,
    d1_error,
    end_point_error,
    occlusion_mask_iou,
)

# One image, six pixels.  errors: 0, 2, 4, 4, 0.5, 10
TARGET = torch.tensor([[1.0, 2.0, 100.0, 10.0, 50.0, 20.0]])
PRED = torch.tensor([[1.0, 4.0, 104.0, 14.0, 50.5, 30.0]])


def test_epe_and_bad_n_by_hand():
    assert end_point_error(PRED, TARGET) == pytest.approx((0 + 2 + 4 + 4 + 0.5 + 10) / 6)
    assert bad_pixel_rate(PRED, TARGET, 1.0) == pytest.approx(4 / 6)
    assert bad_pixel_rate(PRED, TARGET, 2.0) == pytest.approx(3 / 6)  # strict: error 2 is not > 2
    assert bad_pixel_rate(PRED, TARGET, 3.0) == pytest.approx(3 / 6)
    assert bad_pixel_rate(PRED, TARGET, 0.5) == pytest.approx(4 / 6)
    assert bad_pixel_rate(PRED, TARGET, 0.25) == pytest.approx(5 / 6)


def test_d1_needs_both_the_absolute_and_the_relative_condition():
    # error 4 at target 100: > 3 px but only 4 % -> not an outlier; error 4 at 10: 40 % -> outlier;
    # error 2 at 2: 100 % but only 2 px -> not; error 10 at 20 -> outlier.
    assert d1_error(PRED, TARGET) == pytest.approx(2 / 6)
    metric = D1Error(abs_threshold=3.0, rel_threshold=0.03)
    metric.update(PRED, TARGET)
    assert metric.compute().pooled == pytest.approx(3 / 6)


def test_masks_and_non_finite_targets():
    mask = torch.tensor([[True, True, False, True, False, True]])
    assert end_point_error(PRED, TARGET, mask) == pytest.approx((0 + 2 + 4 + 10) / 4)
    target = TARGET.clone()
    target[0, 5] = float("inf")
    assert end_point_error(PRED, target) == pytest.approx((0 + 2 + 4 + 4 + 0.5) / 5)
    assert math.isnan(end_point_error(PRED, TARGET, torch.zeros_like(mask)))


def test_non_finite_predictions_are_errors_not_dropped():
    pred = PRED.clone()
    pred[0, 0] = float("nan")
    assert bad_pixel_rate(pred, TARGET, 3.0) == pytest.approx(4 / 6)
    assert d1_error(pred, TARGET) == pytest.approx(3 / 6)
    assert math.isnan(end_point_error(pred, TARGET))


def test_per_image_versus_pooled_and_empty_images():
    target = torch.zeros(3, 2, 2)
    pred = torch.zeros(3, 2, 2)
    pred[0] = 1.0  # image 0: 4 pixels, error 1
    pred[1, 0, 0] = 5.0  # image 1: 1 valid pixel, error 5
    mask = torch.ones(3, 2, 2, dtype=torch.bool)
    mask[1] = False
    mask[1, 0, 0] = True
    mask[2] = False  # image 2: nothing to score
    metric = EndPointError()
    metric.update(pred, target, mask)
    result = metric.compute()
    assert result.pooled == pytest.approx((4 * 1 + 5) / 5)
    assert result.per_image == pytest.approx((1 + 5) / 2)
    assert result.count == 5 and result.num_images == 2
    bad = BadPixelRate(3.0)
    bad.update(pred[:2], target[:2], mask[:2])
    bad.update(pred[2:], target[2:], mask[2:])  # streaming over batches gives the same
    assert bad.compute().pooled == pytest.approx(1 / 5) and bad.compute().per_image == pytest.approx(0.5)


def test_collection_with_max_disparity_and_numpy_inputs():
    metrics = DisparityMetrics(bad_thresholds=(1, 3), max_disparity=60.0)
    metrics.update(PRED.numpy(), TARGET.numpy())
    out = metrics.compute()
    # target 100 is excluded; remaining errors 0, 2, 4, 0.5, 10
    assert out["epe"] == pytest.approx(16.5 / 5) and out["num_pixels"] == 5
    assert out["bad_1"] == pytest.approx(3 / 5) and out["bad_3"] == pytest.approx(2 / 5)
    assert out["d1"] == pytest.approx(2 / 5) and out["epe_per_image"] == pytest.approx(out["epe"])
    metrics.reset()
    assert math.isnan(metrics.compute()["epe"])


def test_occlusion_iou_by_hand():
    truth = torch.tensor([[True, True, False, False], [False, False, False, False]])
    probability = torch.tensor([[0.9, 0.2, 0.7, 0.1], [0.1, 0.0, 0.3, 0.2]])
    metric = OcclusionMaskIoU(threshold=0.5)
    metric.update(probability, truth)
    result = metric.compute()
    # image 0: prediction {0, 2}, truth {0, 1}: IoU 1/3; image 1: both empty -> no IoU
    assert result.pooled == pytest.approx(1 / 3) and result.per_image == pytest.approx(1 / 3)
    assert result.num_images == 1
    mask = torch.tensor([[True, False, True, True], [True, True, True, True]])
    assert occlusion_mask_iou(probability > 0.5, truth, mask) == pytest.approx(1 / 2)
    with pytest.raises(ValueError, match="boolean"):
        metric.update(probability, truth.float())


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), batch=st.integers(1, 4))
def test_pooled_and_per_image_match_numpy(seed, batch):
    rng = np.random.default_rng(seed)
    target = rng.uniform(0, 50, (batch, 3, 5))
    pred = target + rng.normal(0, 4, target.shape)
    mask = rng.random(target.shape) > 0.3
    error = np.abs(pred - target)
    metric = DisparityMetrics(bad_thresholds=(2.0,))
    metric.update(torch.from_numpy(pred), torch.from_numpy(target), torch.from_numpy(mask))
    out = metric.compute()
    if mask.any():
        assert out["epe"] == pytest.approx(error[mask].mean())
        assert out["bad_2"] == pytest.approx((error[mask] > 2).mean())
    per_image = [error[b][mask[b]].mean() for b in range(batch) if mask[b].any()]
    if per_image:
        assert out["epe_per_image"] == pytest.approx(np.mean(per_image))


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="shapes differ"):
        end_point_error(torch.zeros(2, 3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="mask must be boolean"):
        end_point_error(torch.zeros(2, 3), torch.zeros(2, 3), torch.ones(2, 3))
