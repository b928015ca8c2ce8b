"""NIG as a torch Distribution over the observation y, and its Student-t predictive, against scipy and
closed forms: log_prob, moments, sampling, validation switch, expand, immutability."""

import copy
import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch
from scipy import stats
from torch.distributions import Distribution, Independent, constraints

import evidential_fusion
from evidential_fusion import NIG, NIGValidationError, StudentTPredictive, nig_nll
from evidential_fusion.nig import nig_validation


def _nig(n: int = 6, dtype=torch.float64, seed: int = 0, **kwargs) -> NIG:
    g = torch.Generator().manual_seed(seed)
    return NIG(torch.randn(n, generator=g, dtype=dtype) * 20, torch.rand(n, generator=g, dtype=dtype) * 3 + 0.05,
               torch.rand(n, generator=g, dtype=dtype) * 6 + 1.5, torch.rand(n, generator=g, dtype=dtype) * 4 + 0.1,
               **kwargs)


def _scipy_t(nig: NIG):
    d, g, a, b = (f.double().numpy() for f in nig.as_tuple())
    return stats.t(df=2 * a, loc=d, scale=np.sqrt(b * (1 + g) / (g * a)))


def test_is_a_distribution_with_the_documented_constraints():
    nig = NIG(torch.zeros(2, 3), torch.tensor(1.0), torch.full((1, 3), 2.0), torch.ones(3))
    assert isinstance(nig, Distribution)
    assert nig.batch_shape == nig.shape == (2, 3) and nig.event_shape == ()
    assert nig.support is constraints.real and nig.has_rsample
    assert set(nig.arg_constraints) == {"delta", "gamma", "alpha", "beta"}
    assert nig.arg_constraints["alpha"].lower_bound == 1.0
    assert nig.arg_constraints["gamma"] is constraints.positive and nig.arg_constraints["beta"] is constraints.positive


def test_log_prob_is_the_student_t_marginal_and_nll_is_its_negative():
    nig = _nig(50)
    y = nig.delta + torch.linspace(-80, 80, 50, dtype=torch.float64)
    torch.testing.assert_close(nig.log_prob(y), torch.from_numpy(_scipy_t(nig).logpdf(y.numpy())), rtol=1e-10,
                               atol=1e-12)
    assert torch.equal(nig_nll(nig, y), -nig.log_prob(y))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_log_prob_and_nll_run_in_float32_for_low_precision(dtype):
    nig = _nig(40).to(dtype)
    y = (nig.delta.double() + 3).to(dtype)
    nll = nig_nll(nig, y)
    assert nll.dtype == torch.float32 and torch.equal(nll, -nig.log_prob(y))
    reference = -_scipy_t(nig).logpdf(y.double().numpy())  # the same (rounded) parameters, exactly
    assert np.abs(nll.double().numpy() - reference).max() < 1e-4 * max(1.0, np.abs(reference).max())


def test_moments_entropy_cdf_icdf_match_scipy():
    nig = _nig(8)
    ref = _scipy_t(nig)
    torch.testing.assert_close(nig.mean, nig.delta)
    torch.testing.assert_close(nig.mode, nig.delta)
    torch.testing.assert_close(nig.variance, torch.from_numpy(ref.var()), rtol=1e-12, atol=0)
    torch.testing.assert_close(nig.stddev, torch.from_numpy(ref.std()), rtol=1e-12, atol=0)
    torch.testing.assert_close(nig.entropy(), torch.from_numpy(ref.entropy()), rtol=1e-10, atol=1e-12)
    y = nig.delta + 1.7
    torch.testing.assert_close(nig.cdf(y), torch.from_numpy(ref.cdf(y.numpy())), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(nig.icdf(0.8), torch.from_numpy(ref.ppf(0.8)), rtol=1e-8, atol=1e-10)


def test_mean_and_variance_have_the_batch_shape():
    nig = NIG(torch.tensor(1.0), torch.full((2, 3), 2.0), torch.tensor(3.0), torch.tensor(4.0))
    assert nig.mean.shape == nig.variance.shape == (2, 3)


def test_samples_follow_the_student_t_predictive():
    torch.manual_seed(0)
    nig = NIG(torch.tensor([5.0, -2.0], dtype=torch.float64), torch.tensor([0.5, 4.0], dtype=torch.float64),
              torch.tensor([2.5, 6.0], dtype=torch.float64), torch.tensor([3.0, 0.5], dtype=torch.float64))
    y = nig.sample((20000,))
    assert y.shape == (20000, 2) and y.dtype == torch.float64 and not y.requires_grad
    ref = _scipy_t(nig)
    for i in range(2):
        assert stats.kstest(y[:, i].numpy(), stats.t(df=ref.kwds["df"][i], loc=ref.kwds["loc"][i],
                                                    scale=ref.kwds["scale"][i]).cdf).pvalue > 1e-3
    # a deliberately wrong reference (scale ×1.2) is rejected: the test can fail
    wrong = stats.t(df=ref.kwds["df"][0], loc=ref.kwds["loc"][0], scale=1.2 * ref.kwds["scale"][0])
    assert stats.kstest(y[:, 0].numpy(), wrong.cdf).pvalue < 1e-6


def test_prior_samples_and_density_match_normal_inverse_gamma():
    torch.manual_seed(1)
    nig = NIG(*(torch.tensor([v], dtype=torch.float64) for v in (1.0, 2.0, 4.0, 3.0)))
    mu, variance = nig.sample_prior((40000,))
    assert stats.kstest(variance[:, 0].numpy(), stats.invgamma(a=4.0, scale=3.0).cdf).pvalue > 1e-3
    assert abs(float(variance.mean()) - float(nig.aleatoric)) < 0.03  # E[σ²] = β/(α−1) = 1
    assert abs(float(mu.var()) - float(nig.epistemic)) < 0.02  # Var[μ] = β/(γ(α−1)) = 0.5
    m, v = torch.tensor([0.3, 1.0, 2.5], dtype=torch.float64), torch.tensor([0.2, 1.0, 3.0], dtype=torch.float64)
    reference = stats.norm(1.0, np.sqrt(v.numpy() / 2.0)).logpdf(m.numpy()) + stats.invgamma(4.0, scale=3.0).logpdf(
        v.numpy())
    torch.testing.assert_close(nig.prior_log_prob(m, v), torch.from_numpy(reference), rtol=1e-12, atol=1e-12)


def test_rsample_is_reparameterised():
    # E[y²] = δ² + β(1+γ)/(γ(α−1)), so d/dδ = 2δ and d/dβ = (1+γ)/(γ(α−1)); check the Monte-Carlo gradient.
    torch.manual_seed(2)
    params = [torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in (1.5, 2.0, 4.0, 3.0)]
    nig = NIG(*params)
    y = nig.rsample((200000,))
    grad_delta, _, _, grad_beta = torch.autograd.grad((y**2).mean(), params)
    assert abs(float(grad_delta) - 3.0) < 0.05
    assert abs(float(grad_beta) - 3.0 / (2.0 * 3.0)) < 0.03


def test_one_validation_switch_under_two_names():
    bad = (torch.zeros(2), torch.ones(2), torch.ones(2), torch.ones(2))  # α = 1
    for kwargs in ({}, {"validate_args": True}, {"validate_values": True}):
        with pytest.raises(NIGValidationError, match="alpha must be > 1"):
            NIG(*bad, **kwargs)
    for kwargs in ({"validate_args": False}, {"validate_values": False}):
        assert NIG(*bad, **kwargs)._validate_args is False
    with nig_validation(False):
        assert NIG(*bad)._validate_args is False
        assert NIG(torch.zeros(2), torch.ones(2), torch.full((2,), 2.0), torch.ones(2))._validate_args is False
    with pytest.raises(ValueError, match="disagree"):
        NIG(*bad, validate_values=False, validate_args=True)
    with pytest.raises(NIGValidationError, match="broadcast"):  # shapes are checked whatever the switch
        NIG(torch.zeros(3), torch.ones(2), torch.ones(2), torch.ones(2), validate_args=False)


def test_samples_are_checked_when_validation_is_on():
    fields = (torch.zeros(2), torch.ones(2), torch.full((2,), 2.0), torch.ones(2))
    y = torch.tensor([0.0, math.nan])
    checked = NIG(*fields)
    for method in (checked.log_prob, checked.cdf, lambda v: nig_nll(checked, v), checked.predictive().log_prob):
        with pytest.raises(ValueError, match="support"):
            method(y)
    with pytest.raises(ValueError, match="broadcastable"):
        checked.log_prob(torch.zeros(3))
    unchecked = NIG(*fields, validate_values=False)
    assert torch.isnan(unchecked.log_prob(y)[1]) and torch.isnan(nig_nll(unchecked, y)[1])
    assert unchecked.predictive()._validate_args is False and checked.predictive()._validate_args is True


def test_construction_without_value_checks_runs_no_tensor_operation():
    fields = [torch.rand(1, 64, 128) + 1.5 for _ in range(4)]
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        NIG(*fields, validate_values=False)
    assert [e.name for e in prof.events() if e.name.startswith("aten::")] == []
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        NIG(*fields)
    assert any(e.name.startswith("aten::") for e in prof.events())  # the value checks are seen


def test_expand_and_torch_wrappers():
    nig = NIG(torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([3.0]), torch.tensor([4.0]))
    wide = nig.expand((2, 3))
    assert isinstance(wide, NIG) and wide.shape == (2, 3) and wide._validate_args is nig._validate_args
    assert torch.equal(wide.log_prob(torch.zeros(2, 3)), nig.log_prob(torch.zeros(1)).expand(2, 3))
    joint = Independent(wide, 2)
    assert joint.batch_shape == () and joint.event_shape == (2, 3)
    torch.testing.assert_close(joint.log_prob(torch.zeros(2, 3)), 6 * nig.log_prob(torch.zeros(1))[0])


def test_immutable_dataclass_semantics():
    nig = _nig(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        nig.delta = torch.zeros(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        del nig.beta
    assert dataclasses.is_dataclass(nig)
    assert [f.name for f in dataclasses.fields(nig)] == ["delta", "gamma", "alpha", "beta", "validate_values"]
    moved = dataclasses.replace(nig, delta=nig.delta + 1)
    assert torch.equal(moved.delta, nig.delta + 1) and moved.gamma is nig.gamma
    assert torch.equal(nig.replace(beta=nig.beta * 2).beta, nig.beta * 2)
    with pytest.raises(NIGValidationError, match="gamma must be > 0"):
        nig.replace(gamma=-nig.gamma)
    with pytest.raises(TypeError, match="only the fields"):
        nig.replace(sigma=nig.gamma)
    assert nig == nig and nig != _nig(3) and len({nig, nig}) == 1  # identity semantics, hashable
    for clone in (pickle.loads(pickle.dumps(nig)), copy.deepcopy(nig)):
        assert isinstance(clone, NIG) and all(torch.equal(a, b) for a, b in zip(clone, nig))
        assert clone.shape == nig.shape and clone._validate_args is nig._validate_args
    assert "delta: torch.Size([3])" in repr(NIG(*(torch.ones(3) * 2 for _ in range(4))))


def test_predictive_is_a_torch_student_t_with_cdf_and_icdf():
    nig = _nig(5)
    pred = nig.predictive()
    assert isinstance(pred, StudentTPredictive) and isinstance(pred, torch.distributions.StudentT)
    assert not hasattr(evidential_fusion, "StudentT")  # no export that shadows torch's StudentT(df, loc, scale)
    torch.testing.assert_close(pred.dof, 2 * nig.alpha)
    assert pred.df is pred.dof
    x = pred.loc + pred.scale * torch.linspace(-4, 4, 5, dtype=torch.float64)
    torch.testing.assert_close(pred.icdf(pred.cdf(x)), x, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(pred.entropy(), torch.from_numpy(_scipy_t(nig).entropy()), rtol=1e-10, atol=1e-12)
    wide = pred.expand((3, 5))
    assert isinstance(wide, StudentTPredictive) and wide.batch_shape == (3, 5)
    torch.testing.assert_close(wide.cdf(x), pred.cdf(x).expand(3, 5))
    torch.manual_seed(3)
    draws = pred.rsample((4000,))
    assert draws.shape == (4000, 5) and torch.isfinite(draws).all()
    assert stats.kstest(draws[:, 0].numpy(), _scipy_t(nig[:1]).cdf).pvalue > 1e-3


def test_student_t_moments_in_every_regime_and_parameter_checks():
    t = StudentTPredictive(torch.zeros(4), torch.full((4,), 2.0), torch.tensor([0.5, 1.5, 2.0, 6.0]))
    var, mean = t.variance, t.mean
    assert torch.isnan(var[0]) and torch.isinf(var[1]) and torch.isinf(var[2])
    assert var[3].item() == pytest.approx(4 * 6 / 4)
    assert torch.isnan(mean[0]) and torch.equal(mean[1:], torch.zeros(3))
    with pytest.raises(ValueError, match="scale"):
        StudentTPredictive(torch.zeros(1), -torch.ones(1), torch.ones(1))
    assert StudentTPredictive(torch.zeros(1), -torch.ones(1), torch.ones(1), validate_args=False).scale.item() == -1


def _closed_form_t(dof: float):
    """(cdf, quantile) of the standard Student-t in closed form, ν=1 (Cauchy) or ν=2, written without
    cancellation in the lower tail (F(z) for z < 0, and t(p) = −t(1 − p))."""
    if dof == 1.0:  # F = ½ + atan(z)/π = atan(−1/z)/π for z < 0;  t(p) = tan(π(p − ½)) = −cot(πp)
        def cdf(z):
            return np.where(z < 0, np.arctan(-1 / np.minimum(z, -1e-300)) / np.pi, 0.5 + np.arctan(z) / np.pi)

        def lower_quantile(p):
            return -1 / np.tan(np.pi * p)
    else:  # F = ½ + z/(2s) = 1/(s(s + |z|)) for z < 0, s = √(2 + z²);  t(p) = (2p − 1)/√(2p(1 − p))
        def cdf(z):
            s = np.sqrt(2 + z * z)
            return np.where(z < 0, 1 / (s * (s + np.abs(z))), 0.5 + z / (2 * s))

        def lower_quantile(p):
            return (2 * p - 1) / np.sqrt(2 * p * (1 - p))

    def quantile(p):
        return np.where(p <= 0.5, lower_quantile(np.minimum(p, 0.5)), -lower_quantile(1 - np.maximum(p, 0.5)))

    return cdf, quantile


@pytest.mark.parametrize("dof", [1.0, 2.0])
def test_student_t_cdf_and_icdf_match_closed_forms(dof):
    cdf, quantile = _closed_form_t(dof)
    loc, scale = 3.0, 1.5
    t = StudentTPredictive(torch.tensor(loc, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64),
                           torch.tensor(dof, dtype=torch.float64))
    p = np.array([1e-9, 1e-4, 0.01, 0.2, 0.5, 0.7, 0.975, 0.9999])
    expected = loc + scale * quantile(p)
    np.testing.assert_allclose(t.icdf(torch.from_numpy(p)).numpy(), expected, rtol=1e-12, atol=1e-12)
    z = np.array([-1e6, -30.0, -2.5, -0.3, 0.0, 0.4, 3.0, 250.0])
    np.testing.assert_allclose(t.cdf(torch.from_numpy(loc + scale * z)).numpy(), cdf(z), rtol=1e-12, atol=1e-15)


def test_icdf_refuses_probabilities_outside_the_unit_interval():
    nig = _nig(3)
    for bad in (1.5, -0.25, math.nan, torch.tensor([0.2, 1.0 + 1e-12, 0.7], dtype=torch.float64)):
        with pytest.raises(ValueError, match=r"probability must be in \[0, 1\]"):
            nig.icdf(bad)
    with pytest.raises(ValueError, match=r"probability must be in \[0, 1\], got 1.5"):
        nig.predictive().icdf(torch.tensor([0.5, 1.5, 0.2]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_icdf_of_zero_and_one_is_minus_and_plus_infinity(dtype):
    nig = _nig(4, dtype=dtype)
    assert torch.equal(nig.icdf(0.0), torch.full((4,), -math.inf, dtype=dtype))
    assert torch.equal(nig.icdf(1.0), torch.full((4,), math.inf, dtype=dtype))
    ends = nig.icdf(torch.tensor([0.0, 0.5, 1.0, 0.0], dtype=torch.float64))
    assert ends.dtype == dtype and ends[0] == -math.inf and ends[2] == math.inf and ends[3] == -math.inf
    assert ends[1] == nig.delta[1]  # the median is δ


def test_cdf_and_icdf_limits_symmetry_and_dtypes():
    t = StudentTPredictive(torch.zeros(3), torch.ones(3), torch.tensor([0.5, 3.0, math.inf]))
    assert torch.equal(t.cdf(torch.tensor(-math.inf)), torch.zeros(3))
    assert torch.equal(t.cdf(torch.tensor(math.inf)), torch.ones(3))
    p = torch.tensor([0.125, 0.25, 0.375], dtype=torch.float64)[:, None]
    assert torch.equal(t.icdf(p), -t.icdf(1 - p))  # exact: both come from the lower tail
    assert t.icdf(0.3).dtype == torch.float32 and t.cdf(torch.tensor(0.3)).dtype == torch.float32
    scalar = StudentTPredictive(torch.tensor(0.0), torch.tensor(1.0), torch.tensor(3.0))
    assert scalar.cdf(torch.tensor(0.5)).shape == scalar.icdf(0.5).shape == ()
    # ν = ∞ is the normal; the standard library's NormalDist is an independent reference
    from statistics import NormalDist

    assert t.icdf(0.975)[2].item() == pytest.approx(NormalDist().inv_cdf(0.975), rel=1e-6)
    assert t.cdf(torch.tensor(1.25))[2].item() == pytest.approx(NormalDist().cdf(1.25), rel=1e-6)
