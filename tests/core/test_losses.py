"""Evidential losses: closed form, finite differences, masks, dtypes and numerical safety."""

import math

import numpy as np
import torch
from scipy.special import poch

from evidential_fusion import NIG, EvidentialLoss, evidence_regularizer, nig_nll
from evidential_fusion.heads import NIGActivation
from evidential_fusion.losses import log_gamma_ratio


def test_nll_matches_paper_formula_in_float64():
    torch.manual_seed(0)
    nig = NIG(torch.randn(50, dtype=torch.float64) * 10, torch.rand(50, dtype=torch.float64) * 5 + 0.01,
              torch.rand(50, dtype=torch.float64) * 5 + 1.01, torch.rand(50, dtype=torch.float64) * 5 + 0.01)
    y = torch.randn(50, dtype=torch.float64) * 10
    omega = 2 * nig.beta * (1 + nig.gamma)
    paper = (0.5 * torch.log(math.pi / nig.gamma) - nig.alpha * torch.log(omega)
             + (nig.alpha + 0.5) * torch.log((y - nig.delta) ** 2 * nig.gamma + omega)
             + torch.lgamma(nig.alpha) - torch.lgamma(nig.alpha + 0.5))
    torch.testing.assert_close(nig_nll(nig, y), paper, rtol=1e-12, atol=1e-12)


def test_log_gamma_ratio_matches_scipy_across_scales():
    alpha = torch.logspace(-3, 6, 400, dtype=torch.float64)
    reference = torch.from_numpy(-np.log(poch(alpha.numpy(), 0.5)))  # accurate Γ(α+½)/Γ(α)
    torch.testing.assert_close(log_gamma_ratio(alpha), reference, rtol=1e-10, atol=1e-12)


def test_regularizer_closed_form_and_detach():
    nig = NIG(torch.tensor([2.0], requires_grad=True), torch.tensor([1.5]), torch.tensor([3.0]), torch.tensor([1.0]))
    y = torch.tensor([5.0])
    reg = evidence_regularizer(nig, y)
    assert reg.item() == 3.0 * (2 * 1.5 + 3.0)
    (grad,) = torch.autograd.grad(reg.sum(), nig.delta)
    assert grad.item() == -(2 * 1.5 + 3.0)
    detached = evidence_regularizer(nig, y, detach_error=True)
    assert not detached.requires_grad


def test_gradcheck_nll_and_regularizer():
    torch.manual_seed(2)
    params = [torch.rand(4, dtype=torch.float64, requires_grad=True) + 0.3 for _ in range(4)]
    y = torch.randn(4, dtype=torch.float64) * 2

    def fn(d, g, a, b):
        nig = NIG(d * 3, g, a + 1, b)
        return nig_nll(nig, y), evidence_regularizer(nig, y)

    assert torch.autograd.gradcheck(fn, params)


def test_evidential_loss_mask_reductions():
    nig = NIG(torch.tensor([[1.0, 2.0, 3.0]]), torch.ones(1, 3), torch.full((1, 3), 2.0), torch.ones(1, 3))
    y = torch.tensor([[1.5, math.inf, 2.0]])
    mask = torch.isfinite(y)
    per = nig_nll(nig, torch.where(mask, y, 0)) + 0.5 * evidence_regularizer(nig, torch.where(mask, y, 0))
    loss = EvidentialLoss(tau=0.5)
    assert torch.isclose(loss(nig, y, mask), per[mask].mean())
    assert torch.isclose(EvidentialLoss(0.5, reduction="sum")(nig, y, mask), per[mask].sum())
    none = EvidentialLoss(0.5, reduction="none")(nig, y, mask)
    assert none[0, 1] == 0 and torch.isclose(none[0, 2], per[0, 2])


def test_empty_mask_gives_zero_and_zero_gradient():
    logits = torch.randn(1, 4, 3, 3, requires_grad=True)
    gamma, alpha, beta = NIGActivation()(logits[:, 1], logits[:, 2], logits[:, 3])
    nig = NIG(logits[:, 0], gamma, alpha, beta)
    target = torch.full((1, 3, 3), math.nan)
    value = EvidentialLoss()(nig, target, torch.zeros(1, 3, 3, dtype=torch.bool))
    (grad,) = torch.autograd.grad(value, logits)
    assert value.item() == 0.0 and torch.count_nonzero(grad) == 0


def test_extreme_logits_stay_finite_in_float32_and_bf16():
    grid = torch.tensor([-1e4, -300.0, -30.0, 0.0, 30.0, 300.0, 1e4])
    l_d, l_g, l_a, l_b = torch.meshgrid(grid, grid, grid, grid, indexing="ij")
    for dtype in (torch.float32, torch.bfloat16):
        logits = torch.stack([l_d, l_g, l_a, l_b]).to(dtype).requires_grad_(True)
        gamma, alpha, beta = NIGActivation()(logits[1], logits[2], logits[3])
        nig = NIG(logits[0].float(), gamma, alpha, beta)
        target = torch.full_like(nig.delta, 17.0)
        value = EvidentialLoss(tau=0.5)(nig, target)
        assert value.dtype == torch.float32 and torch.isfinite(value)
        (grad,) = torch.autograd.grad(value, logits)
        assert torch.isfinite(grad.float()).all()


def test_loss_is_float32_under_bf16_autocast():
    head = torch.nn.Conv2d(3, 4, 1)
    x = torch.randn(1, 3, 4, 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = head(x)
        assert logits.dtype == torch.bfloat16
        gamma, alpha, beta = NIGActivation()(logits[:, 1], logits[:, 2], logits[:, 3])
        value = EvidentialLoss()(NIG(logits[:, 0], gamma, alpha, beta), torch.ones(1, 4, 4))
    assert value.dtype == torch.float32
