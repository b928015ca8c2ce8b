"""The shipped models' input contracts (issue 25 item 1): every model of the package has one that resolves,
round-trips through JSON and keeps what the commands did before cards (the bit-exact ImageNet
normalisation, the pixels scored, the training crop, the calibration scenes); the weight sets' cards give
the demo its scale (half size for ELFNet-lite and ELFNet-PSM, so the README's table is unchanged)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from evidential_fusion.contract import (
    DEFAULT_CONTRACT,
    InputContract,
    TrainingAugmentation,
    contract_of,
    merge_contracts,
)
from evidential_fusion.data import load_sample
from evidential_fusion.scenes import SyntheticScenes
from evidential_fusion.tool import demo
from evidential_fusion.zoo import create_model, list_models, model_card

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "case_B.pt"
#: What every command fed every shipped model before cards: the bit-exact ImageNet normalisation.
BEFORE = {"mean": (0.485, 0.456, 0.406), "std": (0.229, 0.224, 0.225)}
#: Checked by tests/backbones/test_timm_gwc.py in the timm venv (``check_shipped_contract``), where timm is.
NEEDS_TIMM = ("timm_gwc",)


def shipped_models() -> list[str]:
    """Every model and backbone the package registers (the optional timm one needs timm)."""
    names = [name for name in list_models() if not name.startswith("doc_")]
    assert {"elfnet", "elfnet_lite", "elfnet_psm", "elfnet_psm_sgbm", "psmnet", "pcwnet", "sttr", "sgbm"} <= set(names)
    return [name for name in names if name not in NEEDS_TIMM]


@pytest.mark.parametrize("name", shipped_models())
def test_every_shipped_model_has_a_contract_that_round_trips_and_normalises_as_before(name):
    check_shipped_contract(create_model(name))


def check_shipped_contract(model: torch.nn.Module) -> None:
    """The contract of a shipped model: complete, JSON round-trip, and what every command fed it before."""
    contract = contract_of(model)
    assert all(value is not None for key, value in vars(contract).items() if key != "inference_bytes_per_pixel")
    text = json.dumps(contract.to_json())
    assert InputContract.from_json(json.loads(text)) == contract
    fixture = torch.load(FIXTURE, weights_only=True)
    for side in ("left", "right"):  # the official model input, as every command fed it before
        assert torch.equal(contract.preprocess(fixture["raw"][f"{side}_u8"]), fixture["inputs"][side])
    assert (contract.mean, contract.std) == (BEFORE["mean"], BEFORE["std"])
    assert contract.evaluation_max_disparity == 192  # the pixels every model was scored on
    assert contract.augmentation == TrainingAugmentation("flip_shift_colour", (360, 640))  # the crop they trained at
    assert contract.calibration_scenes == SyntheticScenes(64, 2104, (250, 370), (1.0, 44.0))  # what calibrate used


def test_every_weight_set_card_is_json_and_the_shipped_ranges_give_the_demo_its_scale():
    full = load_sample("motorcycle")
    largest = demo.largest_disparity(full)
    assert 59 < largest < 61  # the pair's disparities: 7–60 px
    for name in list_models(pretrained=True):
        card = model_card(name)
        assert InputContract.from_json(json.loads(json.dumps(card.to_json()))) == card
    scales = {name: demo.demo_scale(merge_contracts(model_card(name), DEFAULT_CONTRACT), largest)
              for name in ("elfnet_psm.photo", "elfnet_lite.synthetic", "psmnet.kitti2015")}
    assert scales == {"elfnet_psm.photo": 0.5, "elfnet_lite.synthetic": 0.5, "psmnet.kitti2015": 1.0}
    assert model_card("elfnet_psm.photo").max_disparity == 33
    assert model_card("elfnet_lite.synthetic").max_disparity == 48


@pytest.mark.slow  # builds and loads every shipped weight set (ELFNet-PSM, PSMNet's public weights, ...)
def test_every_shipped_weight_set_resolves_its_card_over_its_model():
    for name in list_models(pretrained=True):
        model = create_model(name)
        contract = contract_of(model)
        assert merge_contracts(model_card(name), contract) == contract, name  # the card's fields win
        assert InputContract.from_json(json.loads(json.dumps(contract.to_json()))) == contract, name
        assert (contract.mean, contract.std) == (BEFORE["mean"], BEFORE["std"]), name
    assert demo.scale_for(create_model("elfnet_psm.photo")) == demo.scale_for(create_model("elfnet_lite.synthetic"))


def test_the_default_weights_card_names_the_scenes_its_shipped_calibration_was_fitted_on():
    from evidential_fusion.scenes import PhotoScenes
    from evidential_fusion_backbones.elfnet.zoo import PSM_PHOTO_MODEL

    recorded = dict(torch.load(PSM_PHOTO_MODEL, weights_only=True)["metadata"]["calibration"]["data"])
    assert recorded.pop("dataset") == "PhotoStereoDataset"
    recorded["size"] = tuple(recorded["size"])
    assert model_card("elfnet_psm.photo").calibration_scenes == PhotoScenes(**recorded)
