"""NIG container and Student-t predictive against closed forms and scipy."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from evidential_fusion import NIG, NIGValidationError, nig_nll


def _grid(n: int = 9, dtype=torch.float64):
    values = torch.logspace(-4, 4, n, dtype=dtype)
    gamma, alpha_minus_one, beta = torch.meshgrid(values, values, values, indexing="ij")
    alpha = 1 + alpha_minus_one
    delta = torch.linspace(-50, 50, gamma.numel(), dtype=dtype).view_as(gamma)
    return NIG(delta, gamma, alpha, beta)


def _scipy_t(nig: NIG):
    df = (2 * nig.alpha).numpy()
    scale = np.sqrt((nig.beta * (1 + nig.gamma) / (nig.gamma * nig.alpha)).numpy())
    return stats.t(df=df, loc=nig.delta.numpy(), scale=scale)


def test_moments_match_closed_form():
    nig = NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([5.0]), torch.tensor([8.0]))
    assert nig.aleatoric.item() == pytest.approx(8 / 4)
    assert nig.epistemic.item() == pytest.approx(8 / (2 * 4))
    assert nig.variance.item() == pytest.approx(2 + 1)
    assert nig.evidence.item() == pytest.approx(2 * 2 + 5)
    # Var[y] of the Student-t predictive equals aleatoric + epistemic.
    assert nig.predictive().variance.item() == pytest.approx(nig.variance.item())


def test_nll_equals_student_t_negative_log_density_and_scipy():
    nig = _grid()
    target = nig.delta + torch.linspace(-300, 300, nig.delta.numel(), dtype=torch.float64).view_as(nig.delta)
    nll = nig_nll(nig, target)
    ours_logpdf = nig.predictive().log_prob(target)
    reference = torch.from_numpy(_scipy_t(nig).logpdf(target.numpy()))
    torch.testing.assert_close(nll, -reference, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(ours_logpdf, reference, rtol=1e-6, atol=1e-9)


def test_nll_float32_matches_float64_reference():
    nig64 = _grid(7)
    target = nig64.delta + 3.0
    nll32 = nig_nll(nig64.to(torch.float32), target.float())
    reference = -torch.from_numpy(_scipy_t(nig64).logpdf(target.numpy()))
    scale = reference.abs().clamp_min(1.0)
    assert ((nll32.double() - reference).abs() / scale).max() < 1e-5


def test_cdf_matches_scipy():
    nig = _grid(5)
    value = nig.delta + torch.linspace(-20, 20, nig.delta.numel(), dtype=torch.float64).view_as(nig.delta)
    ours = nig.predictive().cdf(value)
    reference = torch.from_numpy(_scipy_t(nig).cdf(value.numpy()))
    torch.testing.assert_close(ours, reference, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("level", [0.5, 0.9, 0.99])
def test_central_intervals_match_scipy_ppf(level):
    dof_half = torch.tensor([1.0, 1.5, 3.0, 10.0, 200.0, 5000.0], dtype=torch.float64)  # 2α in [2, 1e4]
    nig = NIG(torch.full_like(dof_half, 7.0), torch.full_like(dof_half, 0.7), dof_half, torch.full_like(dof_half, 2.0),
              validate_values=False)  # α = 1 (dof 2) lies outside the NIG domain; its Student-t is defined
    lower, upper = nig.predictive().interval(level)
    dist = _scipy_t(nig)
    torch.testing.assert_close(lower, torch.from_numpy(dist.ppf((1 - level) / 2)), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(upper, torch.from_numpy(dist.ppf((1 + level) / 2)), rtol=1e-4, atol=1e-6)


def test_validate_reports_each_problem():
    ok = NIG(torch.zeros(2), torch.ones(2), torch.full((2,), 2.0), torch.ones(2))
    assert ok.validate() is ok
    with pytest.raises(NIGValidationError, match="gamma must be > 0"):
        NIG(torch.zeros(2), torch.zeros(2), torch.full((2,), 2.0), torch.ones(2)).validate()
    with pytest.raises(NIGValidationError, match="alpha must be > 1"):
        NIG(torch.zeros(2), torch.ones(2), torch.ones(2), torch.ones(2)).validate()
    with pytest.raises(NIGValidationError, match="beta must be > 0"):
        NIG(torch.zeros(2), torch.ones(2), torch.full((2,), 2.0), -torch.ones(2)).validate()
    with pytest.raises(NIGValidationError, match="non-finite"):
        NIG(torch.tensor([math.nan, 0.0]), torch.ones(2), torch.full((2,), 2.0), torch.ones(2)).validate()
    with pytest.raises(NIGValidationError, match="broadcast"):
        NIG(torch.zeros(3), torch.ones(2), torch.full((2,), 2.0), torch.ones(2)).validate()


def test_tensor_plumbing_round_trips():
    fields = [torch.randn(2, 5, 6) for _ in range(4)]
    nig = NIG(*fields, validate_values=False)  # plumbing only: random values, most outside the domain
    packed = nig.to_tensor(dim=1)
    assert packed.shape == (2, 4, 5, 6)
    back = NIG.from_tensor(packed, dim=1, validate_values=False)
    for a, b in zip(back.as_tuple(), fields):
        assert torch.equal(a, b)
    crop = nig[:, 1:3, 2:]
    assert crop.shape == (2, 2, 4) and torch.equal(crop.beta, fields[3][:, 1:3, 2:])
    stacked = NIG.stack([nig, nig], dim=0)
    assert stacked.shape == (2, 2, 5, 6)
    catted = NIG.cat([nig, nig], dim=0)
    assert catted.shape == (4, 5, 6) and torch.equal(catted.delta[2:], fields[0])
    doubled = nig.map(lambda f: f * 2)
    assert torch.equal(doubled.gamma, fields[1] * 2)
    assert nig.to(torch.float64).dtype == torch.float64
    with pytest.raises(NIGValidationError, match="4 entries"):
        NIG.from_tensor(torch.zeros(1, 3, 2, 2))


def test_indexing_broadcasts_scalar_fields():
    nig = NIG(torch.randn(3, 4), torch.tensor(2.0), torch.tensor(3.0), torch.tensor(1.0))
    row = nig[1]
    assert row.gamma.shape == (4,) and torch.all(row.gamma == 2.0)
