"""Evaluate an evidential stereo model on a dataset: disparity and uncertainty metrics of every branch
and of the fused output, per image and over the whole set, written as JSON, Markdown and plots.

    from evidential_fusion.engine.evaluate import evaluate
    result = evaluate(model, dataset)                 # any dataset of StereoSample with ground truth
    result.write("eval/")                             # metrics.json, metrics.md, sparsification and correlation plots
    print(result.to_markdown())

What is scored (the conventions of :mod:`evidential_fusion.metrics`; rates are printed in %):

* **Pixels.** A pixel is scored when its ground truth is valid and ``0 < d < max_disparity`` (by default
  the model contract's ``evaluation_max_disparity``, the evaluation protocol's bound
  :data:`~evidential_fusion.contract.EVALUATION_MAX_DISPARITY` unless its card narrows it; ``d > 0`` as in
  the official evaluation code of Lou et al.), optionally also not occluded (``exclude_occluded``).
  Every metric of one image uses the same pixels.
* **EPE** = mean |δ − d|. **D1-1px** = share of pixels with error > 1 px (the official code's
  "px error" at threshold 1, the paper's first benchmark column). **D1-3px** = KITTI D1: error > 3 px and
  > 5 % of d. **3px Err** = share with error > 3 px (the paper's Middlebury column).
* **Occlusion IoU** (branches whose output has an ``occlusion`` probability,
  :attr:`~evidential_fusion.compose.BranchOutput.occlusion`, on samples with an occlusion mask): IoU of
  ``occlusion > 0.5`` with the true occluded pixels, over the pixels whose status is known (valid
  ground truth or marked occluded).
* **Uncertainty** (outputs with a NIG), for the aleatoric β/(α−1) and epistemic β/(γ(α−1)) maps
  against the error |δ − d|: AUSE, AURG (20 removal fractions, px), Pearson and Spearman correlation;
  and of the Student-t predictive: NLL and the coverage of its central 50/90/95 % intervals.
* **Calibration** (:mod:`evidential_fusion.metrics.calibration`): coverage of the central intervals at
  10, 20, …, 90, 95 %, their mean absolute coverage error (``coverage_error``, a fraction; printed in
  percentage points) and mean width (``width_<p>``, px). When the model carries a calibration
  (``FusionOutput.calibration``, :mod:`evidential_fusion.calibration`), NLL, coverage and width are
  those of the recalibrated predictive, and the same numbers of the raw Student-t are reported under
  ``raw/…`` (``raw/nll``, ``raw/coverage_error``, ``raw/coverage_<p>``, ``raw/width_<p>``); the pooled
  reliability curves of both are ``summary[output]["reliability"]``. Calibration never changes the
  NIG, so every other metric (EPE, AUSE, correlations…) is the raw model's.
* **Reductions.** ``pooled``: all scored pixels of all images together (pooled AUSE needs every
  pixel in memory; turn it off with ``pooled_sparsification=False``); ``per_image_mean``: the mean of
  the per-image values. ``image_level`` correlations: across images, of each image's mean
  uncertainty against its EPE (the paper's Figure 3c/d analysis).

The model sees only the two images, normalised as its input contract says (ground truth is not passed
to it unless ``ground_truth_to_model``: some official code lets the true occlusion mask change its
prediction; then it gets what its contract's ``ground_truth_inputs`` maps).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion.contract import EVALUATION_MAX_DISPARITY, contract_of, ground_truth_inputs, partial_fusions
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.metrics import (
    DEFAULT_COVERAGE_LEVELS,
    DEFAULT_INTERVAL_LEVELS,
    DEFAULT_NUM_BINS,
    CorrelationMatrix,
    DisparityMetrics,
    IntervalCalibration,
    OcclusionMaskIoU,
    Sparsification,
    UncertaintyMetrics,
    bad_pixel_rate,
    coverage_error,
    d1_error,
    end_point_error,
    occlusion_mask_iou,
    pearson_correlation,
)
from evidential_fusion.nig import NIG

from .evaluation_layout import CORRELATION_VARIABLES, UNCERTAINTIES
from .evaluation_report import (  # noqa: F401  (public names re-exported)
    CALIBRATION_COLUMNS,
    PER_IMAGE_COLUMNS,
    TABLE_COLUMNS,
    Column,
    EvaluationResult,
    markdown_table,
)
from .memory import check_inference_memory
from .predict import ImagePreprocess, Log, resolve_device, small_input_note
from .progress import ProgressDisplay


class NoGroundTruthError(ValueError):
    """An evaluation in which no pixel of any sample has valid ground truth."""


FUSED = "fused"


@dataclass(frozen=True)
class EvaluationConfig:
    """How pixels are chosen and metrics computed (see the module docstring).

    Attributes:
        max_disparity: score only ``d < max_disparity`` (None: no upper bound; :func:`evaluate` without
            a config takes the model contract's ``evaluation_max_disparity``).
        exclude_occluded: also leave out pixels the sample marks occluded.
        num_bins: sparsification removal fractions.
        coverage_levels: central predictive interval levels whose coverage is reported.
        interval_levels: the levels of the calibration metrics and the reliability diagram.
        occlusion_threshold: an occlusion probability (:attr:`~evidential_fusion.compose.BranchOutput.occlusion`)
            above it counts as occluded.
        pooled_sparsification: compute the pooled AUSE/AURG (keeps every scored pixel on the CPU).
        predictive_metrics: score the Student-t predictive (NLL, coverage, calibration and coverage
            error, interval widths, reliability curves). Off, those keys are absent (tables show
            "—"); the demo turns it off, since its table shows none of them.
        rank_correlations: also the Spearman correlations of each uncertainty with the error (two
            sorts of every scored pixel per map). Off, the ``spearman`` keys are absent; the demo
            turns it off too.
        ground_truth_to_model: pass the ground truth the model's input contract declares
            (``ground_truth_inputs``, keyword → field of the sample) to the model, as some official
            evaluations do (a branch's prediction may then depend on the truth); a model that
            declares none is refused.
        batch_size: samples per forward pass (consecutive samples of one size only).
    """

    max_disparity: float | None = EVALUATION_MAX_DISPARITY
    exclude_occluded: bool = False
    num_bins: int = DEFAULT_NUM_BINS
    coverage_levels: tuple[float, ...] = DEFAULT_COVERAGE_LEVELS
    interval_levels: tuple[float, ...] = DEFAULT_INTERVAL_LEVELS
    occlusion_threshold: float = 0.5
    pooled_sparsification: bool = True
    predictive_metrics: bool = True
    rank_correlations: bool = True
    ground_truth_to_model: bool = False
    batch_size: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "coverage_levels", tuple(float(c) for c in self.coverage_levels))
        object.__setattr__(self, "interval_levels", tuple(float(c) for c in self.interval_levels))
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.max_disparity is not None and not self.max_disparity > 0:
            raise ValueError(f"max_disparity must be > 0 or None, got {self.max_disparity}")


# ----------------------------------------------------------------------------- inputs of the evaluator
@dataclass(frozen=True)
class Prediction:
    """One output to score for a batch: disparity (B, H, W), optionally its NIG (fields (B, H, W)), an
    occlusion probability (B, H, W) and the PIT map that recalibrates its predictive
    (``recalibration``, e.g. a :class:`~evidential_fusion.calibration.QuantileRecalibration`)."""

    disparity: Tensor
    nig: NIG | None = None
    occlusion: Tensor | None = None
    recalibration: Any = None


def predictions_from_output(output: Any, fused_name: str = FUSED) -> dict[str, Prediction]:
    """Every branch of a :class:`~evidential_fusion.compose.FusionOutput` (with its ``occlusion``
    probability when it has one) and the fused NIG, as :class:`Prediction` s named by branch and ``fused_name``; when
    the output carries a calibration each gets its PIT map."""
    calibration = getattr(output, "calibration", None)

    def recalibration(name: str) -> Any:
        return calibration.map_for(name) if calibration is not None else None

    predictions: dict[str, Prediction] = {}
    for name, branch in output.branches.items():
        predictions[name] = Prediction(branch.nig.delta, branch.nig, branch.occlusion, recalibration(name))
    predictions[fused_name] = Prediction(output.fused.delta, output.fused, recalibration=recalibration("fused"))
    return predictions


def partial_fusion_predictions(model: Any, output: Any) -> dict[str, Prediction]:
    """The fusions of some of the branches that a composition declares in ``partial_fusions``
    (``{output name: (branch names, label)}``, e.g. the learnt branches without a classical one), from
    the branches' raw NIGs of ``output`` with the model's own ⊕; none when it declares none."""
    predictions = {}
    for name, (parts, _) in partial_fusions(model).items():
        nig = model.fusion([output.branches[part].nig for part in parts])
        predictions[name] = Prediction(nig.delta, nig)
    return predictions


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of a batch, on the CPU: ``disparity`` (B, H, W) float32; ``scored`` (B, H, W) bool,
    the pixels every metric uses; ``occlusion`` and ``known`` (B, H, W) bool or None, the true occlusion
    and the pixels whose occlusion status is known; ``names`` one per image."""

    disparity: Tensor
    scored: Tensor
    occlusion: Tensor | None
    known: Tensor | None
    names: list[str]

    @classmethod
    def from_samples(cls, samples: Sequence[StereoSample], config: EvaluationConfig,
                     names: Sequence[str] | None = None) -> GroundTruth:
        missing = [i for i, s in enumerate(samples) if s.disparity is None]
        if missing:
            raise ValueError(f"evaluation needs ground-truth disparity; sample(s) {missing} of the batch have none "
                             "(use prediction instead)")
        disparity = torch.from_numpy(np.stack([s.disparity for s in samples])).float()
        valid = torch.from_numpy(np.stack([s.valid for s in samples]))
        scored = valid & (disparity > 0)
        if config.max_disparity is not None:
            scored &= disparity < config.max_disparity
        occlusion = known = None
        if all(s.occlusion is not None for s in samples):
            occlusion = torch.from_numpy(np.stack([s.occlusion for s in samples]))
            known = valid | occlusion
            if config.exclude_occluded:
                scored &= ~occlusion
        if names is None:
            names = [str(s.meta.get("name", i)) for i, s in enumerate(samples)]
        return cls(disparity, scored, occlusion, known, list(names))


# ----------------------------------------------------------------------------- streaming pieces
def _image_level_matrix(rows: Sequence[Sequence[float]]) -> np.ndarray:
    """Pearson matrix across images of per-image (EPE, mean aleatoric, mean epistemic)."""
    values = torch.tensor(rows, dtype=torch.float64).reshape(-1, len(CORRELATION_VARIABLES))
    k = values.shape[1]
    matrix = np.full((k, k), np.nan)
    for i in range(k):
        for j in range(k):
            matrix[i, j] = pearson_correlation(values[:, i], values[:, j]) if values.shape[0] >= 2 else math.nan
    return matrix


class SourceMetrics:
    """Streaming metrics of one output (a branch, the fused NIG or a reference method)."""

    def __init__(self, config: EvaluationConfig, name: str = "output") -> None:
        self.config = config
        self.name = name
        self.disparity = DisparityMetrics(bad_thresholds=(1.0, 3.0))
        self.occlusion = OcclusionMaskIoU(config.occlusion_threshold)
        self.uncertainty = UncertaintyMetrics(UNCERTAINTIES, num_bins=config.num_bins,
                                              keep_pixels=config.pooled_sparsification,
                                              coverage_levels=config.coverage_levels,
                                              rank_correlations=config.rank_correlations)
        self.pixel_correlation = CorrelationMatrix(len(CORRELATION_VARIABLES))
        self.intervals = IntervalCalibration(config.interval_levels)
        self.raw_intervals = IntervalCalibration(config.interval_levels)
        self.image_means: list[tuple[float, float, float]] = []
        self.has_uncertainty = False
        self.has_raw = False
        self.has_occlusion = False

    def update(self, prediction: Prediction, truth: GroundTruth) -> list[dict[str, float]]:
        """Score one batch; returns the per-image records."""
        disparity = prediction.disparity.detach().float().cpu()
        target, scored = truth.disparity, truth.scored
        if disparity.shape != target.shape:
            raise ValueError(f"prediction of shape {tuple(disparity.shape)} for ground truth {tuple(target.shape)}")
        self.disparity.update(disparity, target, scored)
        records = [self._disparity_record(disparity[b], target[b], scored[b]) for b in range(target.shape[0])]
        if prediction.occlusion is not None and truth.occlusion is not None:
            self.has_occlusion = True
            occ = prediction.occlusion.detach().float().cpu()
            self.occlusion.update(occ, truth.occlusion, truth.known)
            for b, record in enumerate(records):
                record["occ_iou"] = occlusion_mask_iou(occ[b], truth.occlusion[b], truth.known[b],
                                                  self.config.occlusion_threshold)
        if prediction.nig is not None:
            self.has_uncertainty = True
            nig = prediction.nig.detach().map(lambda f: f.double().cpu())
            error = (nig.delta - target.double()).abs()
            maps = {"aleatoric": nig.aleatoric, "epistemic": nig.epistemic}
            for kind, values in maps.items():
                bad = int((~torch.isfinite(values) & scored).sum())
                if bad:
                    raise ValueError(f"output {self.name!r} has a non-finite {kind} uncertainty at {bad} scored "
                                     f"pixel(s) of {truth.names}; its NIG needs alpha > 1 and gamma > 0 (a head "
                                     "with min_evidence > 0 guarantees it)")
            recalibration = prediction.recalibration
            if self.config.predictive_metrics:
                curves, sums = self._update_predictive(nig, target, scored, recalibration)
            else:  # the sparsification and correlations alone: no Student-t CDF, quantile or density
                sums = {}
                curves = {kind: metric.update(error, maps[kind], scored)
                          for kind, metric in self.uncertainty.sparsification.items()}
            for b, record in enumerate(records):
                self._uncertainty_record(record, error[b], {k: v[b] for k, v in maps.items()}, scored[b],
                                         {kind: curves[kind][b] for kind in UNCERTAINTIES})
                for prefix, batch_sums in sums.items():
                    self._calibration_record(record, prefix, batch_sums, b)
        return records

    def _update_predictive(self, nig: NIG, target: Tensor, scored: Tensor,
                           recalibration: Any) -> tuple[dict[str, list[Sparsification | None]],
                                                        dict[str, dict[str, Tensor]]]:
        """The streaming uncertainty metrics with the predictive's, and the interval calibration (raw
        too, under ``raw/``); returns each image's sparsification by uncertainty and the interval
        calibration's per-image sums by record prefix."""
        curves = self.uncertainty.update(nig, target, scored, recalibration)
        sums = {"": self.intervals.update(nig, target, scored, recalibration)}
        if recalibration is not None:
            self.has_raw = True
            sums["raw/"] = self.raw_intervals.update(nig, target, scored)
        return curves, sums

    def _calibration_record(self, record: dict[str, float], prefix: str, sums: Mapping[str, Tensor], b: int) -> None:
        """Image ``b``'s NLL and coverage error (``prefix`` ``""`` or ``"raw/"``) from the per-image sums
        of :meth:`IntervalCalibration.update`; NaN for an image without scored pixels."""
        count = float(sums["count"][b])
        nll = float(sums["nll"][b]) / count if count else math.nan
        if not prefix:
            record["nll"] = nll
        levels = self.config.interval_levels
        record[f"{prefix}coverage_error"] = coverage_error(sums["covered"][b] / count, levels) if count else math.nan
        if prefix:
            record[f"{prefix}nll"] = nll

    def _disparity_record(self, pred: Tensor, target: Tensor, scored: Tensor) -> dict[str, float]:
        return {
            "epe": end_point_error(pred, target, scored),
            "bad_1": bad_pixel_rate(pred, target, 1.0, scored),
            "d1": d1_error(pred, target, scored),
            "bad_3": bad_pixel_rate(pred, target, 3.0, scored),
            "num_pixels": int(scored.sum()),
        }

    def _uncertainty_record(self, record: dict[str, float], error: Tensor, maps: Mapping[str, Tensor],
                            scored: Tensor, curves: Mapping[str, Sparsification | None]) -> None:
        """Image values of AUSE/AURG (``curves``: the streaming metrics' own result for this image,
        None where it has no scored pixel), Pearson r and mean uncertainty."""
        count = int(scored.sum())
        means = [float(error[scored].mean()) if count else math.nan]
        for kind in UNCERTAINTIES:
            values = maps[kind]
            image = curves[kind]
            scored_any = image is not None
            record[f"{kind}/ause"] = image.ause if scored_any else math.nan
            record[f"{kind}/aurg"] = image.aurg if scored_any else math.nan
            record[f"{kind}/pearson"] = pearson_correlation(values, error, scored)
            record[f"mean_{kind}"] = float(values[scored].mean()) if count else math.nan
            means.append(record[f"mean_{kind}"])
        if count:
            self.image_means.append((means[0], means[1], means[2]))
            stacked = torch.stack([error[scored], maps["aleatoric"][scored], maps["epistemic"][scored]], dim=1)
            self.pixel_correlation.update(stacked)

    def summary(self) -> dict[str, Any]:
        """``pooled``, ``per_image_mean`` and ``image_level`` flat dicts, plus ``sparsification`` curves."""
        disparity = self.disparity.compute()
        pooled: dict[str, Any] = {k: disparity[k] for k in ("epe", "bad_1", "d1", "bad_3")}
        per_image: dict[str, Any] = {k: disparity[f"{k}_per_image"] for k in ("epe", "bad_1", "d1", "bad_3")}
        pooled["num_pixels"], pooled["num_images"] = disparity["num_pixels"], disparity["num_images"]
        image_level: dict[str, Any] = {}
        curves: dict[str, Any] = {}
        if self.has_occlusion:
            iou = self.occlusion.compute()
            pooled["occ_iou"], per_image["occ_iou"] = iou.pooled, iou.per_image
        if self.has_uncertainty:
            values = self.uncertainty.compute()
            for kind in UNCERTAINTIES:
                for metric in ("ause", "aurg"):
                    pooled[f"{kind}/{metric}"] = values.get(f"{kind}/{metric}_pooled", math.nan)
                    per_image[f"{kind}/{metric}"] = values[f"{kind}/{metric}_per_image"]
                pooled[f"{kind}/pearson"] = values[f"{kind}/pearson_pooled"]
                per_image[f"{kind}/pearson"] = values[f"{kind}/pearson_per_image"]
                if self.config.rank_correlations:
                    pooled[f"{kind}/spearman"] = values.get(f"{kind}/spearman_pooled", math.nan)
                    per_image[f"{kind}/spearman"] = values[f"{kind}/spearman_per_image"]
                image_level[f"{kind}/pearson"] = values[f"{kind}/pearson_image_level"]
                curves[kind] = self._curves(values, kind)
            reliability = self._predictive_summary(values, pooled, per_image) if self.config.predictive_metrics else {}
        else:
            reliability = {}
        return {"pooled": pooled, "per_image_mean": per_image, "image_level": image_level, "sparsification": curves,
                "reliability": reliability}

    def _predictive_summary(self, values: Mapping[str, Any], pooled: dict[str, Any],
                            per_image: dict[str, Any]) -> dict[str, Any]:
        """Add NLL, calibration error and coverage (from ``values``, the uncertainty metrics) and the
        interval calibration to the flat dicts; return the pooled reliability curves."""
        for key in ("nll", "calibration_error", *(f"coverage_{c:g}" for c in self.config.coverage_levels)):
            pooled[key], per_image[key] = values[f"{key}_pooled"], values[f"{key}_per_image"]
        return self._calibration_summary(pooled, per_image)

    def _calibration_summary(self, pooled: dict[str, Any], per_image: dict[str, Any]) -> dict[str, Any]:
        """Add the calibration metrics (and their ``raw/`` twins) to the flat dicts; return the pooled
        reliability curves."""
        levels = self.config.interval_levels
        reliability: dict[str, Any] = {"levels": list(levels)}
        sources = [("", self.intervals)] + ([("raw/", self.raw_intervals)] if self.has_raw else [])
        for prefix, metric in sources:
            values = metric.compute()
            pooled[f"{prefix}coverage_error"] = values["coverage_error_pooled"]
            per_image[f"{prefix}coverage_error"] = values["coverage_error_per_image"]
            for j, level in enumerate(levels):
                pooled[f"{prefix}width_{level:g}"] = values["width_pooled"][j]
                per_image[f"{prefix}width_{level:g}"] = values["width_per_image"][j]
                if prefix:
                    pooled[f"{prefix}coverage_{level:g}"] = values["coverage_pooled"][j]
                    per_image[f"{prefix}coverage_{level:g}"] = values["coverage_per_image"][j]
            if prefix:
                pooled[f"{prefix}nll"], per_image[f"{prefix}nll"] = values["nll_pooled"], values["nll_per_image"]
            suffix = "_raw" if prefix else ""
            reliability[f"coverage{suffix}"] = values["coverage_pooled"]
            reliability[f"width{suffix}"] = values["width_pooled"]
        return reliability

    def _curves(self, values: Mapping[str, Any], kind: str) -> dict[str, Any]:
        reduction = "pooled" if f"{kind}/curve_pooled" in values else "per_image"
        curve = values.get(f"{kind}/curve_{reduction}")
        oracle = values.get(f"{kind}/oracle_{reduction}")
        return {"reduction": reduction, "fractions": values[f"{kind}/fractions"], "curve": curve, "oracle": oracle}

    def correlations(self) -> dict[str, Any]:
        """3×3 Pearson matrices of (EPE, aleatoric, epistemic): over pixels and across images."""
        return {"variables": list(CORRELATION_VARIABLES), "pixel": self.pixel_correlation.compute().tolist(),
                "image": _image_level_matrix(self.image_means).tolist(), "num_images": len(self.image_means)}


# ----------------------------------------------------------------------------- the evaluator
class Evaluator:
    """Accumulates any number of named outputs over batches; :meth:`compute` gives the result.

    Args:
        config: an :class:`EvaluationConfig`.
        labels: display names of outputs (e.g. ``{"local": "local branch"}``); default their names.
    """

    def __init__(self, config: EvaluationConfig | None = None, labels: Mapping[str, str] | None = None) -> None:
        self.config = config or EvaluationConfig()
        self.labels = dict(labels or {})
        self.sources: dict[str, SourceMetrics] = {}
        self.images: list[dict[str, Any]] = []
        self._by_name: dict[str, dict[str, Any]] = {}

    def ground_truth(self, samples: Sequence[StereoSample], names: Sequence[str] | None = None) -> GroundTruth:
        return GroundTruth.from_samples(samples, self.config, names)

    def update(self, truth: GroundTruth, predictions: Mapping[str, Prediction],
               seconds: float | None = None) -> None:
        """Score every prediction of one batch against ``truth`` (outputs may be added in later calls
        for the same images, e.g. a reference method: records are merged by image name)."""
        for name, prediction in predictions.items():
            if name not in self.sources:
                self.sources[name] = SourceMetrics(self.config, name)
            source = self.sources[name]
            for image_name, record in zip(truth.names, source.update(prediction, truth)):
                entry = self._by_name.get(image_name)
                if entry is None:
                    entry = {"image": image_name, "outputs": {}}
                    self._by_name[image_name] = entry
                    self.images.append(entry)
                entry["outputs"][name] = record
        if seconds is not None:
            for image_name in truth.names:
                self._by_name[image_name]["model_seconds"] = seconds / len(truth.names)

    def compute(self, dataset_name: str = "dataset") -> EvaluationResult:
        summaries = {name: source.summary() for name, source in self.sources.items()}
        return EvaluationResult(
            dataset=dataset_name,
            config=asdict(self.config),
            outputs=list(self.sources),
            labels={name: self.labels.get(name, name) for name in self.sources},
            summary=summaries,
            correlations={n: s.correlations() for n, s in self.sources.items() if s.has_uncertainty},
            per_image=[dict(entry) for entry in self.images],
        )


def _batches(dataset: Any, batch_size: int) -> Any:
    """Consecutive samples of one size, at most ``batch_size`` together: lists of (index, sample)."""
    batch: list[tuple[int, StereoSample]] = []
    for index in range(len(dataset)):
        sample = dataset[index]
        if not isinstance(sample, StereoSample):
            raise TypeError(f"item {index} of the dataset is a {type(sample).__name__}, not a StereoSample")
        if batch and (len(batch) == batch_size or sample.left.shape != batch[0][1].left.shape):
            yield batch
            batch = []
        batch.append((index, sample))
    if batch:
        yield batch


def _unique_name(name: str, index: int, seen: set[str]) -> str:
    """``name``, or ``name#index`` when an earlier sample had the same name (records are keyed by name)."""
    unique = name if name not in seen else f"{name}#{index}"
    seen.add(unique)
    return unique


def _stacked_field(samples: Sequence[StereoSample], name: str) -> Tensor | None:
    """The field ``name`` of every sample stacked (B, H, W), or None where a sample lacks it."""
    values = [getattr(sample, name) for sample in samples]
    if any(value is None for value in values):
        return None
    return torch.from_numpy(np.stack(values))


def _as_uint8(images: np.ndarray) -> np.ndarray:
    return images if images.dtype == np.uint8 else np.rint(np.clip(images, 0, 255)).astype(np.uint8)


def evaluate(
    model: nn.Module,
    dataset: Any,
    config: EvaluationConfig | None = None,
    *,
    preprocess: ImagePreprocess | None = None,
    device: str | torch.device | None = "auto",
    labels: Mapping[str, str] | None = None,
    dataset_name: str | None = None,
    extra_outputs: Mapping[str, Callable[[StereoSample], np.ndarray]] | None = None,
    log: Log | None = print,
    progress: bool = True,
    memory_check: bool = True,
) -> EvaluationResult:
    """Run ``model`` on every sample of ``dataset`` and score each branch and the fused output.

    Args:
        model: an :class:`~evidential_fusion.compose.EvidentialFusion` (or any module whose output has
            ``.fused`` and ``.branches`` like :class:`~evidential_fusion.compose.FusionOutput`).
        dataset: ``len`` and ``[i]`` giving :class:`StereoSample` with ground truth.
        config: how pixels are chosen (default: :class:`EvaluationConfig` with the model contract's
            ``evaluation_max_disparity``).
        preprocess: (B, H, W, 3) uint8 → (B, 3, H, W) network input (default: the model contract's
            normalisation, :meth:`~evidential_fusion.contract.InputContract.preprocess`).
        device: ``"auto"``, ``"cpu"``, ``"cuda"``...
        labels: display names of the outputs.
        extra_outputs: reference methods without uncertainty, name → ``fn(sample) -> (H, W) disparity``
            (e.g. OpenCV SGBM), scored on the same pixels.
        log: notices and, off a terminal, one line per image (None: silent).
        progress: a live bar on a terminal (stderr).
        memory_check: refuse a sample whose estimated peak memory exceeds the free memory
            (:class:`~.memory.MemoryBudgetError`).

    Raises:
        NoGroundTruthError: no sample has a single valid ground-truth pixel.
    """
    contract = contract_of(model)
    config = config or EvaluationConfig(max_disparity=contract.evaluation_max_disparity)
    preprocess = preprocess or contract.preprocess
    keywords = ground_truth_inputs(model)
    if config.ground_truth_to_model and not keywords:
        raise ValueError("ground_truth_to_model: the model declares no ground truth it takes (its input contract's "
                         "ground_truth_inputs, keyword -> field, is empty)")
    torch_device = resolve_device(device)
    model = model.to(torch_device).eval()
    evaluator = Evaluator(config, labels)
    seen: set[str] = set()
    total = len(dataset)
    done = scored_pixels = 0
    noted: set[tuple[int, int]] = set()
    bar = ProgressDisplay(total, desc="evaluate", unit="image", keys=("fused EPE",), enabled=progress,
                          plain_lines=False)
    for batch in _batches(dataset, config.batch_size):
        samples = [sample for _, sample in batch]
        names = [_unique_name(str(s.meta.get("name", f"{i:05d}")), i, seen) for i, s in batch]
        size = (samples[0].height, samples[0].width)
        if memory_check:
            check_inference_memory(model, *size, batch=len(samples), device=torch_device, what=f"sample {names[0]!r}")
        note = small_input_note(model, *size)
        if note and size not in noted and log is not None:
            noted.add(size)
            log(note)
        truth = evaluator.ground_truth(samples, names)
        scored_pixels += int(truth.scored.sum())
        left = preprocess(_as_uint8(np.stack([s.left for s in samples]))).to(torch_device)
        right = preprocess(_as_uint8(np.stack([s.right for s in samples]))).to(torch_device)
        kwargs: dict[str, Tensor] = {}
        if config.ground_truth_to_model:
            kwargs = {keyword: field.to(torch_device) for keyword, name in keywords.items()
                      if (field := _stacked_field(samples, name)) is not None}
        if torch_device.type == "cuda":
            torch.cuda.synchronize(torch_device)
        started = time.perf_counter()
        with torch.inference_mode():
            output = model(left, right, **kwargs)
        if torch_device.type == "cuda":
            torch.cuda.synchronize(torch_device)
        seconds = time.perf_counter() - started
        evaluator.update(truth, predictions_from_output(output) | partial_fusion_predictions(model, output), seconds)
        if extra_outputs:
            references = {
                name: Prediction(torch.from_numpy(np.stack([np.asarray(fn(s), dtype=np.float32) for s in samples])))
                for name, fn in extra_outputs.items()
            }
            evaluator.update(truth, references)
        done += len(batch)
        fused_epe = evaluator.images[-1]["outputs"].get(FUSED, {}).get("epe", math.nan)
        bar.update(done, {"fused EPE": fused_epe})
        if log is not None and bar.mode != "bar":
            log(f"[{done}/{total}] {names[-1]}: model {seconds / len(batch):.2f} s/image, fused EPE {fused_epe:.3f} px")
    bar.close()
    if scored_pixels == 0:
        raise NoGroundTruthError(f"no sample of {dataset_name or 'the dataset'} has a valid ground-truth pixel "
                                 "(all NaN, Inf, non-positive or above the maximum disparity); check the "
                                 "ground-truth files and --max-disp")
    if dataset_name is None:
        dataset_name = type(dataset).__name__
    return evaluator.compute(dataset_name)
