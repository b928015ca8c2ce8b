"""MoNIG ⊕: algebraic properties, the paper's pairwise formula, masks, weights and underflow safety."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from evidential_fusion import NIG, MoNIG, NIGValidationError, moe_nig


def paper_pair(a: NIG, b: NIG) -> NIG:
    """ELFNet eq. 9 written out directly."""
    gamma = a.gamma + b.gamma
    delta = (a.gamma * a.delta + b.gamma * b.delta) / gamma
    alpha = a.alpha + b.alpha + 0.5
    beta = a.beta + b.beta + 0.5 * a.gamma * (a.delta - delta) ** 2 + 0.5 * b.gamma * (b.delta - delta) ** 2
    return NIG(delta, gamma, alpha, beta)


positive = st.floats(min_value=1e-3, max_value=1e3, allow_nan=False, allow_infinity=False)
nig_values = st.tuples(st.floats(-200, 200), positive, st.floats(1.001, 1e3), positive)


def _nig(v) -> NIG:
    return NIG(*(torch.tensor([x], dtype=torch.float64) for x in v))


def _close(a: NIG, b: NIG, rtol=1e-9):
    for x, y in zip(a.as_tuple(), b.as_tuple()):
        torch.testing.assert_close(x, y, rtol=rtol, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(nig_values, nig_values)
def test_commutative(a, b):
    _close(moe_nig([_nig(a), _nig(b)]), moe_nig([_nig(b), _nig(a)]))


@settings(max_examples=60, deadline=None)
@given(nig_values, nig_values, nig_values)
def test_associative_and_nary_equals_pairwise_fold(a, b, c):
    x, y, z = _nig(a), _nig(b), _nig(c)
    left = moe_nig([moe_nig([x, y]), z])
    right = moe_nig([x, moe_nig([y, z])])
    _close(left, right, rtol=1e-8)
    _close(moe_nig([x, y, z]), paper_pair(paper_pair(x, y), z), rtol=1e-6)


def test_nary_closed_form_on_a_batch():
    torch.manual_seed(0)
    nigs = [NIG(torch.randn(4, 5) * 30, torch.rand(4, 5) + 0.1, torch.rand(4, 5) * 5 + 1.1, torch.rand(4, 5) * 3 + 0.1)
            for _ in range(5)]
    nigs64 = [n.to(torch.float64) for n in nigs]
    folded = nigs64[0]
    for n in nigs64[1:]:
        folded = paper_pair(folded, n)
    fused = moe_nig(nigs)
    for x, y in zip(fused.as_tuple(), folded.as_tuple()):
        torch.testing.assert_close(x.double(), y, rtol=1e-5, atol=1e-5)
    assert torch.allclose(fused.alpha.double(), sum(n.alpha for n in nigs64) + 2.0)


def test_single_source_is_identity():
    n = NIG(torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([3.0]), torch.tensor([4.0]))
    _close(moe_nig([n]), n)


def test_masks_leave_sources_out_where_invalid():
    a = NIG(torch.tensor([10.0, 10.0]), torch.tensor([1.0, 1.0]), torch.tensor([2.0, 2.0]), torch.tensor([1.0, 1.0]))
    b = NIG(torch.tensor([20.0, 20.0]), torch.tensor([3.0, 3.0]), torch.tensor([4.0, 4.0]), torch.tensor([2.0, 2.0]))
    fused = moe_nig([a, b], masks=[torch.tensor([True, True]), torch.tensor([True, False])])
    both = paper_pair(a, b)
    torch.testing.assert_close(fused[0:1].as_tuple(), both[0:1].as_tuple())
    torch.testing.assert_close(fused[1:2].as_tuple(), a[1:2].as_tuple())  # only a present: a itself
    nobody = moe_nig([a, b], masks=[torch.tensor([False, True]), torch.tensor([False, True])])
    assert nobody.delta[0].item() == 15.0 and nobody.gamma[0].item() == 0.0 and nobody.alpha[0].item() == 1.0


def test_weights_scale_evidence():
    a = NIG(torch.tensor([10.0]), torch.tensor([1.0]), torch.tensor([3.0]), torch.tensor([1.0]))
    b = NIG(torch.tensor([20.0]), torch.tensor([1.0]), torch.tensor([3.0]), torch.tensor([1.0]))
    unit = moe_nig([a, b], weights=[1.0, 1.0])
    _close(unit, moe_nig([a, b]), rtol=1e-6)
    tilted = MoNIG(weights=[3.0, 1.0])([a, b])
    assert tilted.delta.item() == 12.5  # (3·1·10 + 1·20)/4


def test_underflowed_gamma_gives_finite_values_and_gradients():
    deltas = torch.tensor([[5.0, 9.0]], requires_grad=True)
    zero = torch.zeros(1, 2, requires_grad=True)
    # γ = 0 is outside the NIG domain: what a head's softplus gives on underflow, built unchecked here.
    a = NIG(deltas[:, 0], zero[:, 0], torch.tensor([2.0]), torch.tensor([1.0]), validate_values=False)
    b = NIG(deltas[:, 1], zero[:, 1], torch.tensor([2.0]), torch.tensor([1.0]), validate_values=False)
    for fused, expected in ((moe_nig([a, b]), 7.0), (moe_nig([a, b, a]), 19 / 3)):
        assert abs(fused.delta.item() - expected) < 1e-6  # the documented fallback: mean of the δ
        total = sum(f.sum() for f in fused.as_tuple()) + fused.aleatoric.sum()
        grads = torch.autograd.grad(total, [deltas, zero], allow_unused=True)
        assert all(torch.isfinite(g).all() for g in grads if g is not None)


def test_gradcheck_float64():
    torch.manual_seed(1)
    params = [torch.rand(3, dtype=torch.float64, requires_grad=True) + 0.5 for _ in range(8)]

    def fn(*p):
        a = NIG(p[0] * 10, p[1], p[2] + 1, p[3])
        b = NIG(p[4] * 10, p[5], p[6] + 1, p[7])
        c = NIG(p[0] * 3, p[5], p[2] + 2, p[7])
        return moe_nig([a, b, c]).as_tuple()

    assert torch.autograd.gradcheck(fn, params)


@pytest.mark.parametrize("weight", [-1.0, float("nan"), float("inf")])
def test_weights_must_be_finite_and_non_negative(weight):
    a = NIG(torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="weight of source 0 must be finite and >= 0"):
        MoNIG(weights=[weight, 1.0])
    with pytest.raises(ValueError, match="weight of source 1 must be finite and >= 0"):
        moe_nig([a, a], weights=[1.0, torch.tensor([weight])])


def test_masks_must_be_boolean():
    a = NIG(torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="mask of source 1 must be a boolean tensor"):
        moe_nig([a, a], masks=[None, torch.tensor([0.5])])


def test_half_precision_sources_fuse_in_float32():
    # γ·δ = 300·192 = 57600 and the sum of two such products overflow float16 (max 65504).
    fields = [(192.0, 300.0, 3.0, 2.0), (180.0, 250.0, 2.5, 1.5)]
    for dtype in (torch.float16, torch.bfloat16):
        low = [NIG(*(torch.tensor([v], dtype=dtype) for v in f)) for f in fields]
        reference = moe_nig([nig.float() for nig in low])  # the same (rounded) inputs in float32
        fused = moe_nig(low)
        assert fused.dtype == torch.float32
        for got, want in zip(fused.as_tuple(), reference.as_tuple()):
            assert torch.isfinite(got).all()
            torch.testing.assert_close(got, want, rtol=0, atol=0)
        # and equal to the exact float32 fusion within the inputs' rounding
        exact = moe_nig([NIG(*(torch.tensor([v]) for v in f)) for f in fields])
        eps = torch.finfo(dtype).eps
        for got, want in zip(fused.as_tuple(), exact.as_tuple()):
            torch.testing.assert_close(got, want, rtol=4 * eps, atol=0)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("beta", -1.0, "beta must be > 0"), ("alpha", 1.0, "alpha must be > 1"), ("gamma", 0.0, "gamma must be > 0"),
    ("delta", float("nan"), "delta has 1 non-finite"),
])
def test_nig_checks_values_at_construction(field, value, message):
    fields = {"delta": 3.0, "gamma": 2.0, "alpha": 3.0, "beta": 1.0, field: value}
    with pytest.raises(NIGValidationError, match=message):
        NIG(**{k: torch.tensor([v]) for k, v in fields.items()})
    unchecked = NIG(**{k: torch.tensor([v]) for k, v in fields.items()}, validate_values=False)
    with pytest.raises(NIGValidationError, match=message):
        unchecked.validate()


def test_nig_shapes_are_checked_always():
    with pytest.raises(NIGValidationError, match="do not broadcast"):
        NIG(torch.zeros(2, 3), torch.ones(2, 4), torch.full((2, 3), 2.0), torch.ones(2, 3), validate_values=False)
    with pytest.raises(NIGValidationError, match="floating tensor"):
        NIG(torch.zeros(2, dtype=torch.long), torch.ones(2), torch.full((2,), 2.0), torch.ones(2))
