"""The tabulated Student-t quantile against scipy's stdtrit: its stated error bound, its edges and fallbacks."""

import numpy as np
import pytest
import torch
from scipy.special import ndtri, stdtrit

from evidential_fusion.metrics.t_quantile_table import (
    GRID_SIZE,
    MAX_INVERSE_DOF,
    MIN_TAIL,
    RELATIVE_ERROR_BOUND,
    tabulated_t_quantiles,
)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def scipy_quantile(p, dof):
    return stdtrit(np.asarray(dof, dtype=np.float64), p)


@pytest.mark.parametrize("device", DEVICES)
def test_within_the_stated_bound_at_random_dof_and_probabilities(device):
    rng = np.random.default_rng(0)
    # ν from ½ to 10⁸, log-uniform, plus every knot's neighbourhood at both ends of the table
    dof = np.concatenate([np.exp(rng.uniform(np.log(0.5), np.log(1e8), 50_000)), [0.5, 0.5000001, 1e12]])
    tails = sorted({float(t) for t in np.exp(rng.uniform(np.log(MIN_TAIL), np.log(0.5), 12))} | {1e-9, 0.025, 0.4999})
    probabilities = tails + [1 - t for t in tails]
    quantiles = tabulated_t_quantiles(probabilities, torch.tensor(dof, device=device))
    for p, q in zip(probabilities, quantiles):
        assert q.dtype == torch.float64 and q.device.type == device and q.shape == dof.shape
        exact = scipy_quantile(p, dof)
        np.testing.assert_allclose(q.cpu().numpy(), exact, rtol=RELATIVE_ERROR_BOUND, atol=0, err_msg=f"p={p}")


def test_a_coarser_table_would_break_the_bound():
    # the control: the same interpolation on every 8th knot misses the bound, so the test above can fail
    knots = np.linspace(0.0, MAX_INVERSE_DOF, GRID_SIZE)[::8]
    tail = 0.0005
    row = np.log(-np.concatenate([[ndtri(tail)], stdtrit(1 / knots[1:], tail)]))
    s = np.random.default_rng(1).uniform(0, MAX_INVERSE_DOF, 20_000)
    approx = -np.exp(np.interp(s, knots, row))
    assert np.abs(approx / stdtrit(1 / s, tail) - 1).max() > RELATIVE_ERROR_BOUND


def test_symmetry_edges_and_infinite_dof():
    dof = torch.tensor([1.0, 3.0, float("inf")], dtype=torch.float64)
    low, high, zero, minus_inf, plus_inf = tabulated_t_quantiles([0.25, 0.75, 0.5, 0.0, 1.0], dof)
    assert torch.equal(low, -high)
    assert torch.equal(zero, torch.zeros(3, dtype=torch.float64))
    assert torch.equal(minus_inf, torch.full((3,), -torch.inf, dtype=torch.float64))
    assert torch.equal(plus_inf, torch.full((3,), torch.inf, dtype=torch.float64))
    assert float(high[2]) == pytest.approx(-ndtri(0.25), rel=1e-12)  # ν = ∞ is the table's first knot
    assert float(high[0]) == pytest.approx(1.0, rel=RELATIVE_ERROR_BOUND)  # tan(π/4)  # Cauchy


def test_outside_the_table_is_stdtrit_itself():
    dof = torch.tensor([0.05, 0.3, 0.4999, float("nan"), 4.0], dtype=torch.float64)
    tiny = MIN_TAIL / 10
    for p in (0.2, tiny):
        (q,) = tabulated_t_quantiles([p], dof)
        exact = scipy_quantile(p, dof.numpy())
        outside = slice(0, 4) if p == 0.2 else slice(0, 5)  # a tail below MIN_TAIL is never tabulated
        np.testing.assert_array_equal(q.numpy()[outside], exact[outside])
    assert torch.isnan(tabulated_t_quantiles([0.2], dof)[0][3])


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan")])
def test_a_probability_outside_zero_one_is_refused(bad):
    with pytest.raises(ValueError, match="probability must be in"):
        tabulated_t_quantiles([bad], torch.ones(3))


def test_keeps_the_shape_of_dof():
    dof = torch.rand(2, 3, 4, dtype=torch.float64) * 10 + 1
    (q,) = tabulated_t_quantiles([0.3], dof)
    assert q.shape == (2, 3, 4)
    np.testing.assert_allclose(q.numpy(), scipy_quantile(0.3, dof.numpy()), rtol=RELATIVE_ERROR_BOUND)
