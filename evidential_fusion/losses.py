"""Evidential losses: the NIG negative log-likelihood, the evidence regulariser and their masked sum.

All losses are computed in float32 (float64 stays float64) even when the NIG comes from bf16/half
autocast, and masked elements never produce NaN — neither in the value nor in the gradient — whatever
the target holds there (e.g. +inf for invalid ground truth). :class:`EvidentialLoss` treats a
non-finite target as invalid even without a mask.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from .nig import NIG
from .special import log_gamma_ratio

__all__ = ["EvidentialLoss", "evidence_regularizer", "log_gamma_ratio", "masked_reduce", "nig_nll"]

Reduction = Literal["mean", "sum", "none"]


def _loss_dtype(x: Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _prepare(nig: NIG, target: Tensor, valid_mask: Tensor | None) -> tuple[NIG, Tensor, Tensor]:
    """Upcast to the loss dtype; the valid elements are the mask's (all without one) whose target is
    finite, and the others' targets become δ (detached) so nothing overflows or turns NaN."""
    dtype = _loss_dtype(nig.delta)
    nig = nig.to(dtype)
    target = target.to(dtype)
    valid = torch.isfinite(target)  # NaN/Inf ground truth is invalid, with or without a mask
    if valid_mask is not None:
        valid = valid & valid_mask.to(torch.bool)
    target = torch.where(valid, target, nig.delta.detach())
    return nig, target, valid


def nig_nll(nig: NIG, target: Tensor) -> Tensor:
    r"""Per-element negative log model evidence (Lou et al. 2023 eq. 3, Amini et al.): ``-nig.log_prob(target)``.

    .. math::
        L^N = \tfrac12\log\frac{\pi}{\gamma} - \alpha\log\Omega + (\alpha+\tfrac12)\log\big((y-\delta)^2\gamma
        + \Omega\big) + \log\Gamma(\alpha) - \log\Gamma(\alpha+\tfrac12),\qquad \Omega = 2\beta(1+\gamma),

    i.e. −log St(y; δ, β(1+γ)/(γα), 2α), evaluated by :meth:`NIG.log_prob` in a cancellation-free form,
    in float32 for half/bfloat16 fields (float64 stays float64). Like ``log_prob`` it checks ``target``
    (no NaN) when the NIG was built with validation on; use :class:`EvidentialLoss` for masked targets.

    Shape:
        nig: fields broadcastable to S; target: broadcastable with S; output: the broadcast shape.

    Example:
        >>> nig = NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([5.0]), torch.tensor([8.0]))
        >>> nig_nll(nig, torch.tensor([4.0]))
        tensor([1.6062])
    """
    return -nig.log_prob(target)


def evidence_regularizer(nig: NIG, target: Tensor, detach_error: bool = False) -> Tensor:
    """Per-element evidence regulariser L^R = |y − δ|·(2γ + α) (Lou et al. 2023, eq. 4).

    With ``detach_error=True`` the error |y − δ| is a constant, so the term only lowers the evidence
    where the prediction is wrong and never pulls δ (a common variant).

    Shape:
        nig: fields broadcastable to S; target: broadcastable with S; output: the broadcast shape.

    Example:
        >>> nig = NIG(torch.tensor([2.0]), torch.tensor([1.5]), torch.tensor([3.0]), torch.tensor([1.0]))
        >>> evidence_regularizer(nig, torch.tensor([5.0]))  # |5 − 2|·(2·1.5 + 3)
        tensor([18.])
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

    Example:
        >>> masked_reduce(torch.tensor([1.0, 5.0, 3.0]), torch.tensor([True, False, True]), "mean")
        tensor(2.)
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
    """L^U = mean over valid pixels of L^N + τ·L^R (Lou et al. 2023, eq. 5).

    Args:
        tau: weight τ of the evidence regulariser (the paper uses 0.5; the official main.py 0.05).
        reduction: 'mean' (over valid elements), 'sum' or 'none'.
        detach_error: stop the regulariser's gradient through |y − δ|.

    L^U = (1/|V|)·Σ_{i∈V} [−log p(y_i | NIG_i) + τ·|y_i − δ_i|·(2γ_i + α_i)],

    V the valid elements, −log p the NIG's ``-log_prob`` (:func:`nig_nll`).

    Shape:
        ``loss(nig, target, valid_mask=None)`` with fields, target and mask broadcastable to one shape S
        (e.g. (B, H, W)); returns a float32 scalar (float64 for float64 fields), or S for 'none'.
        Targets at masked elements may hold anything (inf, NaN): they affect neither value nor gradient.
        A non-finite target (NaN, ±inf) is invalid ground truth whether or not a mask is given: it is
        left out like a masked element (so an unmasked NaN target never makes the loss NaN).

    Example:
        >>> nig = NIG(torch.zeros(1, 2, 2), torch.ones(1, 2, 2), torch.full((1, 2, 2), 2.0), torch.ones(1, 2, 2))
        >>> target = torch.tensor([[[0.5, float("inf")], [-1.0, 2.0]]])
        >>> loss = EvidentialLoss(tau=0.5)(nig, target, valid_mask=torch.isfinite(target))
        >>> bool(torch.isfinite(loss)), loss.dtype
        (True, torch.float32)
        >>> valid = torch.isfinite(target)
        >>> manual = nig_nll(nig, target)[valid] + 0.5 * evidence_regularizer(nig, target)[valid]
        >>> torch.isclose(loss, manual.mean())
        tensor(True)
    """

    def __init__(self, tau: float = 0.5, reduction: Reduction = "mean", detach_error: bool = False) -> None:
        super().__init__()
        if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau >= 0):
            raise ValueError(f"tau must be a finite number >= 0 (the weight of the evidence regulariser), got {tau!r}")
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
