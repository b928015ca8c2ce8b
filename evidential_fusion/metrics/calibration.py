"""Calibration of predictive intervals: coverage at many levels, coverage error, width, NLL.

Conventions (the predictive is the Student-t of a :class:`~evidential_fusion.nig.NIG`,
St(δ, β(1+γ)/(γα), 2α), evaluated in float64):

* **Levels**: central intervals of probability p ∈ ``DEFAULT_INTERVAL_LEVELS`` = 0.1, 0.2, …, 0.9, 0.95.
* **Coverage** at p: the fraction of scored pixels whose target lies inside the central interval of
  probability p, ⇔ |2u − 1| ≤ p with u = F(y) (the probability integral transform).
* **Coverage error** (mean absolute coverage error): mean over the levels of |coverage(p) − p|, a
  fraction (× 100: percentage points). 0 for calibrated intervals at every level.
* **Width** (sharpness) at p: the interval's length, 2·scale·t⁻¹_{2α}((1 + p)/2), in px, averaged
  over the scored pixels. :func:`interval_width` takes the Student-t quantile from scipy's ``stdtrit``
  per pixel (:func:`~evidential_fusion.special.standard_t_icdf`); :class:`IntervalCalibration`, which
  needs every bound of every level at every pixel, from a cached table in 1/ν interpolated per pixel
  (:mod:`evidential_fusion.metrics.t_quantile_table`, relative error below 1e-6).
* **NLL**: mean −log p(y) of the Student-t predictive (nats).
* **Recalibrated predictives.** Every function and :class:`IntervalCalibration` take an optional
  ``recalibration``: a monotone map R of PIT values (e.g.
  :class:`~evidential_fusion.calibration.QuantileRecalibration`: ``R(u)``, ``R.inverse(q)``,
  ``R.log_slope(u)``). The predictive is then F_cal = R∘F: coverage uses |2R(u) − 1| ≤ p, the
  interval is [F⁻¹(R⁻¹((1 − p)/2)), F⁻¹(R⁻¹((1 + p)/2))] and the NLL is −log p(y) − log R'(u).
* ``*_pooled``: all scored pixels of all images together; ``*_per_image``: the mean over images of
  each image's value (images without scored pixels are left out). Masks are ANDed with a finite
  target, as everywhere in :mod:`evidential_fusion.metrics`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor

from evidential_fusion.metrics.inputs import ArrayLike
from evidential_fusion.metrics.t_quantile_table import tabulated_t_quantiles
from evidential_fusion.metrics.uncertainty import NIGLike, _check_levels, _select
from evidential_fusion.nig import NIG
from evidential_fusion.special import standard_t_icdf

DEFAULT_INTERVAL_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


class PITMap(Protocol):
    """A monotone map R of [0, 1] (PIT values), as :class:`~evidential_fusion.calibration.QuantileRecalibration`."""

    def __call__(self, u: Tensor) -> Tensor: ...

    def inverse(self, q: Tensor | float) -> Tensor: ...

    def log_slope(self, u: Tensor) -> Tensor: ...


def _quantiles(probabilities: Sequence[float], dof: Tensor) -> list[Tensor]:
    """t⁻¹_ν(p) for each p (float64, the shape of ``dof``): one scipy pass per distinct lower tail
    min(p, 1 − p), the upper quantile being minus the lower one."""
    tails = {tail: standard_t_icdf(torch.tensor(tail, dtype=torch.float64, device=dof.device), dof)
             for tail in {min(p, 1 - p) for p in map(float, probabilities)}}
    return [-tails[1 - p] if p > 0.5 else tails[p] for p in map(float, probabilities)]


def standard_t_quantile(probability: float, dof: Tensor) -> Tensor:
    """t⁻¹_ν(probability) of the standard Student-t, element-wise in ``dof`` (ν > 0; ∞: the normal),
    float64 on ``dof``'s device, by scipy's ``stdtrit``.

    Shape: the output has the shape of ``dof``.

    Example:
        >>> import torch
        >>> round(float(standard_t_quantile(0.975, torch.tensor(10.0))), 4)
        2.2281
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    return _quantiles([probability], torch.as_tensor(dof))[0]


def _interval_probabilities(level: float, recalibration: PITMap | None) -> tuple[float, float]:
    """The raw Student-t probabilities bounding the (recalibrated) central interval of ``level``."""
    low, high = (1 - level) / 2, (1 + level) / 2
    if recalibration is None:
        return low, high
    return float(recalibration.inverse(low)), float(recalibration.inverse(high))


def interval_width(nig: NIG, level: float, recalibration: PITMap | None = None) -> Tensor:
    """Width (px) of each element's central predictive interval of probability ``level``, float64:
    scale·(t⁻¹_{2α}(q_high) − t⁻¹_{2α}(q_low)) with q = (1 ± level)/2, or R⁻¹ of them when recalibrated.

    Example:
        >>> import torch
        >>> nig = NIG(torch.zeros(1), torch.ones(1), torch.full((1,), 5.0), torch.full((1,), 2.5))
        >>> round(float(interval_width(nig, 0.95)), 4)  # scale 1, ν = 10: 2 × 2.2281
        4.4563
    """
    _check_levels([level])
    predictive = nig.map(lambda f: torch.as_tensor(f).double()).predictive()
    low, high = _interval_probabilities(level, recalibration)
    lower, upper = _quantiles([low, high], predictive.dof)
    return predictive.scale * (upper - lower)


def central_coverage(nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
                     levels: Sequence[float] = DEFAULT_INTERVAL_LEVELS,
                     recalibration: PITMap | None = None) -> Tensor:
    """(L,) float64: the pooled coverage of the central interval at each level (NaN without pixels).

    Example:
        >>> import torch
        >>> nig = NIG(torch.zeros(4), torch.ones(4), torch.full((4,), 3.0), torch.ones(4))
        >>> central_coverage(nig, torch.tensor([0.0, 0.1, 5.0, -9.0]), levels=(0.5, 0.9995)).tolist()
        [0.5, 0.75]
    """
    selected, y, _, _ = _select(nig, target, mask, batched=False)
    levels_t = torch.tensor(_check_levels(levels), dtype=torch.float64)
    if y.numel() == 0:
        return torch.full_like(levels_t, math.nan)
    u = selected.predictive().cdf(y)
    if recalibration is not None:
        u = recalibration(u)
    distance = (2 * u - 1).abs().cpu()
    return (distance[:, None] <= levels_t[None, :]).double().mean(0)


def coverage_error(observed: Sequence[float] | Tensor, levels: Sequence[float] = DEFAULT_INTERVAL_LEVELS) -> float:
    """Mean over the levels of |observed coverage − level| (a fraction).

    Example:
        >>> round(coverage_error([0.2, 0.8], levels=(0.1, 0.9)), 6)
        0.1
    """
    levels_t = torch.tensor(_check_levels(levels), dtype=torch.float64)
    observed_t = torch.as_tensor(observed, dtype=torch.float64).reshape(-1)
    if observed_t.numel() != levels_t.numel():
        raise ValueError(f"{observed_t.numel()} coverages for {levels_t.numel()} levels")
    return float((observed_t - levels_t).abs().mean())


class IntervalCalibration:
    """Streaming coverage, coverage error, interval width and NLL of a NIG's Student-t predictive.

    ``update(nig, target, mask, recalibration)``: ``nig`` a :class:`~evidential_fusion.nig.NIG` (or
    (δ, γ, α, β)) with (H, W)/(B, H, W) fields, ``target`` and ``mask`` the same shape,
    ``recalibration`` an optional PIT map (see the module docstring). ``compute()`` returns
    ``levels``; ``coverage_pooled``/``coverage_per_image`` and ``width_pooled``/``width_per_image``
    (lists, one value per level); ``coverage_error_pooled`` (from the pooled coverages) and
    ``coverage_error_per_image`` (mean of each image's error); ``nll_pooled``/``nll_per_image``;
    ``num_pixels``; ``num_images``. See the module docstring for the conventions. ``update`` also
    returns the batch's per-image sums (float64, CPU): ``count`` (B,) scored pixels, ``covered``
    (B, L) pixels inside each interval, ``width`` (B, L) and ``nll`` (B,) summed over the pixels, so
    that per-image values need no second pass over the predictive.

    Example:
        >>> import torch
        >>> metric = IntervalCalibration(levels=(0.5, 0.9))
        >>> nig = NIG(torch.zeros(1, 2, 2), torch.ones(1, 2, 2), torch.full((1, 2, 2), 3.0), torch.ones(1, 2, 2))
        >>> sums = metric.update(nig, torch.tensor([[[0.0, 0.1], [5.0, -9.0]]]))
        >>> metric.compute()["coverage_pooled"], sums["count"].tolist(), sums["covered"].tolist()
        ([0.5, 0.5], [4.0], [[2.0, 2.0]])
    """

    def __init__(self, levels: Sequence[float] = DEFAULT_INTERVAL_LEVELS) -> None:
        self.levels = _check_levels(levels)
        self.reset()

    def reset(self) -> None:
        self._count: list[Tensor] = []  # (B,)
        self._covered: list[Tensor] = []  # (B, L)
        self._width: list[Tensor] = []  # (B, L)
        self._nll: list[Tensor] = []  # (B,)

    def update(self, nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
               recalibration: PITMap | None = None) -> dict[str, Tensor]:
        selected, y, image_index, batch = _select(nig, target, mask)
        image_index = image_index.cpu()
        predictive = selected.predictive()
        levels = torch.tensor(self.levels, dtype=torch.float64)
        u = predictive.cdf(y)
        nll = -predictive.log_prob(y)
        if recalibration is not None:
            nll = nll - recalibration.log_slope(u)
            u = recalibration(u)
        distance = (2 * u - 1).abs().cpu()
        covered = (distance[:, None] <= levels[None, :]).double()
        bounds = [q for level in self.levels for q in _interval_probabilities(level, recalibration)]
        quantiles = tabulated_t_quantiles(bounds, predictive.dof)  # one stdtrit per pixel and bound costs ~20×
        width = torch.stack([high - low for low, high in zip(quantiles[0::2], quantiles[1::2])], dim=1)
        width = (predictive.scale[:, None] * width).cpu()
        nll = nll.cpu()

        def per_image(values: Tensor) -> Tensor:
            return torch.zeros((batch, *values.shape[1:]), dtype=torch.float64).index_add_(0, image_index, values)

        sums = {"count": per_image(torch.ones_like(nll)), "covered": per_image(covered), "width": per_image(width),
                "nll": per_image(nll)}
        self._count.append(sums["count"])
        self._covered.append(sums["covered"])
        self._width.append(sums["width"])
        self._nll.append(sums["nll"])
        return sums

    def compute(self) -> dict[str, object]:
        count_levels = len(self.levels)
        if self._count:
            count, nll = torch.cat(self._count), torch.cat(self._nll)
            covered, width = torch.cat(self._covered), torch.cat(self._width)
        else:
            count = nll = torch.zeros(0, dtype=torch.float64)
            covered = width = torch.zeros((0, count_levels), dtype=torch.float64)
        scored = count > 0
        total = float(count.sum())
        nan_levels = [math.nan] * count_levels
        out: dict[str, object] = {"levels": list(self.levels), "num_pixels": int(total),
                                  "num_images": int(scored.sum())}
        if total == 0:
            out.update(coverage_pooled=nan_levels, coverage_per_image=nan_levels, width_pooled=nan_levels,
                       width_per_image=nan_levels, coverage_error_pooled=math.nan,
                       coverage_error_per_image=math.nan, nll_pooled=math.nan, nll_per_image=math.nan)
            return out
        per_pixel = count[scored][:, None]
        coverage_image = covered[scored] / per_pixel
        levels_t = torch.tensor(self.levels, dtype=torch.float64)
        out["coverage_pooled"] = (covered.sum(0) / total).tolist()
        out["coverage_per_image"] = coverage_image.mean(0).tolist()
        out["width_pooled"] = (width.sum(0) / total).tolist()
        out["width_per_image"] = (width[scored] / per_pixel).mean(0).tolist()
        out["coverage_error_pooled"] = coverage_error(out["coverage_pooled"], self.levels)
        out["coverage_error_per_image"] = float((coverage_image - levels_t).abs().mean(1).mean())
        out["nll_pooled"] = float(nll.sum()) / total
        out["nll_per_image"] = float((nll[scored] / count[scored]).mean())
        return out
