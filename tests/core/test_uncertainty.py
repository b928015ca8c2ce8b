"""Uncertainty decomposition (function and Module) against the closed forms and the predictive."""

import pytest
import torch
from scipy import stats
from torch import nn

from evidential_fusion import NIG, NIGHead, Uncertainty, UncertaintyDecomposition, uncertainty_decomposition


def _nig(dtype=torch.float64) -> NIG:
    g = torch.Generator().manual_seed(4)
    u = [torch.rand(2, 3, 4, generator=g, dtype=dtype) for _ in range(4)]
    return NIG((u[0] - 0.5) * 60, u[1] + 0.1, u[2] * 5 + 1.2, u[3] + 0.1)


def test_closed_form_and_student_t_variance():
    nig = _nig()
    out = uncertainty_decomposition(nig)
    d, g, a, b = nig.as_tuple()
    torch.testing.assert_close(out.aleatoric, b / (a - 1), rtol=1e-14, atol=0)
    torch.testing.assert_close(out.epistemic, b / (g * (a - 1)), rtol=1e-14, atol=0)
    torch.testing.assert_close(out.total, b * (1 + g) / (g * (a - 1)), rtol=1e-14, atol=0)
    torch.testing.assert_close(out.evidence, 2 * g + a, rtol=0, atol=0)
    scale = torch.sqrt(b * (1 + g) / (g * a))
    reference = stats.t(df=(2 * a).numpy(), loc=d.numpy(), scale=scale.numpy())  # independent: scipy's Var[y]
    torch.testing.assert_close(out.total, torch.from_numpy(reference.var()), rtol=1e-12, atol=0)
    torch.testing.assert_close(out.std, torch.from_numpy(reference.std()), rtol=1e-12, atol=0)
    torch.testing.assert_close(out.total, nig.variance, rtol=1e-14, atol=0)


def test_module_equals_function_and_composes_after_a_head():
    nig = _nig(torch.float32)
    by_module = UncertaintyDecomposition()(nig)
    assert isinstance(by_module, Uncertainty)
    for a, b in zip(by_module, uncertainty_decomposition(nig)):
        assert torch.equal(a, b)
    torch.manual_seed(0)
    model = nn.Sequential(NIGHead(in_channels=5, hidden_channels=8, num_layers=1), UncertaintyDecomposition())
    out = model(torch.randn(2, 5, 6, 7))
    assert all(t.shape == (2, 6, 7) for t in out)
    (grad,) = torch.autograd.grad(out.total.sum(), model[0].out.weight)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert list(UncertaintyDecomposition().parameters()) == []


def test_broadcast_fields_give_full_shape_outputs():
    nig = NIG(torch.zeros(2, 3), torch.tensor(2.0), torch.tensor(5.0), torch.tensor(8.0))
    out = uncertainty_decomposition(nig)
    assert all(t.shape == (2, 3) for t in out)
    assert torch.all(out.aleatoric == 2.0) and torch.all(out.epistemic == 1.0) and torch.all(out.evidence == 9.0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision_is_computed_in_float32(dtype):
    nig = _nig(torch.float32).to(dtype)
    out = uncertainty_decomposition(nig)
    reference = uncertainty_decomposition(nig.float())
    for a, b in zip(out, reference):
        assert a.dtype == torch.float32 and torch.equal(a, b)


def test_refuses_what_is_not_a_nig():
    with pytest.raises(TypeError, match="takes a NIG"):
        uncertainty_decomposition(torch.zeros(4, 2, 2))
