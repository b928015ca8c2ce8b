"""Uncertainty-quality metrics: sparsification (AUSE/AURG), correlation, predictive NLL, coverage,
calibration — as functions of one set of pixels and as streaming accumulators.

Conventions:

* **Sparsification** (Ilg et al. 2018): sort the scored pixels by uncertainty, remove the fraction f
  with the highest uncertainty, and take the mean error of the rest. The fractions are fixed to
  ``f_k = k / num_bins`` for ``k = 0 … num_bins − 1`` (default ``num_bins = 20``: 0, 0.05, …, 0.95;
  at f_k the ``N − floor(f_k·N)`` least uncertain pixels are kept). The **oracle** ranks by the error
  itself; the **random** baseline is the expectation of a random ranking, the constant mean error.
  **AUSE** = ∫(S_unc − S_oracle) df and **AURG** = ∫(S_random − S_unc) df, both by the trapezoidal rule
  over f ∈ [0, (num_bins − 1)/num_bins] with the removed fraction (in [0, 1]) as x-axis. Curves are in
  the error's unit (px), so AUSE/AURG are too; ``normalize=True`` divides every curve by the mean
  error (the curve's first value) first, giving unit-free values. Ties in the uncertainty are broken
  by pixel order (a stable sort). An oracle uncertainty therefore has AUSE exactly 0.
* **Correlation**: Pearson and Spearman (average ranks for ties) between uncertainty and error;
  NaN when either is constant or fewer than two pixels are scored.
* **Predictive metrics** use the Student-t predictive of a :class:`~evidential_fusion.nig.NIG`,
  St(δ, β(1+γ)/(γα), 2α) (``NIG.predictive()``), evaluated in float64: **NLL** = mean of
  −log p(y); the probability integral transform u = F(y); **coverage** at level p = fraction of pixels
  whose target lies in the central interval of probability p (⇔ |2u − 1| ≤ p); **calibration
  error** = mean over the levels p_j (default 0.05, 0.10, …, 0.95) of |fraction(u ≤ p_j) − p_j|
  (the mean absolute miscalibration of the predicted quantiles, after Kuleshov et al. 2018).
  With a ``recalibration`` R (a monotone map of PIT values, e.g.
  :class:`~evidential_fusion.calibration.QuantileRecalibration`) the predictive is R∘F: u becomes
  R(F(y)) and the NLL −log p(y) − log R'(F(y)).
* Accumulators report ``*_pooled`` (all pixels of all images together) and ``*_per_image`` (mean
  over images of the per-image value; images with no scored pixel, or where the value is undefined,
  are left out). Masks are ANDed with a finite target.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from evidential_fusion.metrics.inputs import ArrayLike, as_batch, check_same_shape, evaluation_mask
from evidential_fusion.nig import NIG

DEFAULT_NUM_BINS = 20
DEFAULT_COVERAGE_LEVELS = (0.5, 0.9, 0.95)
DEFAULT_CALIBRATION_LEVELS = tuple(j / 20 for j in range(1, 20))
UNCERTAINTY_NAMES = ("aleatoric", "epistemic", "variance")


# ----------------------------------------------------------------------------- helpers
def _flat_pair(x: ArrayLike, y: ArrayLike, mask: ArrayLike | None) -> tuple[Tensor, Tensor]:
    """Selected values of two same-shaped maps as float64 1-D tensors (mask AND finite y)."""
    x_t, y_t = torch.as_tensor(x), torch.as_tensor(y)
    if x_t.shape != y_t.shape:
        raise ValueError(f"shapes differ: {tuple(x_t.shape)} vs {tuple(y_t.shape)}")
    keep = torch.isfinite(y_t)
    if mask is not None:
        mask_t = torch.as_tensor(mask).to(y_t.device)
        if mask_t.dtype != torch.bool or mask_t.shape != y_t.shape:
            raise ValueError(f"mask must be boolean of shape {tuple(y_t.shape)}")
        keep = keep & mask_t
    return x_t.to(y_t.device)[keep].double(), y_t[keep].double()


def removal_fractions(num_bins: int = DEFAULT_NUM_BINS) -> Tensor:
    """The fixed sparsification x-axis: (num_bins,) float64 ``k / num_bins``, k = 0 … num_bins − 1."""
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    return torch.arange(num_bins, dtype=torch.float64) / num_bins


def _trapezoid(values: Tensor, num_bins: int) -> float:
    return float(((values[1:] + values[:-1]) / 2).sum() / num_bins)


def _curve(error: Tensor, ranking: Tensor, num_bins: int) -> Tensor:
    count = error.numel()
    order = torch.sort(ranking, stable=True).indices
    running = torch.cumsum(error[order], dim=0)
    removed = torch.floor(removal_fractions(num_bins).to(error.device) * count).long()
    kept = count - removed
    return (running[kept - 1] / kept).cpu()


# ----------------------------------------------------------------------------- sparsification
@dataclass(frozen=True)
class Sparsification:
    """Sparsification curves of one set of pixels; all curves are (num_bins,) float64 tensors."""

    fractions: Tensor
    curve: Tensor
    oracle: Tensor
    random: Tensor
    ause: float
    aurg: float


def sparsification(error: ArrayLike, uncertainty: ArrayLike, mask: ArrayLike | None = None,
                   num_bins: int = DEFAULT_NUM_BINS, normalize: bool = False) -> Sparsification:
    """Sparsification curve, oracle, random baseline, AUSE and AURG of the selected pixels (pooled).

    Args:
        error: per-pixel error, e.g. |δ − y| (any shape).
        uncertainty: per-pixel uncertainty, same shape (higher = less trusted).
        mask: bool, pixels to use (ANDed with finite error).
        num_bins: number of removal fractions (see the module docstring).
        normalize: divide the curves by the mean error.

    Raises:
        ValueError: no pixel selected.
    """
    unc, err = _flat_pair(uncertainty, error, mask)
    keep = torch.isfinite(unc)
    if not bool(keep.all()):
        raise ValueError("uncertainty holds non-finite values at scored pixels")
    if err.numel() == 0:
        raise ValueError("sparsification needs at least one scored pixel")
    curve = _curve(err, unc, num_bins)
    oracle = _curve(err, err, num_bins)
    random = torch.full_like(curve, float(err.mean()))
    if normalize:
        scale = float(err.mean())
        curve, oracle, random = (c / scale for c in (curve, oracle, random))
    return Sparsification(
        fractions=removal_fractions(num_bins), curve=curve, oracle=oracle, random=random,
        ause=_trapezoid(curve - oracle, num_bins), aurg=_trapezoid(random - curve, num_bins),
    )


# ----------------------------------------------------------------------------- correlation
def _pearson(x: Tensor, y: Tensor) -> float:
    if x.numel() < 2:
        return math.nan
    dx, dy = x - x.mean(), y - y.mean()
    denominator = math.sqrt(float((dx * dx).sum()) * float((dy * dy).sum()))
    return float((dx * dy).sum()) / denominator if denominator > 0 else math.nan


def average_ranks(values: Tensor) -> Tensor:
    """Ranks 1 … N of a 1-D tensor, ties receiving the mean of their ranks (as ``scipy.stats.rankdata``)."""
    sorted_values, order = torch.sort(values, stable=True)
    _, inverse, counts = torch.unique_consecutive(sorted_values, return_inverse=True, return_counts=True)
    ends = torch.cumsum(counts, dim=0).double()
    mean_rank = ends - (counts.double() - 1) / 2
    ranks = torch.empty_like(values, dtype=torch.float64)
    ranks[order] = mean_rank[inverse]
    return ranks


def pearson_correlation(uncertainty: ArrayLike, error: ArrayLike, mask: ArrayLike | None = None) -> float:
    """Pearson correlation between uncertainty and error over the selected pixels."""
    return _pearson(*_flat_pair(uncertainty, error, mask))


def spearman_correlation(uncertainty: ArrayLike, error: ArrayLike, mask: ArrayLike | None = None) -> float:
    """Spearman rank correlation between uncertainty and error over the selected pixels."""
    x, y = _flat_pair(uncertainty, error, mask)
    return _pearson(average_ranks(x), average_ranks(y)) if x.numel() >= 2 else math.nan


# ----------------------------------------------------------------------------- predictive
NIGLike = NIG | Sequence[Tensor]


def _as_nig(nig: NIGLike) -> NIG:
    nig = nig if isinstance(nig, NIG) else NIG(*nig)
    return nig.map(lambda f: torch.as_tensor(f).detach().double())


def _select(nig: NIGLike, target: ArrayLike, mask: ArrayLike | None,
            batched: bool = True) -> tuple[NIG, Tensor, Tensor, int]:
    """Selected pixels of a NIG and its target: (NIG of 1-D fields, target, image index, batch size).

    ``batched``: fields are (H, W)/(B, H, W) maps and the image index says which image each selected
    pixel came from; otherwise any shape is accepted and everything counts as one image.
    """
    nig = _as_nig(nig)
    target_t = torch.as_tensor(target).double()
    if batched:
        target_t = as_batch(target_t, "target")
        nig = nig.map(lambda f: as_batch(f.expand(nig.shape), "nig field").to(target_t.device))
    else:
        nig = nig.map(lambda f: f.to(target_t.device).expand(target_t.shape).reshape(1, 1, -1))
        target_t = target_t.reshape(1, 1, -1)
        mask = None if mask is None else torch.as_tensor(mask).reshape(1, 1, -1)
    check_same_shape(delta=nig.delta, target=target_t)
    keep = evaluation_mask(target_t, mask)
    image_index = torch.arange(target_t.shape[0], device=target_t.device)[:, None, None].expand_as(keep)[keep]
    return nig.map(lambda f: f[keep]), target_t[keep], image_index, target_t.shape[0]


def predictive_nll(nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
                   recalibration: Any = None) -> float:
    """Mean negative log-likelihood of ``target`` under the NIG's Student-t predictive (pooled),
    recalibrated by ``recalibration`` when given."""
    selected, y, _, _ = _select(nig, target, mask, batched=False)
    if y.numel() == 0:
        return math.nan
    predictive = selected.predictive()
    log_density = predictive.log_prob(y)
    if recalibration is not None:
        log_density = log_density + recalibration.log_slope(predictive.cdf(y))
    return float(-log_density.mean())


def probability_integral_transform(nig: NIGLike, target: ArrayLike) -> Tensor:
    """u = F(target) under the Student-t predictive, element-wise, float64."""
    nig = _as_nig(nig)
    return nig.predictive().cdf(torch.as_tensor(target).double())


def interval_coverage(nig: NIGLike, target: ArrayLike, levels: Sequence[float] = DEFAULT_COVERAGE_LEVELS,
                      mask: ArrayLike | None = None) -> dict[float, float]:
    """Fraction of selected pixels inside the central predictive interval of each level (pooled)."""
    selected, y, _, _ = _select(nig, target, mask, batched=False)
    if y.numel() == 0:
        return {float(level): math.nan for level in levels}
    distance = (2 * selected.predictive().cdf(y) - 1).abs()
    return {float(level): float((distance <= level).double().mean()) for level in _check_levels(levels)}


def calibration_curve(nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
                      levels: Sequence[float] = DEFAULT_CALIBRATION_LEVELS) -> tuple[Tensor, Tensor]:
    """(levels, observed) float64: observed[j] = fraction of selected pixels with F(y) ≤ levels[j]."""
    selected, y, _, _ = _select(nig, target, mask, batched=False)
    levels_t = torch.tensor(_check_levels(levels), dtype=torch.float64)
    if y.numel() == 0:
        return levels_t, torch.full_like(levels_t, math.nan)
    u = selected.predictive().cdf(y).cpu()
    return levels_t, (u[:, None] <= levels_t[None, :]).double().mean(dim=0)


def calibration_error(nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
                      levels: Sequence[float] = DEFAULT_CALIBRATION_LEVELS) -> float:
    """Mean over ``levels`` of |observed − expected| quantile frequency (pooled)."""
    levels_t, observed = calibration_curve(nig, target, mask, levels)
    return float((observed - levels_t).abs().mean())


def _check_levels(levels: Sequence[float]) -> tuple[float, ...]:
    levels = tuple(float(level) for level in levels)
    if not levels or not all(0.0 < level < 1.0 for level in levels):
        raise ValueError(f"levels must be in (0, 1), got {levels}")
    return levels


# ----------------------------------------------------------------------------- streaming
class CorrelationMatrix:
    """Exact pooled Pearson correlation matrix of K variables streamed in chunks.

    Chan et al.'s pairwise update of the running mean (K) and scatter matrix (K, K), in float64 on the
    CPU: the result equals the correlation of all chunks concatenated, whatever the chunking.

    Shape:
        ``update(values)``: values (N, K), a tensor on any device or an array; ``compute()``: (K, K).

    Example:
        >>> matrix = CorrelationMatrix(2)
        >>> matrix.update(torch.tensor([[0.0, 1.0], [1.0, 3.0]]))
        >>> matrix.update(torch.tensor([[2.0, 5.0]]))
        >>> matrix.compute()
        array([[1., 1.],
               [1., 1.]])
    """

    def __init__(self, num_variables: int) -> None:
        self.count = 0
        self.mean = torch.zeros(num_variables, dtype=torch.float64)
        self.scatter = torch.zeros(num_variables, num_variables, dtype=torch.float64)

    def update(self, values: ArrayLike) -> None:
        """Add N observations of the K variables, ``values`` (N, K)."""
        chunk = torch.as_tensor(values).to(torch.float64)
        size = chunk.shape[0]
        if size == 0:
            return
        mean = chunk.mean(dim=0)
        centred = chunk - mean
        scatter, mean = (centred.T @ centred).cpu(), mean.cpu()
        total = self.count + size
        delta = mean - self.mean
        self.scatter += scatter + torch.outer(delta, delta) * (self.count * size / total)
        self.mean += delta * size / total
        self.count = total

    def compute(self) -> np.ndarray:
        """(K, K) correlations; NaN where a variable is constant or fewer than two observations were seen."""
        scale = torch.sqrt(torch.diagonal(self.scatter))
        corr = (self.scatter / torch.outer(scale, scale)).numpy()
        corr[~np.isfinite(corr)] = np.nan
        if self.count < 2:
            corr[:] = np.nan
        return corr


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else math.nan


class SparsificationMetrics:
    """Streaming sparsification and correlation of one uncertainty map against the error.

    ``update(error, uncertainty, mask)`` takes (H, W)/(B, H, W) maps. ``compute()`` returns
    ``ause_per_image``, ``aurg_per_image``, ``curve_per_image``/``oracle_per_image`` (mean curves,
    lists), ``fractions``, ``pearson_pooled`` (exact, streamed), ``pearson_per_image``,
    ``spearman_per_image``, ``pearson_image_level`` (across images, of each image's mean uncertainty
    vs mean error: the image-level analysis of Lou et al. 2023), ``num_images``; with
    ``keep_pixels=True`` (stores every scored pixel on the CPU) also ``ause_pooled``, ``aurg_pooled``,
    ``curve_pooled``, ``oracle_pooled`` and ``spearman_pooled``. ``rank_correlations=False`` leaves out
    the Spearman keys (and the two rank sorts per image they cost).

    ``update`` returns each image's :class:`Sparsification` (None for an image with no scored pixel),
    so that a caller that also wants per-image values need not sort the pixels again.
    """

    def __init__(self, num_bins: int = DEFAULT_NUM_BINS, normalize: bool = False, keep_pixels: bool = False,
                 rank_correlations: bool = True) -> None:
        removal_fractions(num_bins)  # validates
        self.num_bins, self.normalize, self.keep_pixels = num_bins, normalize, keep_pixels
        self.rank_correlations = rank_correlations
        self.reset()

    def reset(self) -> None:
        self._per_image: list[Sparsification] = []
        self._pearson: list[float] = []
        self._spearman: list[float] = []
        self._image_means: list[tuple[float, float]] = []
        self._pooled = CorrelationMatrix(2)
        self._kept: list[tuple[Tensor, Tensor]] = []

    def update(self, error: ArrayLike, uncertainty: ArrayLike,
               mask: ArrayLike | None = None) -> list[Sparsification | None]:
        error_t = as_batch(error, "error")
        unc_t = as_batch(uncertainty, "uncertainty").to(error_t.device)
        check_same_shape(error=error_t, uncertainty=unc_t)
        keep = evaluation_mask(error_t, mask)
        results: list[Sparsification | None] = []
        for b in range(error_t.shape[0]):
            err, unc = error_t[b][keep[b]].double(), unc_t[b][keep[b]].double()
            if err.numel() == 0:
                results.append(None)
                continue
            results.append(sparsification(err, unc, num_bins=self.num_bins, normalize=self.normalize))
            self._per_image.append(results[-1])
            self._pearson.append(_pearson(unc, err))
            if self.rank_correlations:
                ranked = err.numel() >= 2
                self._spearman.append(_pearson(average_ranks(unc), average_ranks(err)) if ranked else math.nan)
            self._image_means.append((float(unc.mean()), float(err.mean())))
            self._pooled.update(torch.stack((unc, err), dim=1))
            if self.keep_pixels:
                self._kept.append((err.float().cpu(), unc.float().cpu()))
        return results

    def compute(self) -> dict[str, object]:
        out: dict[str, object] = {"fractions": removal_fractions(self.num_bins).tolist(),
                                  "num_images": len(self._per_image)}
        if self._per_image:
            out["ause_per_image"] = _nanmean([s.ause for s in self._per_image])
            out["aurg_per_image"] = _nanmean([s.aurg for s in self._per_image])
            out["curve_per_image"] = torch.stack([s.curve for s in self._per_image]).mean(0).tolist()
            out["oracle_per_image"] = torch.stack([s.oracle for s in self._per_image]).mean(0).tolist()
        else:
            out["ause_per_image"] = out["aurg_per_image"] = math.nan
        out["pearson_pooled"] = float(self._pooled.compute()[0, 1])
        out["pearson_per_image"] = _nanmean(self._pearson)
        if self.rank_correlations:
            out["spearman_per_image"] = _nanmean(self._spearman)
        means = torch.tensor(self._image_means, dtype=torch.float64).reshape(-1, 2)
        out["pearson_image_level"] = _pearson(means[:, 0], means[:, 1])
        if self.keep_pixels:
            if self._kept:
                err = torch.cat([e for e, _ in self._kept]).double()
                unc = torch.cat([u for _, u in self._kept]).double()
                pooled = sparsification(err, unc, num_bins=self.num_bins, normalize=self.normalize)
                out.update(ause_pooled=pooled.ause, aurg_pooled=pooled.aurg, curve_pooled=pooled.curve.tolist(),
                           oracle_pooled=pooled.oracle.tolist())
                if self.rank_correlations:
                    out["spearman_pooled"] = _pearson(average_ranks(unc), average_ranks(err))
            else:
                out.update(ause_pooled=math.nan, aurg_pooled=math.nan)
                if self.rank_correlations:
                    out["spearman_pooled"] = math.nan
        return out


class PredictiveMetrics:
    """Streaming NLL, interval coverage and calibration error of a NIG's Student-t predictive.

    ``update(nig, target, mask, recalibration=None)``: ``nig`` a :class:`~evidential_fusion.nig.NIG`
    (or a (δ, γ, α, β) tuple) with (H, W)/(B, H, W) fields; ``recalibration`` an optional PIT map (see
    the module docstring). ``compute()`` returns ``nll_pooled``, ``nll_per_image``,
    ``coverage_<p>_pooled``/``_per_image`` for each coverage level, ``calibration_error_pooled``
    (from the pooled quantile frequencies), ``calibration_error_per_image``,
    ``calibration_curve_pooled`` (observed frequencies, list), ``calibration_levels``, ``num_pixels``,
    ``num_images``.
    """

    def __init__(self, coverage_levels: Sequence[float] = DEFAULT_COVERAGE_LEVELS,
                 calibration_levels: Sequence[float] = DEFAULT_CALIBRATION_LEVELS) -> None:
        self.coverage_levels = _check_levels(coverage_levels)
        self.calibration_levels = _check_levels(calibration_levels)
        self.reset()

    def reset(self) -> None:
        self._nll_sum: list[Tensor] = []
        self._count: list[Tensor] = []
        self._covered: list[Tensor] = []  # (B, L)
        self._below: list[Tensor] = []  # (B, J)

    def update(self, nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
               recalibration: Any = None) -> None:
        selected, y, image_index, batch = _select(nig, target, mask)
        image_index = image_index.cpu()
        predictive = selected.predictive()
        nll = -predictive.log_prob(y)
        u = predictive.cdf(y)
        if recalibration is not None:
            nll = nll - recalibration.log_slope(u)
            u = recalibration(u)
        nll, u = nll.cpu(), u.cpu()
        coverage = torch.tensor(self.coverage_levels, dtype=torch.float64)
        calibration = torch.tensor(self.calibration_levels, dtype=torch.float64)
        covered = ((2 * u - 1).abs()[:, None] <= coverage[None, :]).double()
        below = (u[:, None] <= calibration[None, :]).double()

        def per_image(values: Tensor) -> Tensor:
            out = torch.zeros((batch, *values.shape[1:]), dtype=torch.float64)
            return out.index_add_(0, image_index, values)

        self._nll_sum.append(per_image(nll))
        self._count.append(per_image(torch.ones_like(nll)))
        self._covered.append(per_image(covered))
        self._below.append(per_image(below))

    def compute(self) -> dict[str, object]:
        levels = torch.tensor(self.calibration_levels, dtype=torch.float64)
        n_cov, n_cal = len(self.coverage_levels), len(self.calibration_levels)
        if self._count:
            count, nll = torch.cat(self._count), torch.cat(self._nll_sum)
            covered, below = torch.cat(self._covered), torch.cat(self._below)
        else:
            count = nll = torch.zeros(0, dtype=torch.float64)
            covered, below = torch.zeros((0, n_cov), dtype=torch.float64), torch.zeros((0, n_cal), dtype=torch.float64)
        scored = count > 0
        total = float(count.sum())
        nan_cov, nan_cal = torch.full((n_cov,), math.nan), torch.full((n_cal,), math.nan)
        any_image = bool(scored.any())
        per_pixel = count[scored][:, None]

        cov_pooled = covered.sum(0) / total if total > 0 else nan_cov
        cov_image = (covered[scored] / per_pixel).mean(0) if any_image else nan_cov
        below_pooled = below.sum(0) / total if total > 0 else nan_cal
        below_image = below[scored] / per_pixel

        out: dict[str, object] = {"calibration_levels": list(self.calibration_levels)}
        out["nll_pooled"] = float(nll.sum()) / total if total > 0 else math.nan
        out["nll_per_image"] = float((nll[scored] / count[scored]).mean()) if any_image else math.nan
        for j, level in enumerate(self.coverage_levels):
            out[f"coverage_{level:g}_pooled"] = float(cov_pooled[j])
            out[f"coverage_{level:g}_per_image"] = float(cov_image[j])
        out["calibration_curve_pooled"] = below_pooled.tolist()
        out["calibration_error_pooled"] = float((below_pooled - levels).abs().mean())
        out["calibration_error_per_image"] = (
            float((below_image - levels[None, :]).abs().mean(1).mean()) if any_image else math.nan)
        out["num_pixels"], out["num_images"] = int(total), int(scored.sum())
        return out


class UncertaintyMetrics:
    """All uncertainty metrics of a NIG prediction at once.

    Args:
        uncertainties: NIG properties to rank pixels by (``"aleatoric"``, ``"epistemic"``,
            ``"variance"``); each gets a :class:`SparsificationMetrics` against ``|δ − y|``.
        num_bins, normalize, keep_pixels, rank_correlations: passed to :class:`SparsificationMetrics`.
        coverage_levels, calibration_levels: passed to :class:`PredictiveMetrics`.

    ``compute()`` returns one flat dict: ``"<uncertainty>/<key>"`` for the sparsification keys and
    the :class:`PredictiveMetrics` keys as they are.
    """

    def __init__(self, uncertainties: Sequence[str] = ("aleatoric", "epistemic"), num_bins: int = DEFAULT_NUM_BINS,
                 normalize: bool = False, keep_pixels: bool = False,
                 coverage_levels: Sequence[float] = DEFAULT_COVERAGE_LEVELS,
                 calibration_levels: Sequence[float] = DEFAULT_CALIBRATION_LEVELS,
                 rank_correlations: bool = True) -> None:
        unknown = set(uncertainties) - set(UNCERTAINTY_NAMES)
        if unknown:
            raise ValueError(f"unknown uncertainties {sorted(unknown)}; choose from {UNCERTAINTY_NAMES}")
        self.sparsification = {name: SparsificationMetrics(num_bins, normalize, keep_pixels, rank_correlations)
                               for name in uncertainties}
        self.predictive = PredictiveMetrics(coverage_levels, calibration_levels)

    def reset(self) -> None:
        for metric in self.sparsification.values():
            metric.reset()
        self.predictive.reset()

    def update(self, nig: NIGLike, target: ArrayLike, mask: ArrayLike | None = None,
               recalibration: Any = None) -> dict[str, list[Sparsification | None]]:
        """Score a batch; ``recalibration`` (optional) recalibrates the predictive metrics only (the
        sparsification and correlations depend on the NIG alone). Returns each uncertainty's per-image
        :class:`Sparsification` (as :meth:`SparsificationMetrics.update`)."""
        nig = _as_nig(nig)
        target_t = torch.as_tensor(target)
        error = (nig.delta - target_t.to(nig.delta.device).double()).abs()
        curves = {name: metric.update(error, getattr(nig, name), mask) for name, metric in self.sparsification.items()}
        self.predictive.update(nig, target_t, mask, recalibration)
        return curves

    def compute(self) -> dict[str, object]:
        out: dict[str, object] = {}
        for name, metric in self.sparsification.items():
            out.update({f"{name}/{key}": value for key, value in metric.compute().items()})
        out.update(self.predictive.compute())
        return out
