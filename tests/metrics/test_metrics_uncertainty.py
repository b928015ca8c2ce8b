"""Uncertainty metrics against hand-computed values and scipy."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from evidential_fusion.metrics import (
    PredictiveMetrics,
    SparsificationMetrics,
    UncertaintyMetrics,
    average_ranks,
    calibration_curve,
    calibration_error,
    interval_coverage,
    pearson_correlation,
    predictive_nll,
    removal_fractions,
    sparsification,
    spearman_correlation,
)
from evidential_fusion.nig import NIG


def test_sparsification_by_hand():
    error = torch.tensor([1.0, 2.0, 3.0, 4.0])
    worst_ranking = torch.tensor([4.0, 3.0, 2.0, 1.0])  # most uncertain = smallest error
    result = sparsification(error, worst_ranking, num_bins=2)
    torch.testing.assert_close(result.fractions, torch.tensor([0.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(result.curve, torch.tensor([2.5, 3.5], dtype=torch.float64))
    torch.testing.assert_close(result.oracle, torch.tensor([2.5, 1.5], dtype=torch.float64))
    assert result.ause == pytest.approx((0 + 2) / 2 * 0.5)
    assert result.aurg == pytest.approx((0 + -1) / 2 * 0.5)


def test_kept_counts_use_floor_of_the_removed_fraction():
    error = torch.arange(10, dtype=torch.float64)  # oracle keeps the smallest errors
    result = sparsification(error, error, num_bins=4)
    # removed floor(10·f) for f = 0, .25, .5, .75 -> kept 10, 8, 5, 3
    expected = [error[:10].mean(), error[:8].mean(), error[:5].mean(), error[:3].mean()]
    torch.testing.assert_close(result.curve, torch.tensor(expected, dtype=torch.float64))
    assert result.ause == 0.0
    normalised = sparsification(error, error, num_bins=4, normalize=True)
    torch.testing.assert_close(normalised.curve, result.curve / error.mean())


def test_ause_is_zero_for_the_oracle_and_positive_for_random():
    generator = torch.Generator().manual_seed(0)
    error = torch.rand(5000, generator=generator, dtype=torch.float64) ** 2 * 5
    oracle = sparsification(error, error)
    assert oracle.ause == 0.0 and oracle.aurg > 0
    random = sparsification(error, torch.rand(5000, generator=generator, dtype=torch.float64))
    assert random.ause > 0.5 and abs(random.aurg) < 0.1
    informative = sparsification(error, error + torch.rand(5000, generator=generator, dtype=torch.float64))
    assert 0 < informative.ause < random.ause and informative.aurg > 0
    assert removal_fractions().tolist() == [k / 20 for k in range(20)]


def test_sparsification_respects_masks():
    error = torch.tensor([[1.0, 100.0], [3.0, 2.0]])
    mask = torch.tensor([[True, False], [True, True]])
    result = sparsification(error, error, mask, num_bins=2)
    # errors 1, 3, 2: keep 3 − floor(1.5) = 2 pixels at f = 0.5, the errors 1 and 2
    torch.testing.assert_close(result.curve, torch.tensor([2.0, 1.5], dtype=torch.float64))
    with pytest.raises(ValueError, match="at least one"):
        sparsification(error, error, torch.zeros_like(mask))


def test_correlations_match_scipy():
    rng = np.random.default_rng(1)
    error = rng.gamma(2.0, size=400)
    uncertainty = np.round(error + rng.normal(0, 1, 400), 1)  # rounding creates ties
    assert pearson_correlation(uncertainty, error) == pytest.approx(stats.pearsonr(uncertainty, error)[0])
    assert spearman_correlation(uncertainty, error) == pytest.approx(stats.spearmanr(uncertainty, error)[0])
    np.testing.assert_allclose(average_ranks(torch.tensor(uncertainty)).numpy(), stats.rankdata(uncertainty))
    assert math.isnan(pearson_correlation(np.ones(5), error[:5]))


def _nig(rng, shape):
    return NIG(torch.tensor(rng.uniform(0, 50, shape)), torch.tensor(rng.uniform(0.2, 5, shape)),
               torch.tensor(rng.uniform(1.1, 8, shape)), torch.tensor(rng.uniform(0.5, 6, shape)))


def _scipy_t(nig):
    df = 2 * nig.alpha.numpy()
    scale = np.sqrt(nig.beta.numpy() * (1 + nig.gamma.numpy()) / (nig.gamma.numpy() * nig.alpha.numpy()))
    return stats.t(df=df, loc=nig.delta.numpy(), scale=scale)


def test_nll_coverage_and_calibration_match_scipy():
    rng = np.random.default_rng(2)
    nig = _nig(rng, (3, 4))
    target = torch.tensor(rng.uniform(0, 50, (3, 4)))
    reference = _scipy_t(nig)
    assert predictive_nll(nig, target) == pytest.approx(-reference.logpdf(target.numpy()).mean(), rel=1e-10)
    for level, value in interval_coverage(nig, target, levels=(0.5, 0.9)).items():
        low, high = reference.interval(level)
        inside = (target.numpy() >= low) & (target.numpy() <= high)
        assert value == pytest.approx(inside.mean())
    u = reference.cdf(target.numpy())
    levels, observed = calibration_curve(nig, target, levels=(0.25, 0.5, 0.75))
    assert levels.tolist() == [0.25, 0.5, 0.75]
    np.testing.assert_allclose(observed.numpy(), [(u <= p).mean() for p in (0.25, 0.5, 0.75)])
    expected_error = np.mean([abs((u <= p).mean() - p) for p in (0.25, 0.5, 0.75)])
    assert calibration_error(nig, target, levels=(0.25, 0.5, 0.75)) == pytest.approx(expected_error)
    # a (delta, gamma, alpha, beta) tuple works the same
    assert predictive_nll(nig.as_tuple(), target) == pytest.approx(predictive_nll(nig, target))


def test_calibrated_predictions_are_calibrated_and_overconfident_ones_are_not():
    rng = np.random.default_rng(3)
    nig = _nig(rng, (20_000,))
    target = torch.tensor(_scipy_t(nig).rvs(random_state=4))
    assert calibration_error(nig, target) < 0.01
    coverage = interval_coverage(nig, target, levels=(0.5, 0.9, 0.95))
    for level, value in coverage.items():
        assert abs(value - level) < 0.01
    overconfident = NIG(nig.delta, nig.gamma, nig.alpha, nig.beta / 25)  # scale / 5
    assert calibration_error(overconfident, target) > 0.1
    assert interval_coverage(overconfident, target, levels=(0.9,))[0.9] < 0.5


def test_predictive_accumulator_pooled_versus_per_image():
    rng = np.random.default_rng(5)
    nig = _nig(rng, (2, 3, 3))
    target = torch.tensor(rng.uniform(0, 50, (2, 3, 3)))
    mask = torch.ones(2, 3, 3, dtype=torch.bool)
    mask[1, :, 1:] = False  # image 1 keeps 3 pixels, image 0 keeps 9
    metric = PredictiveMetrics(coverage_levels=(0.9,), calibration_levels=(0.5,))
    metric.update(nig, target, mask)
    out = metric.compute()
    logpdf = _scipy_t(nig).logpdf(target.numpy())
    nll0, nll1 = -logpdf[0].mean(), -logpdf[1][mask[1].numpy()].mean()
    assert out["nll_pooled"] == pytest.approx((9 * nll0 + 3 * nll1) / 12)
    assert out["nll_per_image"] == pytest.approx((nll0 + nll1) / 2)
    u = _scipy_t(nig).cdf(target.numpy())
    below0, below1 = (u[0] <= 0.5).mean(), (u[1][mask[1].numpy()] <= 0.5).mean()
    assert out["calibration_error_pooled"] == pytest.approx(abs((9 * below0 + 3 * below1) / 12 - 0.5))
    assert out["calibration_error_per_image"] == pytest.approx((abs(below0 - 0.5) + abs(below1 - 0.5)) / 2)
    assert out["num_pixels"] == 12 and out["num_images"] == 2
    empty = PredictiveMetrics()
    empty.update(nig, target, torch.zeros_like(mask))
    assert math.isnan(empty.compute()["nll_pooled"]) and empty.compute()["num_images"] == 0


def test_sparsification_accumulator_streams_exactly():
    rng = np.random.default_rng(6)
    error = torch.tensor(rng.gamma(2.0, size=(4, 8, 8)))
    uncertainty = error + torch.tensor(rng.uniform(0, 2, (4, 8, 8)))
    metric = SparsificationMetrics(num_bins=10, keep_pixels=True)
    metric.update(error[:1], uncertainty[:1])
    metric.update(error[1:], uncertainty[1:])
    out = metric.compute()
    per_image = [sparsification(error[b], uncertainty[b], num_bins=10).ause for b in range(4)]
    assert out["ause_per_image"] == pytest.approx(np.mean(per_image))
    assert out["ause_pooled"] == pytest.approx(sparsification(error, uncertainty, num_bins=10).ause, rel=1e-6)
    flat_e, flat_u = error.reshape(-1).numpy(), uncertainty.reshape(-1).numpy()
    assert out["pearson_pooled"] == pytest.approx(stats.pearsonr(flat_u, flat_e)[0], rel=1e-10)
    assert out["spearman_pooled"] == pytest.approx(stats.spearmanr(flat_u, flat_e)[0], rel=1e-6)
    assert out["pearson_per_image"] == pytest.approx(
        np.mean([stats.pearsonr(uncertainty[b].reshape(-1), error[b].reshape(-1))[0] for b in range(4)]))
    image_means = (uncertainty.mean((1, 2)).numpy(), error.mean((1, 2)).numpy())
    assert out["pearson_image_level"] == pytest.approx(stats.pearsonr(*image_means)[0])
    assert len(out["curve_per_image"]) == 10 and out["num_images"] == 4


def test_uncertainty_metrics_combines_everything():
    rng = np.random.default_rng(7)
    nig = _nig(rng, (2, 6, 6))
    target = torch.tensor(rng.uniform(0, 50, (2, 6, 6)))
    metric = UncertaintyMetrics(uncertainties=("aleatoric", "epistemic"))
    metric.update(nig, target)
    out = metric.compute()
    error = (nig.delta - target).abs()
    expected = np.mean([sparsification(error[b], nig.epistemic[b]).ause for b in range(2)])
    assert out["epistemic/ause_per_image"] == pytest.approx(expected)
    assert "aleatoric/pearson_pooled" in out and "coverage_0.9_pooled" in out and "nll_per_image" in out
    with pytest.raises(ValueError, match="unknown uncertainties"):
        UncertaintyMetrics(uncertainties=("total",))


def test_the_accumulator_returns_each_images_curves_and_can_leave_out_rank_correlations():
    rng = np.random.default_rng(8)
    error = torch.tensor(rng.gamma(2.0, size=(3, 8, 8)))
    uncertainty = error + torch.tensor(rng.uniform(0, 2, (3, 8, 8)))
    mask = torch.ones(3, 8, 8, dtype=torch.bool)
    mask[1] = False  # an image with no scored pixel
    full = SparsificationMetrics(keep_pixels=True)
    lean = SparsificationMetrics(keep_pixels=True, rank_correlations=False)
    curves = full.update(error, uncertainty, mask)
    assert lean.update(error, uncertainty, mask)[0].ause == curves[0].ause
    assert curves[1] is None and len(curves) == 3
    for b in (0, 2):
        expected = sparsification(error[b], uncertainty[b])
        assert curves[b].ause == expected.ause and curves[b].aurg == expected.aurg
        torch.testing.assert_close(curves[b].curve, expected.curve, rtol=0, atol=0)
    with_ranks, without = full.compute(), lean.compute()
    assert {"spearman_pooled", "spearman_per_image"} <= set(with_ranks)
    assert not any("spearman" in key for key in without)
    assert {key: value for key, value in with_ranks.items() if "spearman" not in key} == without
