"""Interval calibration metrics against scipy's Student-t (quantiles, CDF, log-density)."""

import math
from statistics import NormalDist

import numpy as np
import pytest
import torch
from scipy import stats

from evidential_fusion import NIG
from evidential_fusion.metrics.calibration import (
    DEFAULT_INTERVAL_LEVELS,
    IntervalCalibration,
    central_coverage,
    coverage_error,
    interval_width,
    standard_t_quantile,
)
from evidential_fusion.metrics.t_quantile_table import RELATIVE_ERROR_BOUND


def random_case(shape, seed):
    g = torch.Generator().manual_seed(seed)
    nig = NIG(torch.randn(shape, generator=g, dtype=torch.float64) * 3 + 10,
              torch.rand(shape, generator=g, dtype=torch.float64) * 2 + 0.1,
              torch.rand(shape, generator=g, dtype=torch.float64) * 8 + 1.01,
              torch.rand(shape, generator=g, dtype=torch.float64) * 3 + 0.05)
    target = nig.delta + 2 * torch.randn(shape, generator=g, dtype=torch.float64)
    return nig, target


def scipy_predictive(nig):
    f = [x.double().numpy() for x in nig.as_tuple()]
    delta, gamma, alpha, beta = f
    return stats.t(df=2 * alpha, loc=delta, scale=np.sqrt(beta * (1 + gamma) / (gamma * alpha)))


@pytest.mark.parametrize("probability", [0.55, 0.75, 0.95, 0.975])
def test_quantile_matches_scipy(probability):
    dof = torch.tensor([2.0, 2.001, 2.3, 3.0, 5.5, 12.0, 40.0, 300.0, 1e4, 1e8], dtype=torch.float64)
    expected = stats.t.ppf(probability, dof.numpy())
    np.testing.assert_allclose(standard_t_quantile(probability, dof).numpy(), expected, rtol=1e-12)


@pytest.mark.parametrize("probability", [0.001, 0.3, 0.5, 0.55, 0.9, 0.975, 0.9995])
def test_quantile_matches_closed_forms_and_the_normal(probability):
    dof = torch.tensor([1.0, 2.0, math.inf], dtype=torch.float64)
    cauchy = math.tan(math.pi * (probability - 0.5))
    two = (2 * probability - 1) / math.sqrt(2 * probability * (1 - probability))
    normal = NormalDist().inv_cdf(probability)  # the standard library's, independent of scipy
    np.testing.assert_allclose(standard_t_quantile(probability, dof).numpy(), [cauchy, two, normal],
                               rtol=1e-9, atol=1e-12)
    assert standard_t_quantile(probability, dof[1:2]).shape == (1,)


def test_quantile_refuses_probabilities_outside_the_open_interval():
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match=r"probability must be in \(0, 1\)"):
            standard_t_quantile(bad, torch.tensor([3.0]))


def test_width_is_the_closed_form_for_two_degrees_of_freedom():
    # α = 1 (ν = 2) lies outside the NIG domain, but its Student-t and interval are defined
    nig = NIG(torch.zeros(2), torch.ones(2), torch.ones(2), torch.tensor([0.5, 2.0]), validate_values=False)
    scale = np.sqrt(np.array([0.5, 2.0]) * 2 / 1)  # β(1+γ)/(γα)
    for level in (0.5, 0.9, 0.99):
        high = (1 + level) / 2
        expected = 2 * scale * (2 * high - 1) / np.sqrt(2 * high * (1 - high))
        np.testing.assert_allclose(interval_width(nig, level).numpy(), expected, rtol=1e-12)


def test_width_coverage_and_error_match_scipy():
    nig, target = random_case((3000,), seed=0)
    dist = scipy_predictive(nig)
    for level in (0.1, 0.5, 0.9, 0.95):
        low, high = dist.interval(level)
        np.testing.assert_allclose(interval_width(nig, level).numpy(), high - low, rtol=1e-10)
    u = dist.cdf(target.numpy())
    expected = [float(np.mean(np.abs(2 * u - 1) <= p)) for p in DEFAULT_INTERVAL_LEVELS]
    np.testing.assert_allclose(central_coverage(nig, target).numpy(), expected)
    assert coverage_error(expected) == pytest.approx(np.mean(np.abs(np.array(expected) - DEFAULT_INTERVAL_LEVELS)))


def test_streaming_metric_pools_and_averages_per_image():
    nig, target = random_case((3, 9, 11), seed=1)
    mask = torch.rand(3, 9, 11, generator=torch.Generator().manual_seed(2)) > 0.3
    mask[2] = False  # an image without scored pixels is left out of the per-image means
    metric = IntervalCalibration()
    metric.update(nig[:2], target[:2], mask[:2])
    metric.update(nig[2:], target[2:], mask[2:])
    out = metric.compute()
    dist = scipy_predictive(nig)
    keep = mask.numpy()
    u = dist.cdf(target.numpy())
    levels = np.array(DEFAULT_INTERVAL_LEVELS)
    covered = np.abs(2 * u - 1)[..., None] <= levels
    widths = np.stack([np.subtract(*dist.interval(p)[::-1]) for p in levels], axis=-1)
    nll = -dist.logpdf(target.numpy())
    np.testing.assert_allclose(out["coverage_pooled"], covered[keep].mean(0))
    # the widths come from the tabulated quantile (metrics/t_quantile_table.py): within its bound
    np.testing.assert_allclose(out["width_pooled"], widths[keep].mean(0), rtol=RELATIVE_ERROR_BOUND)
    assert out["nll_pooled"] == pytest.approx(nll[keep].mean())
    assert out["coverage_error_pooled"] == pytest.approx(np.abs(covered[keep].mean(0) - levels).mean())
    per_image = [covered[b][keep[b]].mean(0) for b in range(2)]
    np.testing.assert_allclose(out["coverage_per_image"], np.mean(per_image, axis=0))
    assert out["coverage_error_per_image"] == pytest.approx(np.mean([np.abs(c - levels).mean() for c in per_image]))
    assert out["nll_per_image"] == pytest.approx(np.mean([nll[b][keep[b]].mean() for b in range(2)]))
    assert out["num_images"] == 2 and out["num_pixels"] == int(keep.sum())


def test_empty_metric_and_bad_levels():
    out = IntervalCalibration().compute()
    assert math.isnan(out["coverage_error_pooled"]) and out["num_pixels"] == 0
    with pytest.raises(ValueError, match="levels"):
        IntervalCalibration(levels=(0.5, 1.0))
    with pytest.raises(ValueError, match="coverages"):
        coverage_error([0.5], levels=(0.5, 0.9))


def test_recalibrated_metrics_match_scipy():
    from evidential_fusion.calibration import QuantileRecalibration

    r = QuantileRecalibration(torch.tensor([0.0, 0.05, 0.5, 0.93, 1.0], dtype=torch.float64),
                              torch.tensor([0.0, 0.2, 0.5, 0.75, 1.0], dtype=torch.float64))
    nig, target = random_case((2, 5, 7), seed=4)
    metric = IntervalCalibration(levels=(0.2, 0.9))
    metric.update(nig, target, recalibration=r)
    out = metric.compute()
    dist = scipy_predictive(nig)
    u = dist.cdf(target.numpy())
    recal = np.interp(u, r.knots.numpy(), r.values.numpy())
    slope = np.diff(r.values.numpy()) / np.diff(r.knots.numpy())
    segment = np.clip(np.searchsorted(r.knots.numpy(), u, side="right") - 1, 0, 3)
    nll = -dist.logpdf(target.numpy()) - np.log(slope[segment])
    assert out["nll_pooled"] == pytest.approx(nll.mean())
    np.testing.assert_allclose(out["coverage_pooled"], [np.mean(np.abs(2 * recal - 1) <= p) for p in (0.2, 0.9)])
    for j, level in enumerate((0.2, 0.9)):
        q = np.interp([(1 - level) / 2, (1 + level) / 2], r.values.numpy(), r.knots.numpy())
        width = dist.ppf(q[1]) - dist.ppf(q[0])
        assert out["width_pooled"][j] == pytest.approx(width.mean(), rel=1e-5)
        np.testing.assert_allclose(interval_width(nig, level, r).numpy(), width, rtol=1e-5)
    np.testing.assert_allclose(central_coverage(nig, target, levels=(0.2, 0.9), recalibration=r).numpy(),
                               out["coverage_pooled"])
