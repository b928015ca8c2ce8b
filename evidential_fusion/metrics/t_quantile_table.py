"""Student-t quantiles for many pixels at a few probabilities: a table in 1/ν, interpolated.

Interval widths need t⁻¹_ν(p) at every scored pixel (its own ν = 2α) for every interval bound of
every level, raw and recalibrated. Calling scipy's ``stdtrit`` per pixel for each of those bounds is
most of an evaluation's metric time. Here each lower-tail probability p gets one table of
log(−t⁻¹_ν(p)) on a uniform grid of s = 1/ν ∈ [0, 2] (ν ≥ ½; s = 0 is ν = ∞, the normal quantile),
computed by scipy (``stdtrit``, ``ndtri``) and cached; each pixel interpolates it linearly in s.
In s the log-quantile is smooth over the whole range (a series in 1/ν for large ν, close to linear in
1/ν for small ν), so :data:`GRID_SIZE` knots keep the relative error under
:data:`RELATIVE_ERROR_BOUND` for tails down to :data:`MIN_TAIL`
(``tests/metrics/test_t_quantile_table.py`` checks this against ``stdtrit`` at random ν and p).
Pixels with ν < ½ (or NaN) and tails below :data:`MIN_TAIL` are computed by ``stdtrit`` itself.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from evidential_fusion.special import standard_t_icdf

#: Knots of each table, uniform in s = 1/ν over [0, MAX_INVERSE_DOF].
GRID_SIZE = 8192
MAX_INVERSE_DOF = 2.0
#: Smaller lower-tail probabilities are not tabulated (their quantiles come from ``stdtrit``).
MIN_TAIL = 1e-9
#: The largest relative error of a tabulated quantile (the test's bound; measured about 5e-7).
RELATIVE_ERROR_BOUND = 1e-6


@functools.lru_cache(maxsize=512)
def _log_magnitude_row(tail: float) -> np.ndarray:
    """log(−t⁻¹_ν(tail)) at the knots s_k = k·h (float64, (GRID_SIZE,)), for 0 < tail < ½."""
    from scipy.special import ndtri, stdtrit

    inverse_dof = np.linspace(0.0, MAX_INVERSE_DOF, GRID_SIZE)
    quantile = np.empty(GRID_SIZE)
    quantile[0] = ndtri(tail)  # ν = ∞
    quantile[1:] = stdtrit(1.0 / inverse_dof[1:], tail)
    row = np.log(-quantile)
    row.setflags(write=False)  # shared by every caller through the cache
    return row


def tabulated_t_quantiles(probabilities: Sequence[float], dof: Tensor) -> list[Tensor]:
    """t⁻¹_ν(p) of the standard Student-t for each p in ``probabilities``, element-wise in ``dof``
    (float64, the shape and device of ``dof``); within :data:`RELATIVE_ERROR_BOUND` of ``stdtrit``.

    Each distinct lower tail min(p, 1 − p) is evaluated once, the upper quantile being minus the
    lower one; p = 0 and p = 1 give −inf and +inf, p = ½ gives 0. Meant for statistics over many
    pixels (mean interval widths); :func:`~evidential_fusion.special.standard_t_icdf` is the exact one.

    Example:
        >>> import torch
        >>> low, high = tabulated_t_quantiles([0.25, 0.975], torch.tensor([10.0, float("inf")]))
        >>> [round(v, 4) for v in low.tolist()], [round(v, 4) for v in high.tolist()]
        ([-0.6998, -0.6745], [2.2281, 1.96])
    """
    values = [float(p) for p in probabilities]
    for p in values:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"probability must be in [0, 1], got {p}")
    dof = torch.as_tensor(dof, dtype=torch.float64)
    inverse_dof = 1.0 / dof
    tabulated = (inverse_dof >= 0) & (inverse_dof <= MAX_INVERSE_DOF)  # NaN and ν < ½ are not
    position = inverse_dof.clamp(0.0, MAX_INVERSE_DOF).nan_to_num(0.0) * ((GRID_SIZE - 1) / MAX_INVERSE_DOF)
    index = position.floor().clamp(max=GRID_SIZE - 2).long()
    next_index, weight = index + 1, position - index  # shared by every tail's table
    outside = None if bool(tabulated.all()) else ~tabulated

    def lower_quantile(tail: float) -> Tensor:
        if tail == 0.0:
            return torch.full_like(dof, -torch.inf)
        if tail == 0.5:
            return torch.zeros_like(dof)
        if tail < MIN_TAIL:
            return standard_t_icdf(torch.tensor(tail, dtype=torch.float64), dof)
        row = torch.from_numpy(_log_magnitude_row(tail).copy()).to(dof.device)
        quantile = -torch.lerp(row[index], row[next_index], weight).exp()
        if outside is not None:
            quantile[outside] = standard_t_icdf(torch.tensor(tail, dtype=torch.float64), dof[outside])
        return quantile

    tails = {tail: lower_quantile(tail) for tail in {min(p, 1 - p) for p in values}}
    return [-tails[1 - p] if p > 0.5 else tails[p] for p in values]
