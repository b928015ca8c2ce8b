"""fit_calibration on a tiny composition of registered branches: one call, coverage on fresh scenes,
and nothing but the probabilities changes (EPE, AUSE, correlations to 1e-6)."""

import argparse
import inspect

import pytest
import torch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion, register_backbone, unregister_backbone
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset
from evidential_fusion.engine.calibrate import (
    SyntheticScenes,
    add_synthetic_calibration_arguments,
    collect_calibration_pixels,
    fit_calibration,
    fit_calibration_to_pixels,
    fit_on_synthetic_scenes,
    scenes_from_arguments,
)
from evidential_fusion.engine.evaluate import EvaluationConfig, evaluate

SCENE = SyntheticSceneConfig(height=32, width=64, num_objects=(2, 4), disparity_range=(1.0, 12.0),
                             texture_kinds=("value_noise", "stripes", "checker"))


class TinyMatcher(nn.Module):
    """A tiny stereo branch: mean absolute difference over candidate disparities (5×5 box-filtered),
    softmax of the negative cost, δ its expectation; the NIG's β grows with the spread of that
    distribution, scaled by ``confidence`` (large: overconfident intervals)."""

    def __init__(self, max_disp: int = 16, temperature: float = 0.05, confidence: float = 20.0) -> None:
        super().__init__()
        self.max_disp, self.temperature, self.confidence = max_disp, temperature, confidence

    def forward(self, left, right, **kwargs):
        costs = []
        for d in range(self.max_disp):
            shifted = torch.nn.functional.pad(right[..., : right.shape[-1] - d], (d, 0, 0, 0), mode="replicate")
            costs.append((left - shifted).abs().mean(1))
        cost = torch.nn.functional.avg_pool2d(torch.stack(costs, 1), 5, stride=1, padding=2, count_include_pad=False)
        p = torch.softmax(-cost / self.temperature, dim=1)
        index = torch.arange(self.max_disp, dtype=left.dtype, device=left.device).view(1, -1, 1, 1)
        delta = (p * index).sum(1)
        spread = (p * (index - delta[:, None]) ** 2).sum(1)
        nig = NIG(delta, torch.ones_like(delta), 2.0 + 4 * p.amax(1), (0.05 + spread) / self.confidence)
        return BranchOutput(nig)


@pytest.fixture
def tiny_composition():
    register_backbone("tiny_matcher", TinyMatcher)
    yield EvidentialFusion({"near": "tiny_matcher", "far": {"backbone": "tiny_matcher", "temperature": 0.2,
                                                             "confidence": 50.0}})
    unregister_backbone("tiny_matcher")


@pytest.mark.parametrize("family", ["quantile", "symmetric"])
def test_fit_calibration_is_one_call_and_holds_on_fresh_scenes(tiny_composition, family):
    model = tiny_composition
    calibration = fit_calibration(model, SyntheticStereoDataset(24, SCENE, seed=11), family=family, device="cpu",
                                  log=None)
    assert calibration.outputs == ("near", "far", "fused")
    assert calibration.report["family"] == family
    assert {calibration.map_for(name).family_name for name in calibration.outputs} == {family}
    assert calibration.report["num_images"] == 24 and calibration.report["num_pixels"] == 24 * 32 * 64
    fresh = SyntheticStereoDataset(16, SCENE, seed=12)
    config = EvaluationConfig(max_disparity=192.0)
    raw = evaluate(model, fresh, config, device="cpu", log=None)
    model.calibration = calibration
    calibrated = evaluate(model, fresh, config, device="cpu", log=None)
    for name in ("near", "far", "fused"):
        before, after = raw.summary[name]["pooled"], calibrated.summary[name]["pooled"]
        assert before["coverage_error"] > 0.2  # the stand-ins are badly overconfident
        assert after["coverage_error"] < 0.05 and after["coverage_error"] < before["coverage_error"] / 2
        assert 0.85 <= after["coverage_0.9"] <= 0.95
        assert after["nll"] < before["nll"]
        # the raw numbers are still reported beside the calibrated ones
        assert after["raw/coverage_error"] == pytest.approx(before["coverage_error"], abs=1e-12)
        assert after["raw/nll"] == pytest.approx(before["nll"], abs=1e-9)
        # calibration changes probabilities only: disparity and every ranking metric stay
        for key in ("epe", "d1", "bad_1", "aleatoric/ause", "epistemic/ause", "aleatoric/aurg", "epistemic/aurg",
                    "aleatoric/pearson", "epistemic/spearman"):
            assert after[key] == pytest.approx(before[key], abs=1e-6), key
        assert calibrated.summary[name]["reliability"]["coverage_raw"] == raw.summary[name]["reliability"]["coverage"]


def test_collection_samples_the_same_pixels_for_every_output(tiny_composition):
    data = SyntheticStereoDataset(2, SCENE, seed=13)
    pixels = collect_calibration_pixels(tiny_composition, data, pixels_per_image=100, device="cpu", log=None, seed=4)
    assert pixels.num_pixels == 200 and set(pixels.nigs) == {"near", "far", "fused"}
    with torch.no_grad():
        out = tiny_composition(*(torch.as_tensor(x)[None] for x in (data[0].to_tensors()["left"],
                                                                    data[0].to_tensors()["right"])))
    first = pixels.image == 0
    values = out.fused.delta.reshape(-1)
    # every collected fused δ of image 0 is one of the image's δ at a pixel whose truth is the target
    truth = torch.from_numpy(data[0].disparity).reshape(-1)
    for delta, target in zip(pixels.nigs["fused"].delta[first], pixels.target[first]):
        assert bool(((values - delta).abs() < 1e-5).logical_and((truth - target).abs() < 1e-6).any())


def test_the_three_functions_share_their_keywords_in_one_order():
    def keywords(function) -> list[str]:
        return [n for n, p in inspect.signature(function).parameters.items() if p.kind is p.KEYWORD_ONLY]

    collect, to_pixels, fit = (keywords(f) for f in (collect_calibration_pixels, fit_calibration_to_pixels,
                                                     fit_calibration))
    assert fit[:len(to_pixels)] == to_pixels  # the fit's own keywords first
    assert fit[len(to_pixels):len(to_pixels) + len(collect)] == collect  # then the collection's
    assert fit[len(to_pixels) + len(collect):] == ["describe"]
    for shared in set(collect) & set(fit):
        assert (inspect.signature(collect_calibration_pixels).parameters[shared].default
                == inspect.signature(fit_calibration).parameters[shared].default), shared


def test_fit_on_synthetic_scenes_records_how_it_was_fitted(tiny_composition):
    defaults = SyntheticScenes(3, 21, (32, 64), (1.0, 12.0))
    parser = add_synthetic_calibration_arguments(argparse.ArgumentParser(), defaults, "symmetric")
    args = parser.parse_args(["--num-scenes", "2", "--pixels-per-image", "500"])
    scenes = scenes_from_arguments(args)
    assert scenes == SyntheticScenes(2, 21, (32, 64), (1.0, 12.0)) and args.family == "symmetric"
    calibration, record = fit_on_synthetic_scenes(tiny_composition, scenes, family=args.family,
                                                  pixels_per_image=args.pixels_per_image, command="calibrate x",
                                                  log=None)
    assert record["data"] == {"dataset": "SyntheticStereoDataset", "num_scenes": 2, "seed": 21, "size": [32, 64],
                              "disparity_range": [1.0, 12.0]}
    assert record["num_pixels"] == 1000 and record["num_images"] == 2 and record["family"] == "symmetric"
    assert record["command"] == "calibrate x" and record["torch"] == torch.__version__
    assert calibration.fused.family_name == "symmetric"
    # the scenes are the dataset the record names: a fit on it by hand gives the same maps
    by_hand = fit_calibration(tiny_composition, SyntheticStereoDataset(2, SyntheticSceneConfig(
        height=32, width=64, disparity_range=(1.0, 12.0)), seed=21), family="symmetric", pixels_per_image=500,
        device="cpu", log=None)
    assert torch.equal(by_hand.fused.values, calibration.fused.values)
    with pytest.raises(SystemExit):
        parser.parse_args(["--family", "beta"])
