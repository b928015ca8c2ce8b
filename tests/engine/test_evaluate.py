"""Evaluation of evidential models: every number checked against NumPy/SciPy on the same outputs, the
JSON/Markdown writers, the plots, and the real Motorcycle sample."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch
from scipy import stats
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion
from evidential_fusion.contract import DEFAULT_CONTRACT, InputContract
from evidential_fusion.data import StereoSample, SyntheticSceneConfig, SyntheticStereoDataset, load_sample
from evidential_fusion.data.optional import MissingOptionalDependencyError
from evidential_fusion.engine import evaluate_plots
from evidential_fusion.engine.evaluate import (
    CorrelationMatrix,
    EvaluationConfig,
    Evaluator,
    Prediction,
    evaluate,
    predictions_from_output,
)

SCENE = SyntheticSceneConfig(height=40, width=72, num_objects=(3, 6), disparity_range=(1.0, 24.0),
                             texture_kinds=("value_noise", "stripes", "checker"))


class ImageBranch(nn.Module):
    """A deterministic stand-in for a stereo branch: δ grows with the left image's brightness, the
    evidence falls where left and right differ; optionally an occlusion probability."""

    def __init__(self, base: float, gain: float, occlusion: bool = False) -> None:
        super().__init__()
        self.base, self.gain, self.occlusion = base, gain, occlusion
        self.seen_kwargs: list[set[str]] = []

    def forward(self, left, right, **kwargs):
        self.seen_kwargs.append(set(kwargs))
        brightness = left.mean(1)
        difference = (left - right).abs().mean(1)
        nig = NIG(self.base + self.gain * brightness, 0.2 + torch.sigmoid(brightness), 1.2 + difference,
                  0.3 + difference * abs(self.gain))
        occlusion = torch.sigmoid(4 * difference - 2) if self.occlusion else None
        return BranchOutput(nig, occlusion=occlusion)


def toy_model() -> EvidentialFusion:
    return EvidentialFusion({"near": ImageBranch(10.0, 3.0, occlusion=True), "far": ImageBranch(12.0, -2.0)})


def reference_outputs(model, samples):
    """Run the model sample by sample, exactly as the evaluator feeds it."""
    outputs = []
    with torch.no_grad():
        for sample in samples:
            left, right = (DEFAULT_CONTRACT.preprocess(image[None]) for image in (sample.left, sample.right))
            outputs.append(model(left, right))
    return outputs


def scored_mask(sample, max_disparity=None, exclude_occluded=False):
    mask = sample.valid & (sample.disparity > 0)
    if max_disparity is not None:
        mask &= sample.disparity < max_disparity
    if exclude_occluded:
        mask &= ~sample.occlusion
    return mask


def numpy_sparsification_ause(error, uncertainty, bins=20):
    """AUSE by its definition: sort, drop the most uncertain fraction k/bins, trapezoid over k/bins."""
    def curve(order):
        kept = [len(error) - math.floor(k / bins * len(error)) for k in range(bins)]
        ranked = error[order]
        return np.array([ranked[:n].mean() for n in kept])

    by_unc = curve(np.argsort(uncertainty, kind="stable"))
    oracle = curve(np.argsort(error, kind="stable"))
    diff = by_unc - oracle
    return float(((diff[1:] + diff[:-1]) / 2).sum() / bins)


@pytest.fixture(scope="module")
def synthetic():
    return SyntheticStereoDataset(3, SCENE, seed=5)


@pytest.fixture(scope="module")
def synthetic_result(synthetic):
    return evaluate(toy_model(), synthetic, EvaluationConfig(max_disparity=20.0), device="cpu", log=None)


def test_disparity_metrics_match_numpy_pooled_and_per_image(synthetic, synthetic_result):
    samples = [synthetic[i] for i in range(len(synthetic))]
    outputs = reference_outputs(toy_model(), samples)
    for name in ("near", "far", "fused"):
        errors, per_image = [], []
        for sample, output in zip(samples, outputs):
            pred = (output.fused if name == "fused" else output.branches[name].nig).delta[0].numpy()
            mask = scored_mask(sample, max_disparity=20.0)
            error = np.abs(pred - sample.disparity)[mask]
            target = sample.disparity[mask]
            errors.append((error, target))
            per_image.append(error.mean())
        error = np.concatenate([e for e, _ in errors])
        target = np.concatenate([t for _, t in errors])
        pooled = synthetic_result.summary[name]["pooled"]
        assert pooled["num_pixels"] == error.size
        assert pooled["epe"] == pytest.approx(error.mean(), rel=1e-6)
        assert pooled["bad_1"] == pytest.approx((error > 1).mean(), abs=1e-12)
        assert pooled["bad_3"] == pytest.approx((error > 3).mean(), abs=1e-12)
        assert pooled["d1"] == pytest.approx(((error > 3) & (error > 0.05 * target)).mean(), abs=1e-12)
        mean = synthetic_result.summary[name]["per_image_mean"]
        assert mean["epe"] == pytest.approx(np.mean(per_image), rel=1e-6)
    # pixels at or above max_disparity are left out
    all_valid = sum(int((s.valid & (s.disparity > 0)).sum()) for s in samples)
    assert synthetic_result.summary["fused"]["pooled"]["num_pixels"] < all_valid


def test_uncertainty_metrics_match_scipy(synthetic, synthetic_result):
    samples = [synthetic[i] for i in range(len(synthetic))]
    outputs = reference_outputs(toy_model(), samples)
    nll, covered, errors, aleatoric, per_image_ause = [], [], [], [], []
    for sample, output in zip(samples, outputs):
        nig = output.fused.map(lambda f: f[0].double())
        mask = scored_mask(sample, max_disparity=20.0)
        y = sample.disparity[mask].astype(np.float64)
        delta, gamma, alpha, beta = (f.numpy()[mask] for f in nig.as_tuple())
        scale = np.sqrt(beta * (1 + gamma) / (gamma * alpha))
        nll.append(-stats.t.logpdf(y, df=2 * alpha, loc=delta, scale=scale))
        low, high = stats.t.interval(0.9, df=2 * alpha, loc=delta, scale=scale)
        covered.append((y >= low) & (y <= high))
        error = np.abs(delta - y)
        errors.append(error)
        aleatoric.append(beta / (alpha - 1))
        per_image_ause.append(numpy_sparsification_ause(error, beta / (alpha - 1)))
    pooled = synthetic_result.summary["fused"]["pooled"]
    assert pooled["nll"] == pytest.approx(np.concatenate(nll).mean(), rel=1e-6)
    assert pooled["coverage_0.9"] == pytest.approx(np.concatenate(covered).mean(), abs=1e-9)
    error, unc = np.concatenate(errors), np.concatenate(aleatoric)
    assert pooled["aleatoric/pearson"] == pytest.approx(np.corrcoef(unc, error)[0, 1], rel=1e-6)
    assert pooled["aleatoric/ause"] == pytest.approx(numpy_sparsification_ause(error, unc), rel=1e-5)
    mean = synthetic_result.summary["fused"]["per_image_mean"]
    assert mean["aleatoric/ause"] == pytest.approx(np.mean(per_image_ause), rel=1e-5)
    records = [entry["outputs"]["fused"]["aleatoric/ause"] for entry in synthetic_result.per_image]
    assert records == pytest.approx(per_image_ause, rel=1e-5)


def test_occlusion_iou_only_for_branches_that_predict_it(synthetic, synthetic_result):
    samples = [synthetic[i] for i in range(len(synthetic))]
    outputs = reference_outputs(toy_model(), samples)
    intersection = union = 0
    for sample, output in zip(samples, outputs):
        predicted = output.branches["near"].occlusion[0].numpy() > 0.5
        known = sample.valid | sample.occlusion
        intersection += int((predicted & sample.occlusion & known).sum())
        union += int(((predicted | sample.occlusion) & known).sum())
    assert synthetic_result.summary["near"]["pooled"]["occ_iou"] == pytest.approx(intersection / union)
    assert "occ_iou" not in synthetic_result.summary["far"]["pooled"]
    assert "occ_iou" not in synthetic_result.summary["fused"]["pooled"]


def test_correlation_matrices_match_numpy(synthetic, synthetic_result):
    samples = [synthetic[i] for i in range(len(synthetic))]
    outputs = reference_outputs(toy_model(), samples)
    pixels, image_rows = [], []
    for sample, output in zip(samples, outputs):
        nig = output.fused.map(lambda f: f[0].double())
        mask = scored_mask(sample, max_disparity=20.0)
        columns = [np.abs(nig.delta.numpy() - sample.disparity)[mask], nig.aleatoric.numpy()[mask],
                   nig.epistemic.numpy()[mask]]
        pixels.append(np.stack(columns, axis=1))
        image_rows.append([c.mean() for c in columns])
    result = synthetic_result.correlations["fused"]
    np.testing.assert_allclose(result["pixel"], np.corrcoef(np.concatenate(pixels).T), rtol=1e-6)
    np.testing.assert_allclose(result["image"], np.corrcoef(np.array(image_rows).T), rtol=1e-6)
    assert result["variables"] == ["EPE", "aleatoric", "epistemic"]


def test_streaming_correlation_matrix_is_exact_over_chunks():
    values = np.random.default_rng(0).normal(size=(1000, 3)) @ np.array([[1, 0.5, 0], [0, 1, 0.3], [0, 0, 1]])
    matrix = CorrelationMatrix(3)
    for chunk in np.array_split(values, [1, 7, 400, 401]):
        matrix.update(chunk)
    np.testing.assert_allclose(matrix.compute(), np.corrcoef(values.T), rtol=1e-12)
    assert np.isnan(CorrelationMatrix(2).compute()).all()


def test_exclude_occluded_and_batches_give_the_same_numbers(synthetic):
    config = EvaluationConfig(max_disparity=None, exclude_occluded=True)
    one = evaluate(toy_model(), synthetic, config, device="cpu", log=None)
    batched = evaluate(toy_model(), synthetic, EvaluationConfig(max_disparity=None, exclude_occluded=True,
                                                                batch_size=3), device="cpu", log=None)
    expected = sum(int(scored_mask(synthetic[i], exclude_occluded=True).sum()) for i in range(len(synthetic)))
    assert one.summary["fused"]["pooled"]["num_pixels"] == expected
    for key in ("epe", "d1", "aleatoric/ause", "nll"):
        assert batched.metric("fused", key) == pytest.approx(one.metric("fused", key), rel=1e-9)


def test_ground_truth_reaches_the_model_only_when_asked_and_as_its_contract_maps_it(synthetic):
    model = toy_model()
    model.model_contract = InputContract(ground_truth_inputs={"truth": "disparity", "hidden": "occlusion",
                                                              "hidden_right": "occlusion_right"})
    evaluate(model, synthetic, device="cpu", log=None)
    assert model.near.seen_kwargs and all(not seen for seen in model.near.seen_kwargs)
    model.near.seen_kwargs.clear()
    evaluate(model, synthetic, EvaluationConfig(ground_truth_to_model=True), device="cpu", log=None)
    assert model.near.seen_kwargs[-1] == {"truth", "hidden", "hidden_right"}
    with pytest.raises(ValueError, match="declares no ground truth"):  # nothing declared: nothing to pass
        evaluate(toy_model(), synthetic, EvaluationConfig(ground_truth_to_model=True), device="cpu", log=None)


def test_reference_outputs_without_uncertainty_and_missing_ground_truth(synthetic):
    evaluator = Evaluator(EvaluationConfig(max_disparity=None))
    sample = synthetic[0]
    truth = evaluator.ground_truth([sample], ["a"])
    evaluator.update(truth, {"constant": Prediction(torch.full((1, *sample.disparity.shape), 5.0))})
    result = evaluator.compute()
    mask = scored_mask(sample)
    assert result.metric("constant", "epe") == pytest.approx(np.abs(5.0 - sample.disparity[mask]).mean(), rel=1e-6)
    assert math.isnan(result.metric("constant", "aleatoric/ause"))
    assert "—" in result.table()
    assert result.correlations == {}
    with pytest.raises(ValueError, match="ground-truth disparity"):
        evaluator.ground_truth([StereoSample(left=sample.left, right=sample.right)])


def test_repeated_names_stay_apart_and_infinite_uncertainty_is_refused(synthetic):
    sample = synthetic[0]
    result = evaluate(toy_model(), [sample, sample], device="cpu", log=None)
    assert [entry["image"] for entry in result.per_image] == ["synthetic-5-0", "synthetic-5-0#1"]
    assert result.summary["fused"]["pooled"]["num_images"] == 2
    evaluator = Evaluator()
    truth = evaluator.ground_truth([sample], ["x"])
    shape = (1, *sample.disparity.shape)
    flat = NIG(torch.ones(shape), torch.ones(shape), torch.ones(shape), torch.ones(shape), validate_values=False)
    with pytest.raises(ValueError, match="non-finite aleatoric uncertainty"):
        evaluator.update(truth, {"broken": Prediction(flat.delta, flat)})


def test_writers_produce_strict_json_markdown_and_plots(synthetic_result, tmp_path, capsys, monkeypatch):
    def no_matplotlib(*args, **kwargs):
        raise MissingOptionalDependencyError("needs the optional package 'matplotlib': pip install x[plots]")

    monkeypatch.setattr(evaluate_plots, "import_optional", no_matplotlib)
    files = synthetic_result.write(tmp_path)
    assert "matplotlib is not installed" in capsys.readouterr().out
    data = json.loads(files["json"].read_text())  # strict JSON: NaN would have been written as null
    assert data["outputs"]["fused"]["pooled"]["epe"] == pytest.approx(synthetic_result.metric("fused", "epe"))
    assert len(data["per_image"]) == 3 and set(data["per_image"][0]["outputs"]) == {"near", "far", "fused"}
    markdown = files["markdown"].read_text()
    for header in ("EPE (px)", "D1-1px (%)", "D1-3px (%)", "3px Err (%)", "Occ IoU", "AUSE al.", "Pearson ep."):
        assert header in markdown
    assert markdown.count("| synthetic-5-") == 9  # 3 images × 3 outputs
    expected_plots = {"sparsification_aleatoric", "sparsification_epistemic", "correlation_near", "correlation_far",
                      "correlation_fused"}
    assert expected_plots <= set(files)
    for kind in expected_plots:
        picture = cv2.imread(str(files[kind]))
        assert picture is not None and picture.ndim == 3 and picture.std() > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left behind
    with pytest.raises(MissingOptionalDependencyError, match="plots"):
        evaluate_plots.write_plots(synthetic_result, tmp_path, backend="matplotlib")


def test_heatmap_colours_follow_the_correlation(tmp_path):
    matrix = np.array([[1.0, -1.0], [float("nan"), 0.0]])
    picture = evaluate_plots.draw_heatmap(matrix, ["a", "b"], "t", cell=50)
    left, top = 90, 40
    colour = [tuple(int(c) for c in picture[top + 5 + 50 * i, left + 5 + 50 * j]) for i in range(2) for j in range(2)]
    assert colour[0][0] > colour[0][2]  # +1 is red
    assert colour[1][2] > colour[1][0]  # −1 is blue
    assert colour[2] == (200, 200, 200)  # NaN is grey
    assert colour[3] == (245, 245, 245)  # 0 is white


@pytest.mark.slow  # 6 s on the AMD kind: a model on Motorcycle, with plots
def test_motorcycle_sample_gives_the_table_and_the_plots(tmp_path):
    sample = load_sample("motorcycle")
    result = evaluate(toy_model(), [sample], device="cpu", dataset_name="Motorcycle", log=None)
    files = result.write(tmp_path, backend="opencv", log=None)
    mask = scored_mask(sample, max_disparity=192.0)
    assert result.summary["fused"]["pooled"]["num_pixels"] == int(mask.sum())
    assert result.num_images == 1
    assert "occ_iou" not in result.summary["near"]["pooled"]  # Motorcycle has no occlusion ground truth
    assert files["correlation_fused"].is_file() and files["sparsification_epistemic"].is_file()
    markdown = files["markdown"].read_text()
    assert "# Evaluation on Motorcycle" in markdown and "| fused" in markdown
    # one image: the pixel-level heat map is drawn (the image-level one needs several images)
    assert math.isnan(result.correlations["fused"]["image"][0][1])


def test_predictions_from_output_names_every_branch_and_the_fusion():
    model = toy_model()
    left = torch.zeros(1, 3, 8, 8)
    predictions = predictions_from_output(model(left, left + 0.1))
    assert list(predictions) == ["near", "far", "fused"]
    assert predictions["near"].occlusion is not None and predictions["far"].occlusion is None
