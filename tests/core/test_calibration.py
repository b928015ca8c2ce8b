"""Post-hoc calibration: the PIT map, its fit, the recalibrated predictive, its place in a composition."""

import numpy as np
import pytest
import torch
from scipy import stats
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion, NIGHead, StudentTPredictive
from evidential_fusion.calibration import (
    FAMILIES,
    OutputCalibration,
    QuantileRecalibration,
    RecalibratedStudentT,
    calibration_from_state_dict,
    default_knots,
    fit_quantile_recalibration,
    interval_maps,
    set_calibration_enabled,
    uncalibrated,
)
from evidential_fusion.compose import FusionOutput


def some_map() -> QuantileRecalibration:
    return QuantileRecalibration(torch.tensor([0.0, 0.1, 0.5, 0.7, 1.0]), torch.tensor([0.0, 0.3, 0.45, 0.6, 1.0]))


def test_knots_are_dense_at_the_tails():
    knots = default_knots()
    assert knots[0] == 0 and knots[-1] == 1 and bool((knots[1:] > knots[:-1]).all())
    assert knots[1] < 1e-4 and 1 - knots[-2] < 1e-4
    with pytest.raises(ValueError):
        default_knots(2)


def test_map_is_the_linear_interpolation_and_its_inverse():
    r = some_map()
    u = torch.rand(1000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    expected = np.interp(u.numpy(), r.knots.numpy(), r.values.numpy())
    np.testing.assert_allclose(r(u).numpy(), expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(r.inverse(r(u)), u)
    # the log-slope is the derivative of R (central finite differences inside the segments)
    inside = u[(u - 0.1).abs().gt(1e-3) & (u - 0.5).abs().gt(1e-3) & (u - 0.7).abs().gt(1e-3)].clamp(1e-3, 1 - 1e-3)
    h = 1e-7
    numeric = (r(inside + h) - r(inside - h)) / (2 * h)
    torch.testing.assert_close(r.log_slope(inside).exp(), numeric, rtol=1e-6, atol=0)


def test_map_stays_float64_when_the_model_is_cast():
    model = toy_model()
    model.calibration = OutputCalibration(fused=fit_quantile_recalibration(torch.rand(2000, dtype=torch.float64)))
    knots = model.calibration.fused.knots.clone()
    model.half()
    assert model.calibration.fused.knots.dtype == torch.float64 and torch.equal(model.calibration.fused.knots, knots)
    assert next(model.a.parameters()).dtype == torch.float16  # the rest was cast


def test_map_rejects_non_monotone_or_open_knots():
    with pytest.raises(ValueError, match="increase strictly"):
        QuantileRecalibration(torch.tensor([0.0, 0.5, 0.5, 1.0]), torch.tensor([0.0, 0.2, 0.4, 1.0]))
    with pytest.raises(ValueError, match="increase strictly"):
        QuantileRecalibration(torch.tensor([0.0, 0.5, 0.9]), torch.tensor([0.0, 0.2, 1.0]))
    with pytest.raises(ValueError, match="1-D"):
        QuantileRecalibration(torch.zeros(2, 2), torch.zeros(2, 2))


def test_fit_makes_fresh_pits_uniform():
    # the predictive says N-like with scale 1, the data have scale 2.5 and a bias: PITs far from uniform
    def pits(seed: int) -> torch.Tensor:
        y = 0.4 + 2.5 * torch.randn(40000, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        return torch.from_numpy(stats.t.cdf(y.numpy(), df=30))

    before = pits(1)
    r = fit_quantile_recalibration(pits(0))
    after = r(before)
    grid = np.linspace(0, 1, 201)
    ks_before = np.abs(np.searchsorted(np.sort(before.numpy()), grid, side="right") / before.numel() - grid).max()
    ks_after = np.abs(np.searchsorted(np.sort(after.numpy()), grid, side="right") / after.numel() - grid).max()
    assert ks_before > 0.2 and ks_after < 0.015
    with pytest.raises(ValueError, match="PIT"):
        fit_quantile_recalibration(torch.tensor([0.5, 1.5]))
    with pytest.raises(ValueError, match="blend"):
        fit_quantile_recalibration(before, blend=0.0)


def test_recalibrated_student_t_is_a_distribution():
    base = StudentTPredictive(torch.full((7,), 2.0, dtype=torch.float64), torch.full((7,), 1.5, dtype=torch.float64),
                    torch.linspace(3, 12, 7, dtype=torch.float64))
    dist = RecalibratedStudentT(base, some_map())
    y = torch.linspace(-3, 7, 7, dtype=torch.float64) + 0.13  # no PIT on a knot (kinks)
    expected_cdf = np.interp(stats.t.cdf(y.numpy(), df=base.dof.numpy(), loc=2.0, scale=1.5), some_map().knots.numpy(),
                             some_map().values.numpy())
    np.testing.assert_allclose(dist.cdf(y).numpy(), expected_cdf, rtol=1e-12)
    h = 1e-5  # the density is the derivative of the CDF
    numeric = (dist.cdf(y + h) - dist.cdf(y - h)) / (2 * h)
    torch.testing.assert_close(dist.log_prob(y).exp(), numeric, rtol=1e-5, atol=0)
    low, high = dist.interval(0.8)
    torch.testing.assert_close(dist.cdf(low), torch.full((7,), 0.1, dtype=torch.float64), rtol=0, atol=1e-9)
    torch.testing.assert_close(dist.cdf(high), torch.full((7,), 0.9, dtype=torch.float64), rtol=0, atol=1e-9)


class Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.head = NIGHead(6, num_layers=0)

    def forward(self, left, right, **kwargs):
        return BranchOutput(self.head(torch.cat([left, right], 1)), {"mean": left.mean()})


def toy_model() -> EvidentialFusion:
    torch.manual_seed(0)
    return EvidentialFusion({"a": Toy(), "b": Toy()})


def test_composition_attaches_calibration_without_touching_any_nig():
    model = toy_model().eval()
    left, right = torch.randn(2, 3, 8, 12), torch.randn(2, 3, 8, 12)
    raw = model(left, right)
    assert raw.calibration is None
    model.calibration = OutputCalibration({"a": some_map()}, fused=some_map())
    out = model(left, right)
    assert out.calibration is model.calibration
    for x, y in zip(out.fused.as_tuple() + out["a"].nig.as_tuple(), raw.fused.as_tuple() + raw["a"].nig.as_tuple()):
        assert torch.equal(x, y)
    y = torch.randn(2, 8, 12) + out.disparity
    assert torch.equal(out.predictive("fused").cdf(y), some_map()(raw.fused.predictive().cdf(y)))
    assert isinstance(out.predictive("b"), StudentTPredictive)  # no map: the raw Student-t
    assert set_calibration_enabled(model, False) and model(left, right).calibration is None
    set_calibration_enabled(model, True)
    with uncalibrated(model):
        assert model(left, right).calibration is None
    assert model.calibration.enabled


def test_interval_maps_match_the_exact_quantiles():
    g = torch.Generator().manual_seed(3)
    nig = NIG(torch.randn(1, 2, 3, generator=g) * 4, torch.rand(1, 2, 3, generator=g) + 0.2,
              torch.rand(1, 2, 3, generator=g) * 5 + 1.1, torch.rand(1, 2, 3, generator=g) + 0.1)
    model = toy_model()
    model.calibration = OutputCalibration({}, fused=some_map())
    out = model.calibration(FusionOutput(nig, {}))
    low, high = interval_maps(out, "fused", 0.9)
    exact = RecalibratedStudentT(nig.map(lambda f: f.double()).predictive(), some_map()).interval(0.9)
    torch.testing.assert_close(low, exact[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(high, exact[1], rtol=1e-5, atol=1e-6)


def test_calibration_lives_in_the_state_dict_and_round_trips():
    model = toy_model()
    plain_keys = set(model.state_dict())
    model.calibration = OutputCalibration({"b": some_map()}, fused=fit_quantile_recalibration(torch.rand(500)))
    state = model.state_dict()
    expected = {f"calibration.{o}.{b}" for o in ("branches.b", "fused") for b in ("knots", "values", "family")}
    assert set(state) - plain_keys == expected
    assert state["calibration.fused.family"].dtype == torch.int64 and int(state["calibration.fused.family"]) == 0
    fresh = toy_model()
    fresh.calibration = calibration_from_state_dict(state)
    fresh.load_state_dict(state)
    assert fresh.calibration.outputs == ("b", "fused")
    assert torch.equal(fresh.calibration.fused.values, model.calibration.fused.values)
    assert calibration_from_state_dict(toy_model().state_dict()) is None
    with pytest.raises(ValueError, match="unexpected"):
        calibration_from_state_dict({"calibration.other.x": torch.zeros(())})
    with pytest.raises(ValueError, match="lacks"):
        calibration_from_state_dict({"calibration.fused.knots": torch.tensor([0.0, 1.0])})
    only_b = model.calibration.subset(["b"])
    assert only_b.outputs == ("b",) and torch.equal(only_b.branches["b"].knots, some_map().knots)
    with pytest.raises(KeyError):
        model.calibration.subset(["a"])
    with pytest.raises(ValueError, match="identifier"):
        EvidentialFusion({"calibration": Toy()})


def symmetric_reference(u: np.ndarray, bias: float, scale: float) -> np.ndarray:
    """The symmetric map in closed form when the predictive is N(0, 1) and the data are N(bias, scale²):
    R(u) = P(τ <= 2u)/2 for u <= 1/2 (and 1 − R(1 − u) above), τ = 2·min(U, 1 − U) the two-sided tail
    probability, P(τ <= t) = P(|Y| >= c) with c = Φ⁻¹(1 − t/2)."""
    low = np.minimum(u, 1 - u)
    c = stats.norm.ppf(1 - low)
    tail = stats.norm.cdf((-c - bias) / scale) + stats.norm.sf((c - bias) / scale)
    return np.where(u <= 0.5, tail / 2, 1 - tail / 2)


@pytest.mark.parametrize("bias", [0.0, 0.8])
def test_symmetric_fit_matches_the_closed_form_and_cannot_shift(bias):
    g = torch.Generator().manual_seed(5)
    y = bias + 2.0 * torch.randn(200000, generator=g, dtype=torch.float64)
    pit = torch.from_numpy(stats.norm.cdf(y.numpy()))
    r = fit_quantile_recalibration(pit, family="symmetric")
    assert r.family_name == "symmetric"
    grid = np.concatenate([np.linspace(0.001, 0.999, 999), [1e-4, 1 - 1e-4]])
    np.testing.assert_allclose(r(torch.from_numpy(grid)).numpy(), symmetric_reference(grid, bias, 2.0), rtol=0,
                               atol=0.005)
    # point symmetry at every knot, and the median stays where it was (no shift learnt)
    torch.testing.assert_close(r.values, 1 - r.values.flip(0), rtol=0, atol=1e-12)
    assert float(r(torch.tensor(0.5, dtype=torch.float64))) == 0.5
    # the quantile family does learn the bias: its median moves
    quantile = fit_quantile_recalibration(pit)
    shift = float(quantile(torch.tensor(0.5, dtype=torch.float64))) - 0.5
    assert (abs(shift) < 0.01) if bias == 0 else (shift < -0.1)
    # on fresh data from the same distribution every central interval holds its level, bias or not
    fresh = torch.from_numpy(stats.norm.cdf((bias + 2.0 * torch.randn(50000, generator=g,
                                                                     dtype=torch.float64)).numpy()))
    inside = (2 * r(fresh) - 1).abs()
    raw_inside = (2 * fresh - 1).abs()
    for level in (0.1, 0.5, 0.9, 0.95):
        assert abs(float((raw_inside <= level).double().mean()) - level) > 0.03  # raw: too narrow
        assert abs(float((inside <= level).double().mean()) - level) < 0.01


def test_symmetric_predictive_is_a_symmetric_distribution_about_delta():
    pit = torch.rand(30000, generator=torch.Generator().manual_seed(2), dtype=torch.float64) ** 1.5
    r = fit_quantile_recalibration(pit, family="symmetric")
    base = StudentTPredictive(torch.full((5,), 3.0, dtype=torch.float64), torch.full((5,), 0.7, dtype=torch.float64),
                    torch.full((5,), 6.0, dtype=torch.float64))
    dist = RecalibratedStudentT(base, r)
    offsets = torch.tensor([0.05, 0.3, 1.0, 2.5, 6.0], dtype=torch.float64)
    torch.testing.assert_close(dist.cdf(3.0 + offsets), 1 - dist.cdf(3.0 - offsets), rtol=0, atol=1e-12)
    torch.testing.assert_close(dist.log_prob(3.0 + offsets), dist.log_prob(3.0 - offsets), rtol=0, atol=1e-9)
    low, high = dist.interval(0.9)
    torch.testing.assert_close(high - 3.0, 3.0 - low, rtol=0, atol=1e-9)


def test_family_field_is_checked_and_stored_and_old_states_still_load():
    with pytest.raises(ValueError, match="family"):
        QuantileRecalibration(some_map().knots, some_map().values, "beta")
    with pytest.raises(ValueError, match="symmetric"):
        QuantileRecalibration(some_map().knots, some_map().values, "symmetric")  # not mirrored
    with pytest.raises(ValueError, match="family"):
        fit_quantile_recalibration(torch.rand(10), family="conformal")
    model = toy_model()
    model.calibration = OutputCalibration({"a": fit_quantile_recalibration(torch.rand(800), family="symmetric")},
                                          fused=fit_quantile_recalibration(torch.rand(800)))
    state = model.state_dict()
    assert int(state["calibration.branches.a.family"]) == FAMILIES.index("symmetric")
    fresh = toy_model()
    fresh.calibration = calibration_from_state_dict(state)
    fresh.load_state_dict(state)
    assert fresh.calibration.map_for("a").family_name == "symmetric"
    assert fresh.calibration.fused.family_name == "quantile"
    assert model.calibration.subset(["a"]).branches["a"].family_name == "symmetric"
    # a state written before the family field existed (knots and values only) loads strictly, as the
    # quantile family, and gives back the very state it was read from
    old = {k: v for k, v in state.items() if not k.endswith(".family") and k.startswith("calibration.")}
    old_model = toy_model()
    old_model.calibration = calibration_from_state_dict(old)
    old_model.load_state_dict({**{k: v for k, v in state.items() if not k.startswith("calibration.")}, **old})
    assert {m.family_name for m in (old_model.calibration.map_for("a"), old_model.calibration.fused)} == {"quantile"}
    assert set(old_model.calibration.state_dict()) == {k[len("calibration."):] for k in old}
    assert set(old_model.calibration.subset(["fused"]).state_dict()) == {"fused.knots", "fused.values"}
    with pytest.raises(ValueError, match="family code"):
        calibration_from_state_dict({**old, "calibration.fused.family": torch.tensor(7)})


def test_symmetric_fit_survives_pits_at_the_ends_of_float64():
    # PITs of 0, 1 and closer to them than 1 − u can resolve (an overconfident output's far tails)
    g = torch.Generator().manual_seed(8)
    pit = torch.cat([torch.rand(3000, generator=g, dtype=torch.float64),
                     torch.tensor([0.0, 1.0, 1e-300, 1e-18, 3e-17, 1 - 1e-16, 1 - 2e-16] * 60, dtype=torch.float64)])
    r = fit_quantile_recalibration(pit, family="symmetric")
    assert bool((r.knots[1:] > r.knots[:-1]).all()) and bool((r.values[1:] > r.values[:-1]).all())
    u = torch.tensor([0.0, 1e-18, 0.25, 0.5, 1.0], dtype=torch.float64)
    assert bool(torch.isfinite(r.log_slope(u)).all()) and float(r(u[3])) == 0.5
