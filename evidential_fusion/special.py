"""Special functions of the evidential maths, apart from the distributions that use them: the
log-gamma ratio of the NIG's marginal density, and the standard Student-t CDF and quantile (by
scipy's ``stdtr``/``stdtrit``, in float64 on the CPU).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .shapes import broadcast_shape

__all__ = ["log_gamma_ratio", "standard_t_cdf", "standard_t_icdf"]

#: Above this α the log-gamma ratio uses its asymptotic series (below, two lgamma values).
_ASYMPTOTIC_FROM = 8.0


def log_gamma_ratio(alpha: Tensor) -> Tensor:
    """log Γ(α) − log Γ(α+½), accurate for all α > 0 (no cancellation of two large lgamma values).

    Uses lgamma below α = 8 and the asymptotic series −½log α + 1/(8α) − 1/(192α³) + 1/(640α⁵) −
    17/(14336α⁷) above (relative error < 2e-11 there).

    Shape: any; the output has the shape and dtype of ``alpha``.

    Example:
        >>> alpha = torch.tensor([1.0, 100.0], dtype=torch.float64)
        >>> torch.allclose(log_gamma_ratio(alpha), torch.lgamma(alpha) - torch.lgamma(alpha + 0.5))
        True
    """
    small = torch.lgamma(alpha.clamp_max(_ASYMPTOTIC_FROM)) - torch.lgamma(alpha.clamp_max(_ASYMPTOTIC_FROM) + 0.5)
    x = alpha.clamp_min(_ASYMPTOTIC_FROM)
    inv = 1 / x
    inv2 = inv * inv
    series = -0.5 * torch.log(x) + inv * (1 / 8 + inv2 * (-1 / 192 + inv2 * (1 / 640 - inv2 * 17 / 14336)))
    return torch.where(alpha < _ASYMPTOTIC_FROM, small, series)


def _float64_numpy(t: Tensor) -> np.ndarray:
    """``t`` as a float64 NumPy array on the CPU, outside autograd (scipy evaluates it)."""
    return t.detach().to(device="cpu", dtype=torch.float64).numpy()


def _check_probabilities(p: Tensor) -> None:
    """Raise ValueError unless every element of ``p`` lies in [0, 1] (NaN included in the refusal)."""
    bad = ~((p >= 0) & (p <= 1))
    if bool(bad.any()):
        raise ValueError(f"probability must be in [0, 1], got {float(p[bad].reshape(-1)[0])} "
                         f"({int(bad.sum())} value(s) outside)")


def standard_t_cdf(z: Tensor, dof: Tensor) -> Tensor:
    """P(T ≤ z) of the standard Student-t T with ``dof`` degrees of freedom, by ``scipy.special.stdtr``.

    Computed in float64 on the CPU without gradient; the result is float64 on ``z``'s device.
    ``dof = inf`` gives the normal CDF; ``z = ±inf`` gives 0 and 1.

    Shape: ``z`` and ``dof`` broadcast to one shape, that of the output.

    Example:
        >>> standard_t_cdf(torch.tensor([-1.0, 0.0, 1.0]), torch.tensor(1.0))  # Cauchy: ½ + atan(z)/π
        tensor([0.2500, 0.5000, 0.7500], dtype=torch.float64)
    """
    from scipy.special import stdtr

    z = torch.as_tensor(z)
    shape = broadcast_shape(z.shape, torch.as_tensor(dof).shape)
    cdf = np.asarray(stdtr(_float64_numpy(torch.as_tensor(dof)), _float64_numpy(z)), dtype=np.float64)
    return torch.from_numpy(cdf.reshape(shape)).to(z.device)


def standard_t_icdf(p: Tensor, dof: Tensor) -> Tensor:
    """The z with P(T ≤ z) = p for the standard Student-t T with ``dof`` degrees of freedom, by
    ``scipy.special.stdtrit`` on the lower tail (so that z(p) = −z(1−p) exactly).

    ``p`` must lie in [0, 1] (ValueError otherwise, NaN included); p = 0 and p = 1 give −inf and +inf.
    Computed in float64 on the CPU without gradient; the result is float64 on ``p``'s device.

    Shape: ``p`` and ``dof`` broadcast to one shape, that of the output.

    Example:
        >>> z = standard_t_icdf(torch.tensor([0.0, 0.75, 1.0]), torch.tensor(1.0))  # Cauchy: tan(π(p − ½))
        >>> [round(v, 12) for v in z.tolist()]
        [-inf, 1.0, inf]
    """
    from scipy.special import stdtrit

    p = torch.as_tensor(p)
    dof = torch.as_tensor(dof)
    shape = broadcast_shape(p.shape, dof.shape)
    _check_probabilities(p)  # before broadcasting: a scalar p is checked once, not once per pixel
    p64, dof64 = _float64_numpy(p), _float64_numpy(dof)
    lower = np.minimum(p64, 1 - p64)  # exact for p in [½, 1]
    with np.errstate(invalid="ignore"):
        z = np.asarray(stdtrit(dof64, lower), dtype=np.float64).reshape(shape)
    z = np.where(lower == 0, -np.inf, z)  # stdtrit(ν, 0) is +inf in some scipy releases
    z = np.where(p64 > 0.5, -z, z)
    return torch.from_numpy(z).to(p.device)
