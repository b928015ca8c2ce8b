"""Streaming disparity-error metrics: EPE, bad-N, KITTI D1 and occlusion IoU.

Conventions (for every metric here):

* Inputs are tensors or NumPy arrays of shape (H, W), (B, H, W) or (B, 1, H, W); each slice along B
  is one image. ``pred`` and ``target`` are disparities in pixels; ``mask`` (bool, optional) selects
  the pixels to score and is ANDed with ``isfinite(target)``.
* ``e = |pred − target|``, computed in float64.
* **EPE** = mean of e. **bad-N** = fraction of pixels with e > N (strict). **D1** (KITTI) = fraction
  with e > 3 px **and** e > 5 % of |target| (both strict). A non-finite prediction counts as an error
  for bad-N/D1 and makes EPE non-finite — it is never silently dropped.
* Rates are fractions in [0, 1] (multiply by 100 for the percentages papers report).
* ``compute()`` gives both reductions: **pooled** = Σ over all pixels of all images / number of those
  pixels; **per-image** = the mean over images of each image's own value. Images with no selected
  pixel are left out of the per-image mean; with no pixel at all both are NaN.
* **Occlusion IoU** compares a predicted occlusion mask (bool, or a probability thresholded with
  ``> threshold``) with the true one: |P ∩ T| / |P ∪ T| over the selected pixels; an image where both
  are empty has no IoU and is left out of the per-image mean.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from evidential_fusion.metrics.inputs import ArrayLike, as_batch, as_mask, check_same_shape, evaluation_mask


@dataclass(frozen=True)
class RateResult:
    """One metric under both reductions (see the module docstring).

    Attributes:
        pooled: Σ numerators / Σ denominators over every image seen.
        per_image: mean of the per-image ratios over the images with a non-zero denominator.
        count: Σ denominators (pixels scored; for IoU, pixels in the unions).
        num_images: images that entered the per-image mean.
    """

    pooled: float
    per_image: float
    count: int
    num_images: int


class RatioAccumulator:
    """Accumulates one (numerator, denominator) pair per image; the base of the metrics below."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget every update."""
        self._numerators: list[Tensor] = []
        self._denominators: list[Tensor] = []

    def add(self, numerators: Tensor, denominators: Tensor) -> None:
        """Record per-image numerators and denominators, both of shape (B,)."""
        self._numerators.append(numerators.detach().to("cpu", torch.float64).reshape(-1))
        self._denominators.append(denominators.detach().to("cpu", torch.float64).reshape(-1))

    def compute(self) -> RateResult:
        """Both reductions of everything added so far."""
        if not self._numerators:
            return RateResult(math.nan, math.nan, 0, 0)
        numerators = torch.cat(self._numerators)
        denominators = torch.cat(self._denominators)
        total = float(denominators.sum())
        pooled = float(numerators.sum()) / total if total > 0 else math.nan
        scored = denominators > 0
        per_image = float((numerators[scored] / denominators[scored]).mean()) if scored.any() else math.nan
        return RateResult(pooled, per_image, int(total), int(scored.sum()))


def _errors(pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None) -> tuple[Tensor, Tensor, Tensor]:
    target_t = as_batch(target, "target")
    pred_t = as_batch(pred, "pred").to(target_t.device)
    check_same_shape(pred=pred_t, target=target_t)
    keep = evaluation_mask(target_t, mask)
    target64 = torch.where(keep, target_t.double(), torch.zeros((), dtype=torch.float64, device=target_t.device))
    error = (pred_t.double() - target64).abs()
    return error, target64, keep


def _per_image_sum(values: Tensor) -> Tensor:
    return values.flatten(1).sum(dim=1)


class EndPointError(RatioAccumulator):
    """Mean absolute disparity error (EPE), px."""

    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None) -> None:
        error, _, keep = _errors(pred, target, mask)
        zero = torch.zeros((), dtype=error.dtype, device=error.device)
        self.add(_per_image_sum(torch.where(keep, error, zero)), _per_image_sum(keep))


class BadPixelRate(RatioAccumulator):
    """Fraction of pixels with error > ``threshold`` px (bad-N)."""

    def __init__(self, threshold: float) -> None:
        if not threshold >= 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}")
        self.threshold = float(threshold)
        super().__init__()

    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None) -> None:
        error, _, keep = _errors(pred, target, mask)
        bad = ~(error <= self.threshold) & keep
        self.add(_per_image_sum(bad), _per_image_sum(keep))


class D1Error(RatioAccumulator):
    """KITTI D1: fraction with error > ``abs_threshold`` px AND > ``rel_threshold``·|target|."""

    def __init__(self, abs_threshold: float = 3.0, rel_threshold: float = 0.05) -> None:
        self.abs_threshold = float(abs_threshold)
        self.rel_threshold = float(rel_threshold)
        super().__init__()

    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None) -> None:
        error, target64, keep = _errors(pred, target, mask)
        within = (error <= self.abs_threshold) | (error <= self.rel_threshold * target64.abs())
        self.add(_per_image_sum(~within & keep), _per_image_sum(keep))


class OcclusionMaskIoU(RatioAccumulator):
    """IoU of the occluded class alone: |P ∩ O| / |P ∪ O| over the scored pixels, P the predicted and O
    the true occlusion mask, each (B, H, W). (Some training logs report a different, two-class
    quantity: the IoU averaged over the occluded and the visible class.)"""

    def __init__(self, threshold: float = 0.5) -> None:
        self.threshold = float(threshold)
        super().__init__()

    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None) -> None:
        """``pred``: bool mask or occlusion probability; ``target``: bool mask; ``mask``: pixels to score."""
        target_t = as_batch(target, "target")
        if target_t.dtype != torch.bool:
            raise ValueError(f"occlusion target must be boolean, got {target_t.dtype}")
        pred_t = as_batch(pred, "pred").to(target_t.device)
        check_same_shape(pred=pred_t, target=target_t)
        pred_bool = pred_t if pred_t.dtype == torch.bool else pred_t > self.threshold
        keep = torch.ones_like(target_t) if mask is None else as_mask(mask, target_t)
        intersection = pred_bool & target_t & keep
        union = (pred_bool | target_t) & keep
        self.add(_per_image_sum(intersection), _per_image_sum(union))


def _threshold_key(threshold: float) -> str:
    return f"bad_{threshold:g}"


class DisparityMetrics:
    """EPE, bad-N for several N and D1 together, with one ``update``.

    Args:
        bad_thresholds: the N of bad-N (px).
        max_disparity: if set, only pixels with ``target < max_disparity`` are scored (e.g. the
            evaluation protocol's :data:`~evidential_fusion.contract.EVALUATION_MAX_DISPARITY`).

    ``compute()`` returns a flat dict: ``epe``, ``bad_<N>``, ``d1`` (pooled) and the same names with
    ``_per_image``, plus ``num_pixels`` and ``num_images``.
    """

    def __init__(self, bad_thresholds: Sequence[float] = (1.0, 2.0, 3.0), max_disparity: float | None = None) -> None:
        self.max_disparity = max_disparity
        self.metrics: dict[str, RatioAccumulator] = {"epe": EndPointError()}
        for threshold in bad_thresholds:
            self.metrics[_threshold_key(threshold)] = BadPixelRate(threshold)
        self.metrics["d1"] = D1Error()

    def reset(self) -> None:
        for metric in self.metrics.values():
            metric.reset()

    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None) -> None:
        target_t = as_batch(target, "target")
        keep = evaluation_mask(target_t, mask)
        if self.max_disparity is not None:
            keep = keep & (target_t < self.max_disparity)
        for metric in self.metrics.values():
            metric.update(pred, target_t, keep)

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name, metric in self.metrics.items():
            result = metric.compute()
            out[name] = result.pooled
            out[f"{name}_per_image"] = result.per_image
        epe = self.metrics["epe"].compute()
        out["num_pixels"], out["num_images"] = epe.count, epe.num_images
        return out


def _single(metric: RatioAccumulator, reduction: str, *args) -> float:
    if reduction not in ("pooled", "per_image"):
        raise ValueError(f"reduction must be 'pooled' or 'per_image', got {reduction!r}")
    metric.update(*args)
    result = metric.compute()
    return result.pooled if reduction == "pooled" else result.per_image


def end_point_error(pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None,
                    reduction: str = "pooled") -> float:
    """EPE of one batch (see :class:`EndPointError`)."""
    return _single(EndPointError(), reduction, pred, target, mask)


def bad_pixel_rate(pred: ArrayLike, target: ArrayLike, threshold: float, mask: ArrayLike | None = None,
                   reduction: str = "pooled") -> float:
    """bad-``threshold`` of one batch (see :class:`BadPixelRate`)."""
    return _single(BadPixelRate(threshold), reduction, pred, target, mask)


def d1_error(pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None, reduction: str = "pooled") -> float:
    """KITTI D1 of one batch (see :class:`D1Error`)."""
    return _single(D1Error(), reduction, pred, target, mask)


def occlusion_mask_iou(pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None, threshold: float = 0.5,
                  reduction: str = "pooled") -> float:
    """IoU of the predicted and true occlusion masks of one batch (see :class:`OcclusionMaskIoU`)."""
    return _single(OcclusionMaskIoU(threshold), reduction, pred, target, mask)
