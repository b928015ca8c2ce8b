"""ELFNet as a composition: official parity on the fixtures, batch invariance, checkpoints, errors."""

from __future__ import annotations

import json

import pytest
import torch
from parity import assert_matches, load_fixture, mismatch, reference_outputs

from evidential_fusion import StereoInputError
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion_backbones.elfnet import (
    build_elfnet,
    load_official_checkpoint,
    normalize_images,
    official_outputs,
    official_state_dict,
    save_official_checkpoint,
)
from evidential_fusion_backbones.elfnet.reference_weights import MANIFEST_PATH

OFFICIAL_KEYS = (
    "disp_pred", "occ_pred", "disp_pred_low_res", "occ_pred_low_res", "la", "alpha", "beta",
    "disp_pcw", "la_pcw", "alpha_pcw", "beta_pcw",
    "disp_combine", "la_combine", "alpha_combine", "beta_combine", "aleatoric", "epistemic",
)
GT_KEYS = ("gt_response", "gt_response_occ_left", "gt_response_occ_right")


class Opaque:
    """Any object whose unpickling needs this module's code."""


@pytest.fixture(scope="module")
def elfnet():
    torch.manual_seed(0)
    return build_elfnet(reference_seed=0).eval()


def _targets(fixture: dict) -> dict:
    inputs = fixture["inputs"]
    return {"disp": inputs["disp"], "occ_mask": inputs["occ_mask"], "occ_mask_right": inputs["occ_mask_right"]}


@pytest.mark.slow  # 7 s each: official parity of the full ELFNet
@pytest.mark.parametrize("case", ["A", "B"])
@pytest.mark.usefixtures("kernel_mode")  # on the fused C kernels and on their PyTorch forms
def test_official_outputs_with_and_without_ground_truth(elfnet, case):
    fixture = load_fixture(case)
    left, right = fixture["inputs"]["left"], fixture["inputs"]["right"]
    assert torch.equal(normalize_images(fixture["raw"]["left_u8"]), left)
    with torch.no_grad():
        with_gt = official_outputs(elfnet(left, right, **_targets(fixture)))
        without_gt = official_outputs(elfnet(left, right))
    assert_matches(with_gt, reference_outputs(fixture, with_gt=True), OFFICIAL_KEYS + GT_KEYS)
    assert_matches(without_gt, reference_outputs(fixture, with_gt=False), OFFICIAL_KEYS)
    assert not any(k in without_gt for k in GT_KEYS)


@pytest.mark.slow  # 14 s: the full ELFNet on a batch and on each sample
def test_each_sample_of_a_batch_gets_its_batch_of_one_result(elfnet):
    fixture = load_fixture("A")
    left, right = fixture["inputs"]["left"], fixture["inputs"]["right"]
    other_left, other_right = left.flip(-1).flip(-2), right.flip(-1).flip(-2)  # same size, other content
    with torch.no_grad():
        batch = official_outputs(elfnet(torch.cat([left, other_left]), torch.cat([right, other_right])))
        alone = official_outputs(elfnet(other_left, other_right))
    reference = reference_outputs(fixture, with_gt=False)
    problems = {}
    for key in OFFICIAL_KEYS:
        for index, ref in ((0, reference[key]), (1, alone[key])):
            problem = mismatch(batch[key][index : index + 1], ref)
            if problem:
                problems[f"{key}[{index}]"] = problem
    assert not problems, problems


def test_official_layout_round_trip_matches_the_manifest(elfnet, tmp_path):
    manifest = {e["key"]: tuple(e["shape"]) for e in json.loads(MANIFEST_PATH.read_text())}
    official = official_state_dict(elfnet)
    assert {k.removeprefix("module."): tuple(v.shape) for k, v in official.items()} == manifest
    assert all(k.startswith("module.") for k in official)
    path = save_official_checkpoint(elfnet, tmp_path / "elfnet.tar", epoch=3)
    fresh = build_elfnet()
    report = load_official_checkpoint(fresh, path)
    assert report.ok and report.matched == len(manifest)
    for (key, a), b in zip(elfnet.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), key


def test_an_official_tar_loads_on_the_one_path_through_its_checkpoint_filter(elfnet, tmp_path):
    """``create_model("elfnet", checkpoint_path=...)`` maps the official layout with the filter the zoo
    registers (issue 25 item 2): ``module.`` prefixes and the old weight-norm names, no loader of its own."""
    from evidential_fusion import create_model
    from evidential_fusion_backbones.elfnet.checkpoint import checkpoint_filter_fn

    path = save_official_checkpoint(elfnet, tmp_path / "elfnet.tar", epoch=3)
    official = official_state_dict(elfnet)
    assert any(key.endswith("weight_g") for key in official) and all(key.startswith("module.") for key in official)
    mapped = checkpoint_filter_fn(official, build_elfnet())
    assert mapped.keys() == elfnet.state_dict().keys()
    loaded = create_model("elfnet", checkpoint_path=str(path))
    assert loaded.model_name == "elfnet"
    for key, value in elfnet.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    torch.save({"state_dict": {"module.conv.weight": torch.zeros(3, 3)}}, tmp_path / "other.tar")
    with pytest.raises(CheckpointError, match=r"other\.tar': it is not a checkpoint of this model") as refused:
        create_model("elfnet", checkpoint_path=str(tmp_path / "other.tar"))
    assert "\n" not in str(refused.value)


def test_wrong_and_unsafe_checkpoints_are_refused(elfnet, tmp_path):
    with pytest.raises(CheckpointError, match="not a checkpoint of this model"):
        load_official_checkpoint(elfnet, {"state_dict": {"module.conv.weight": torch.zeros(3, 3)}})
    partial = official_state_dict(elfnet)
    partial.pop("module.sttr.regression_head.phi")
    partial["module.pcwnet.classif0.2.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=r"1 missing.*phi.*other shapes.*classif0\.2\.weight"):
        load_official_checkpoint(elfnet, {"state_dict": partial})
    path = tmp_path / "pickled.tar"
    torch.save({"state_dict": official_state_dict(elfnet), "args": Opaque()}, path)
    with pytest.raises(CheckpointError, match=r"code objects: .*Opaque .*which would run code"):
        load_official_checkpoint(elfnet, path)


@pytest.mark.slow  # 6 s: the full ELFNet on each bad input
def test_bad_inputs_get_clear_errors(elfnet):
    good = torch.zeros(1, 3, 128, 160)
    with pytest.raises(StereoInputError, match="differ in shape"):
        elfnet(good, torch.zeros(1, 3, 128, 176))
    small = elfnet(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 64))  # below STTR's minimum: padded, cropped
    assert small.disparity.shape == (1, 64, 64) and torch.isfinite(small.fused.beta).all()
    with pytest.raises(StereoInputError, match="NaN/Inf"):
        elfnet(good, torch.full_like(good, float("inf")))


@pytest.mark.slow  # 35 s on the AMD kind (bf16 autocast): the official configuration's forward
@pytest.mark.parametrize("autocast", [False, True])
def test_random_initialisation_gives_finite_outputs(autocast):
    """fp32 with the official configuration; bf16 autocast with ELFNet-lite (the same layer types and
    code paths: on a CPU without native bf16 the full model takes minutes there)."""
    from evidential_fusion_backbones.elfnet.lite import build_elfnet_lite

    torch.manual_seed(3)
    model = (build_elfnet_lite() if autocast else build_elfnet()).eval()
    left, right = torch.randn(1, 3, 128, 144), torch.randn(1, 3, 128, 144)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        outputs = official_outputs(model(left, right))
    bad = [k for k, v in outputs.items() if not torch.isfinite(v.float()).all()]
    assert not bad, bad
