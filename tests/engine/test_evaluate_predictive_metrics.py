"""The evaluator's ``predictive_metrics`` switch (the demo turns it off) and the per-image NLL and
coverage error it derives from the interval calibration's sums, against the public metric functions."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion, NIGHead, StudentTPredictive
from evidential_fusion.calibration import QuantileRecalibration
from evidential_fusion.engine.evaluate import EvaluationConfig, Evaluator, GroundTruth, Prediction
from evidential_fusion.metrics import calibration as calibration_metrics
from evidential_fusion.metrics import central_coverage, coverage_error, predictive_nll

PREDICTIVE_KEYS = ("nll", "calibration_error", "coverage_0.9", "coverage_error", "width_0.9", "raw/nll",
                   "raw/coverage_error", "raw/width_0.9")


def _case(seed: int = 0) -> tuple[GroundTruth, NIG, QuantileRecalibration]:
    g = torch.Generator().manual_seed(seed)
    shape = (3, 9, 11)
    nig = NIG(torch.rand(shape, generator=g) * 20 + 1, torch.rand(shape, generator=g) * 2 + 0.1,
              torch.rand(shape, generator=g) * 6 + 1.2, torch.rand(shape, generator=g) * 3 + 0.1)
    target = (nig.delta + 3 * torch.randn(shape, generator=g)).float()
    scored = torch.rand(shape, generator=g) > 0.2
    scored[2] = False  # an image without scored pixels
    recalibration = QuantileRecalibration(torch.tensor([0.0, 0.1, 0.5, 0.8, 1.0], dtype=torch.float64),
                                          torch.tensor([0.0, 0.25, 0.5, 0.7, 1.0], dtype=torch.float64))
    return GroundTruth(target, scored, None, None, ["a", "b", "c"]), nig, recalibration


def _evaluate(predictive: bool, recalibrated: bool = True):
    truth, nig, recalibration = _case()
    evaluator = Evaluator(EvaluationConfig(max_disparity=None, predictive_metrics=predictive))
    prediction = Prediction(nig.delta, nig, recalibration=recalibration if recalibrated else None)
    evaluator.update(truth, {"fused": prediction})
    return evaluator.compute(), truth, nig, recalibration


def test_without_predictive_metrics_the_other_numbers_are_unchanged_and_the_predictive_keys_absent():
    full, _, _, _ = _evaluate(True)
    lean, _, _, _ = _evaluate(False)
    for reduction in ("pooled", "per_image_mean"):
        on, off = full.summary["fused"][reduction], lean.summary["fused"][reduction]
        assert all(key in on for key in PREDICTIVE_KEYS) and not any(key in off for key in PREDICTIVE_KEYS)
        assert set(off) < set(on)
        for key, value in off.items():
            assert value == on[key] or (math.isnan(value) and math.isnan(on[key])), key
    assert lean.summary["fused"]["reliability"] == {} and full.summary["fused"]["reliability"]
    assert lean.correlations == full.correlations
    for entry_on, entry_off in zip(full.per_image, lean.per_image):
        record_on, record_off = entry_on["outputs"]["fused"], entry_off["outputs"]["fused"]
        assert not any(key in record_off for key in PREDICTIVE_KEYS)
        assert record_off == {key: value for key, value in record_on.items() if key in record_off}
    assert "—" in lean.table() and "| NLL" in lean.table()  # the columns stay, their cells are empty


@pytest.mark.parametrize("recalibrated", [True, False])
def test_per_image_nll_and_coverage_error_match_the_metric_functions(recalibrated):
    result, truth, nig, recalibration = _evaluate(True, recalibrated)
    levels = EvaluationConfig().interval_levels
    r = recalibration if recalibrated else None
    for b, entry in enumerate(result.per_image):
        record = entry["outputs"]["fused"]
        mask = truth.scored[b]
        if not bool(mask.any()):
            assert math.isnan(record["nll"]) and math.isnan(record["coverage_error"])
            continue
        image = nig[b].map(lambda f: f.double())
        assert record["nll"] == pytest.approx(predictive_nll(image, truth.disparity[b], mask, r), rel=1e-12)
        expected = coverage_error(central_coverage(image, truth.disparity[b], mask, levels, r), levels)
        assert record["coverage_error"] == pytest.approx(expected, rel=1e-12, abs=1e-15)
        if recalibrated:
            assert record["raw/nll"] == pytest.approx(predictive_nll(image, truth.disparity[b], mask), rel=1e-12)
            raw = coverage_error(central_coverage(image, truth.disparity[b], mask, levels), levels)
            assert record["raw/coverage_error"] == pytest.approx(raw, rel=1e-12, abs=1e-15)
        else:
            assert "raw/nll" not in record


class _TinyBranch(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.head = NIGHead(6, num_layers=0)

    def forward(self, left, right, **kwargs):
        return BranchOutput(self.head(torch.cat([left, right], 1)))


def test_the_demo_command_computes_no_student_t_cdf_or_quantile(monkeypatch, tmp_path, capsys):
    from evidential_fusion.tool import models
    from evidential_fusion_backbones.elfnet import cli

    def refuse(*args, **kwargs):
        raise AssertionError("the demo's table shows no predictive metric; none should be computed")

    torch.manual_seed(0)
    model = EvidentialFusion({"pcwnet": _TinyBranch(), "sttr": _TinyBranch()})
    monkeypatch.setattr(models, "load_model", lambda *args, **kwargs: model)
    monkeypatch.setattr(StudentTPredictive, "cdf", refuse)
    monkeypatch.setattr(StudentTPredictive, "icdf", refuse)
    monkeypatch.setattr(calibration_metrics, "standard_t_icdf", refuse)
    assert cli.main(["demo", "-o", str(tmp_path / "demo.png"), "--device", "cpu", "--no-memory-check"]) == 0
    out = capsys.readouterr().out
    assert "| fused" in out and "AUSE al." in out and "model forward" in out


def test_without_rank_correlations_only_the_spearman_keys_go_and_image_records_match_the_metric_function():
    from evidential_fusion.metrics import sparsification

    truth, nig, _ = _case(3)
    summaries = []
    for ranks in (True, False):
        evaluator = Evaluator(EvaluationConfig(max_disparity=None, rank_correlations=ranks))
        evaluator.update(truth, {"fused": Prediction(nig.delta, nig)})
        summaries.append(evaluator.compute())
    full, lean = summaries
    for reduction in ("pooled", "per_image_mean"):
        on, off = full.summary["fused"][reduction], lean.summary["fused"][reduction]
        assert {"aleatoric/spearman", "epistemic/spearman"} <= set(on)
        assert set(on) - set(off) == {"aleatoric/spearman", "epistemic/spearman"}
        assert all(value == on[key] or (math.isnan(value) and math.isnan(on[key])) for key, value in off.items())
    error = (nig.delta.double() - truth.disparity.double()).abs()
    for b, entry in enumerate(lean.per_image[:2]):  # the third image has no scored pixel
        record = entry["outputs"]["fused"]
        expected = sparsification(error[b], nig.epistemic[b].double(), truth.scored[b])
        assert record["epistemic/ause"] == expected.ause and record["epistemic/aurg"] == expected.aurg
    assert math.isnan(lean.per_image[2]["outputs"]["fused"]["aleatoric/ause"])
