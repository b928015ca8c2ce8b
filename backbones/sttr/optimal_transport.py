"""Entropic optimal transport with a dustbin, in log space (STTR's uniqueness constraint).

Each row's W×W raw attention (left pixels × right pixels) is extended by a dustbin row and column of
constant score φ (unmatched / occluded pixels), and scaled by Sinkhorn iterations towards the
marginals μ = ν = [1, …, 1, W] / 2W (regularisation 1). The result is returned as probabilities
multiplied by 2W, so that a matched pixel's row sums to about 1.
"""

from __future__ import annotations

import torch
from torch import Tensor

SINKHORN_ITERATIONS = 10


def add_dustbins(scores: Tensor, phi: Tensor) -> Tensor:
    """(..., W, W) → (..., W+1, W+1) with the last row and column equal to ``phi``."""
    *batch, width, _ = scores.shape
    column = phi.to(scores.dtype).expand(*batch, width, 1)
    row = phi.to(scores.dtype).expand(*batch, 1, width + 1)
    return torch.cat([torch.cat([scores, column], dim=-1), row], dim=-2)


def dustbin_log_marginal(width: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """log([1]·W + [W]) − log(2W), as (W+1,)."""
    mass = torch.cat([torch.ones(width, dtype=torch.float32), torch.tensor([float(width)])]) / (2 * width)
    return mass.log().to(device=device, dtype=dtype)


def log_sinkhorn(scores: Tensor, log_mu: Tensor, log_nu: Tensor, iterations: int) -> Tensor:
    """Log-space Sinkhorn scaling of ``scores`` (..., M, N) to row marginals ``log_mu`` (M,) and column
    marginals ``log_nu`` (N,); columns are scaled first, so the rows hit their marginal exactly."""
    row_potential = torch.zeros_like(scores[..., :, 0])
    col_potential = torch.zeros_like(scores[..., 0, :])
    for _ in range(iterations):
        col_potential = log_nu - torch.logsumexp(scores + row_potential.unsqueeze(-1), dim=-2)
        row_potential = log_mu - torch.logsumexp(scores + col_potential.unsqueeze(-2), dim=-1)
    return scores + row_potential.unsqueeze(-1) + col_potential.unsqueeze(-2)


def optimal_transport(scores: Tensor, phi: Tensor, iterations: int = SINKHORN_ITERATIONS) -> Tensor:
    """Raw attention (..., W, W) (−inf allowed) → transport plan × 2W, (..., W+1, W+1), dustbins last."""
    width = scores.shape[-1]
    log_marginal = dustbin_log_marginal(width, scores.device, scores.dtype)
    plan = log_sinkhorn(add_dustbins(scores, phi), log_marginal, log_marginal, iterations)
    log_total = torch.tensor(2.0 * width, dtype=torch.float32).log().to(device=scores.device, dtype=scores.dtype)
    return (plan + log_total).exp()
