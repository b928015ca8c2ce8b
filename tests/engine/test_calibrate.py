"""fit_calibration on a tiny composition of registered branches: one call, coverage on fresh scenes,
and nothing but the probabilities changes (EPE, AUSE, correlations to 1e-6)."""

import pytest
import torch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion, register_backbone, unregister_backbone
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset
from evidential_fusion.engine.calibrate import collect_calibration_pixels, fit_calibration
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


def test_fit_calibration_is_one_call_and_holds_on_fresh_scenes(tiny_composition):
    model = tiny_composition
    calibration = fit_calibration(model, SyntheticStereoDataset(24, SCENE, seed=11), device="cpu", log=None)
    assert calibration.outputs == ("near", "far", "fused")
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
