"""Evidential losses: the NIG negative log-likelihood, the evidence regulariser and their masked sum.

All losses are computed in float32 (float64 stays float64) even when the NIG comes from bf16/half
autocast, and masked elements never produce NaN — neither in the value nor in the gradient — whatever
the target holds there (e.g. +inf for invalid ground truth).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from .nig import NIG

Reduction = Literal["mean", "sum", "none"]
_ASYMPTOTIC_FROM = 8.0


def _loss_dtype(x: Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def log_gamma_ratio(alpha: Tensor) -> Tensor:
    """log Γ(α) − log Γ(α+½), accurate for all α > 0 (no cancellation of two large lgamma values).

    Uses lgamma below α = 8 and the asymptotic series −½log α + 1/(8α) − 1/(192α³) + 1/(640α⁵) −
    17/(14336α⁷) above (relative error < 2e-11 there).
    """
    small = torch.lgamma(alpha.clamp_max(_ASYMPTOTIC_FROM)) - torch.lgamma(alpha.clamp_max(_ASYMPTOTIC_FROM) + 0.5)
    x = alpha.clamp_min(_ASYMPTOTIC_FROM)
    inv = 1 / x
    inv2 = inv * inv
    series = -0.5 * torch.log(x) + inv * (1 / 8 + inv2 * (-1 / 192 + inv2 * (1 / 640 - inv2 * 17 / 14336)))
    return torch.where(alpha < _ASYMPTOTIC_FROM, small, series)


def _prepare(nig: NIG, target: Tensor, valid_mask: Tensor | None) -> tuple[NIG, Tensor, Tensor | None]:
    """Upcast to the loss dtype and replace masked-out targets by δ (detached) so nothing overflows."""
    dtype = _loss_dtype(nig.delta)
    nig = nig.to(dtype)
    target = target.to(dtype)
    if valid_mask is not None:
        valid_mask = valid_mask.to(torch.bool)
        target = torch.where(valid_mask, target, nig.delta.detach())
    return nig, target, valid_mask


def nig_nll(nig: NIG, target: Tensor) -> Tensor:
    """Per-element negative log model evidence (ELFNet eq. 3, Amini et al.), shape = broadcast shape.

    L^N = ½log(π/γ) − α log Ω + (α+½) log((y−δ)²γ + Ω) + log Γ(α) − log Γ(α+½),  Ω = 2β(1+γ),

    evaluated in the algebraically equal, cancellation-free form
    ½log(π/γ) + ½log(Ω + γe²) + α·log1p(γe²/Ω) + log Γ(α) − log Γ(α+½),  e = y − δ.
    It equals −log St(y; δ, β(1+γ)/(γα), 2α).
    """
    dtype = _loss_dtype(nig.delta)
    delta, gamma, alpha, beta = (f.to(dtype) for f in nig.as_tuple())
    target = target.to(dtype)
    omega = 2 * beta * (1 + gamma)
    weighted_sq_error = gamma * (target - delta) ** 2
    return (
        0.5 * (math.log(math.pi) - torch.log(gamma))
        + 0.5 * torch.log(omega + weighted_sq_error)
        + alpha * torch.log1p(weighted_sq_error / omega)
        + log_gamma_ratio(alpha)
    )


def evidence_regularizer(nig: NIG, target: Tensor, detach_error: bool = False) -> Tensor:
    """Per-element evidence regulariser L^R = |y − δ|·(2γ + α) (ELFNet eq. 4).

    With ``detach_error=True`` the error |y − δ| is a constant, so the term only lowers the evidence
    where the prediction is wrong and never pulls δ (a common variant).
    """
    dtype = _loss_dtype(nig.delta)
    error = (target.to(dtype) - nig.delta.to(dtype)).abs()
    if detach_error:
        error = error.detach()
    return error * (2 * nig.gamma.to(dtype) + nig.alpha.to(dtype))


def masked_reduce(values: Tensor, valid_mask: Tensor | None, reduction: Reduction) -> Tensor:
    """Reduce per-element ``values`` over ``valid_mask`` (None = all).

    ``mean`` divides by the number of valid elements; with none valid it returns 0 with a zero
    gradient. ``none`` returns the per-element values with masked elements set to 0.
    """
    if valid_mask is not None:
        values = torch.where(valid_mask, values, torch.zeros((), dtype=values.dtype, device=values.device))
    if reduction == "none":
        return values
    total = values.sum()
    if reduction == "sum":
        return total
    if reduction == "mean":
        count = values.numel() if valid_mask is None else valid_mask.expand_as(values).sum()
        return total / torch.as_tensor(count, dtype=values.dtype, device=values.device).clamp_min(1)
    raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")


class EvidentialLoss(nn.Module):
    """L^U = mean over valid pixels of L^N + τ·L^R (ELFNet eq. 5).

    Args:
        tau: weight τ of the evidence regulariser (the paper uses 0.5; the official main.py 0.05).
        reduction: 'mean' (over valid elements), 'sum' or 'none'.
        detach_error: stop the regulariser's gradient through |y − δ|.

    Call: ``loss(nig, target, valid_mask=None)`` with fields, target and mask broadcastable to one
    shape (e.g. (B, H, W)); returns a float32 scalar (or per-element map for 'none').
    """

    def __init__(self, tau: float = 0.5, reduction: Reduction = "mean", detach_error: bool = False) -> None:
        super().__init__()
        if tau < 0:
            raise ValueError(f"tau must be >= 0, got {tau}")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        self.tau = float(tau)
        self.reduction: Reduction = reduction
        self.detach_error = detach_error

    def forward(self, nig: NIG, target: Tensor, valid_mask: Tensor | None = None) -> Tensor:
        with torch.autocast(device_type=nig.delta.device.type, enabled=False):
            nig, target, valid_mask = _prepare(nig, target, valid_mask)
            per_element = nig_nll(nig, target)
            if self.tau:
                per_element = per_element + self.tau * evidence_regularizer(nig, target, self.detach_error)
            return masked_reduce(per_element, valid_mask, self.reduction)

    def extra_repr(self) -> str:
        return f"tau={self.tau:g}, reduction={self.reduction!r}, detach_error={self.detach_error}"
