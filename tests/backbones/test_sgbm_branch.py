"""The classical branch: OpenCV SGBM with an evidence head over its own cues (backbones/sgbm), its
registration, and the three-branch ELFNet-PSM + SGBM's second stage and partial fusion."""

from __future__ import annotations

import doctest

import cv2
import numpy as np
import pytest
import torch

from evidential_fusion import create_backbone, list_backbones
from evidential_fusion.baselines import sgbm_disparity, sgbm_matches
from evidential_fusion.contract import DEFAULT_CONTRACT
from evidential_fusion_backbones import sgbm as sgbm_package
from evidential_fusion_backbones.sgbm import CUE_NAMES, SGBMBranch, branch, cues, matching_cues
from evidential_fusion_backbones.sgbm.cues import box_mean, gradient_magnitude

normalize_images = DEFAULT_CONTRACT.preprocess  # the branch's own (ImageNet) normalisation, which it undoes


def textured_pair(height: int = 48, width: int = 96, shift: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    right = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (3, 3), 0)
    return np.roll(right, shift, axis=1), right


@pytest.mark.parametrize("module", [sgbm_package, branch, cues], ids=lambda m: m.__name__)
def test_the_examples_run(module):
    assert doctest.testmod(module).failed == 0


def test_box_mean_averages_the_pixels_of_the_window_inside_the_image():
    maps = torch.rand(1, 1, 7, 9, dtype=torch.float64)
    got = box_mean(maps, 5)[0, 0]
    expected = torch.empty(7, 9, dtype=torch.float64)
    for y in range(7):
        for x in range(9):
            expected[y, x] = maps[0, 0, max(0, y - 2) : y + 3, max(0, x - 2) : x + 3].mean()
    torch.testing.assert_close(got, expected)


def test_the_gradient_is_opencvs_sobel_with_replicated_edges():
    gray = np.random.default_rng(1).uniform(0, 255, (20, 30)).astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, borderType=cv2.BORDER_REPLICATE)
    got = gradient_magnitude(torch.from_numpy(gray)[None, None])[0, 0].numpy()
    np.testing.assert_allclose(got, np.sqrt(gx * gx + gy * gy), rtol=1e-5, atol=1e-3)


def test_the_cues_mark_rejected_matches_and_scale_the_disparity():
    matches = torch.full((1, 10, 12), 8.0)
    matches[0, 4:6, 4:6] = float("nan")
    got = matching_cues(matches, torch.nan_to_num(matches, 8.0), torch.zeros(1, 10, 12), 32.0)
    assert got.shape == (1, len(CUE_NAMES), 10, 12)
    assert got[0, 0].sum() == 4 and got[0, 0, 4, 4] == 1
    assert got[0, 1, 5, 5] == pytest.approx(4 / 49) and got[0, 1, 0, 11] == 0
    torch.testing.assert_close(got[0, -1], torch.full((10, 12), 0.25))
    assert torch.equal(got[0, 3], torch.zeros(10, 12)) and torch.equal(got[0, 4], torch.zeros(10, 12))


def test_the_branch_disparity_is_sgbms_and_its_head_starts_neutral():
    left, right = textured_pair()
    model = SGBMBranch(max_disparity=16).eval()
    with torch.no_grad():
        out = model(normalize_images(left), normalize_images(right))
    np.testing.assert_array_equal(out.nig.delta[0].numpy(), sgbm_disparity(left, right, 16))
    rejected = np.isnan(sgbm_matches(left, right, 16))
    assert torch.equal(out.extras["cues"][0, 0].bool(), torch.from_numpy(rejected))
    for field, value in (("gamma", 1.0), ("alpha", 2.0), ("beta", 1.0)):
        torch.testing.assert_close(getattr(out.nig, field), torch.full_like(out.nig.delta, value), atol=1e-5, rtol=0)


def test_each_sample_of_a_batch_gets_its_own_result_and_pixel_evidence_matches_the_map():
    torch.manual_seed(0)
    model = SGBMBranch(max_disparity=16).eval()
    with torch.no_grad():
        for parameter in model.evidence_head.parameters():
            parameter.normal_(0, 0.3)  # a head that is not constant
        pairs = [textured_pair(seed=s, shift=4 + s) for s in (0, 1)]
        lefts = torch.cat([normalize_images(p[0]) for p in pairs])
        rights = torch.cat([normalize_images(p[1]) for p in pairs])
        both = model(lefts, rights)
        for b, (left, right) in enumerate(pairs):
            alone = model(normalize_images(left), normalize_images(right))
            for field in ("delta", "gamma", "alpha", "beta"):
                torch.testing.assert_close(getattr(both.nig, field)[b], getattr(alone.nig, field)[0])
        rows, cols = torch.tensor([0, 5, 47, 20]), torch.tensor([0, 90, 95, 33])
        at_pixels = model.evidence(both.extras["cues"][:1, :, rows, cols][..., None])
        for got, field in zip(at_pixels, ("gamma", "alpha", "beta")):
            torch.testing.assert_close(got.reshape(-1), getattr(both.nig, field)[0, rows, cols])


def test_the_branch_is_a_registered_backbone_and_trains_only_its_head():
    assert "sgbm" in list_backbones()
    model = create_backbone("sgbm", max_disparity=16)
    assert isinstance(model, SGBMBranch)
    left, right = textured_pair()
    out = model(normalize_images(left), normalize_images(right))
    out.nig.gamma.sum().backward()
    assert all(p.grad is not None for p in model.evidence_head.parameters())
    with pytest.raises(ValueError, match="max_disparity"):
        SGBMBranch(max_disparity=0)


TINY = {"psmnet": {"max_disp": 32}, "sttr": {"hidden_dim": 16, "num_heads": 2, "num_attn_layers": 1,
                                             "cal_num_blocks": 1, "uncertainty_dim": 8},
        "classical": {"max_disparity": 32}}


def test_the_three_branch_stage_trains_every_head_and_its_pixels_match_the_full_maps():
    from evidential_fusion.data.synthetic import SyntheticSceneConfig, synthetic_item
    from evidential_fusion_backbones.elfnet.psm import build_elfnet_psm_sgbm
    from evidential_fusion_backbones.elfnet.psm_fusion_stage import (
        ClassicalStageRecipe,
        _nigs_at_pixels,
        cache_fusion_scenes,
        train_fusion_stage,
    )

    torch.manual_seed(0)
    model = build_elfnet_psm_sgbm(TINY, psmnet_weights=True).eval()
    config = SyntheticSceneConfig(height=60, width=100, disparity_range=(1.0, 20.0))
    stage = ClassicalStageRecipe(scenes=2, pixels_per_scene=400, epochs=2)
    scenes = cache_fusion_scenes(model, lambda index, transform: synthetic_item(config, 0, index, transform), stage,
                                 None, log=lambda _: None)
    with torch.no_grad():  # the stage's SGBM NIG at its pixels is the full model's there
        view = synthetic_item(config, 0, 0, None).to_tensors()
        full = model(view["left"][None], view["right"][None]).branches["classical"].nig
        nigs = _nigs_at_pixels(model, scenes[0], True)
    pixels = scenes[0].local.pixels
    for field in ("delta", "gamma", "alpha", "beta"):
        torch.testing.assert_close(getattr(nigs["classical"], field), getattr(full, field).reshape(-1)[pixels])
    assert set(nigs) == {"psmnet", "sttr", "classical", "fused", "fused_local_global"}
    before = {k: v.clone() for k, v in model.state_dict().items()}
    history = train_fusion_stage(model, scenes, stage, log=lambda _: None)
    assert len(history) == 2 and all(np.isfinite(h["loss"]) for h in history)
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    heads = ("psmnet.evidence_head.", "sttr.uncertainty_head_", "classical.evidence_head.")
    assert all(k.startswith(heads) for k in changed)
    assert all(any(k.startswith(head) for k in changed) for head in heads)


def test_the_demo_scores_the_partial_fusion_the_composition_declares():
    from evidential_fusion.engine.evaluate import partial_fusion_predictions
    from evidential_fusion.tool.models import output_labels
    from evidential_fusion_backbones.elfnet.psm import build_elfnet_psm_sgbm

    torch.manual_seed(0)
    model = build_elfnet_psm_sgbm(TINY).eval()
    left, right = textured_pair(64, 96)
    with torch.no_grad():
        output = model(normalize_images(left), normalize_images(right))
    predictions = partial_fusion_predictions(model, output)
    assert list(predictions) == ["fused_local_global"]
    expected = model.fusion([output.branches["psmnet"].nig, output.branches["sttr"].nig])
    torch.testing.assert_close(predictions["fused_local_global"].disparity, expected.delta)
    labels = output_labels(model, sgbm="OpenCV SGBM")  # the demo's reference: a name of its own
    assert list(labels) == ["psmnet", "sttr", "classical", "fused", "fused_local_global", "sgbm"]
    assert labels["fused_local_global"] == "fused (psmnet ⊕ sttr)"


def test_the_recipe_starts_from_the_two_branch_model_with_photo_heads():
    from evidential_fusion import create_model
    from evidential_fusion_backbones.elfnet import train_psm_sgbm
    from evidential_fusion_backbones.psmnet.checkpoint import load_evidence_head

    start, two = train_psm_sgbm.starting_model(), create_model(train_psm_sgbm.START)
    state = start.state_dict()
    for key, value in two.state_dict().items():
        if key.startswith(("psmnet.psmnet.", "sttr.", "shared.")):
            assert torch.equal(state[key], value), key
    head = type(start.branch("psmnet").evidence_head)()
    load_evidence_head(head, train_psm_sgbm.PHOTO_HEAD)
    for key, value in head.state_dict().items():
        assert torch.equal(state[f"psmnet.evidence_head.{key}"], value), key
    assert float(start.branch("classical").evidence_head.layers[-1].weight.abs().max()) == 0


@pytest.mark.slow  # 30 s: two short stages on photo scenes
def test_the_stage_is_deterministic_and_kept_for_reuse(tmp_path):
    import dataclasses

    from evidential_fusion_backbones.elfnet import train_psm_sgbm

    stage = dataclasses.replace(train_psm_sgbm.STAGE, scenes=1, pixels_per_scene=256, epochs=1)
    heads = []
    for run in ("a", "b"):
        model, record = train_psm_sgbm.train(tmp_path / run, stage, log=lambda _: None)
        heads.append({k: v for k, v in model.state_dict().items() if "head" in k})
        assert record["recipe"] == dataclasses.asdict(stage)
    assert heads[0].keys() == heads[1].keys() and all(torch.equal(heads[0][k], heads[1][k]) for k in heads[0])
    assert any(not torch.equal(heads[0][k], v) for k, v in train_psm_sgbm.starting_model().state_dict().items()
               if k.startswith("classical.evidence_head."))
    reused, _ = train_psm_sgbm.train(tmp_path / "a", stage, log=lambda _: None)  # the kept stage, not a new one
    assert all(torch.equal(reused.state_dict()[k], heads[0][k]) for k in heads[0])
