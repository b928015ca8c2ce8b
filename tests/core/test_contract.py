"""Input contracts (issue 25 item 1): where a model's card comes from (the weight set's over the model
entry's over the module's own over the defaults), that it survives a model file and a training checkpoint,
and that the tool and the engine read their defaults from it: the normalisation a user's network declares,
the demo's scale, the evaluated pixels and the calibration scenes. The shipped models' cards are
``tests/backbones/test_model_cards.py``."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pytest
import torch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion
from evidential_fusion.contract import (
    DEFAULT_CONTRACT,
    InputContract,
    TrainingAugmentation,
    contract_of,
    ground_truth_inputs,
    min_input_size,
)
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset, load_sample, write_rgb
from evidential_fusion.data.normalize import normalize_images
from evidential_fusion.data.transforms import AUGMENTATIONS, flip_shift_colour_augmentation
from evidential_fusion.engine.evaluate import evaluate
from evidential_fusion.model_file import load_model_file, save_model
from evidential_fusion.registry import register_backbone, unregister_backbone
from evidential_fusion.scenes import PhotoScenes, SyntheticScenes
from evidential_fusion.tool import demo
from evidential_fusion.tool import main as tool
from evidential_fusion.zoo import (
    WeightSet,
    create_model,
    model_card,
    register_model,
    register_weights,
    unregister_model,
)


class Recorder(nn.Module):
    """A branch that keeps every left image it is given and predicts a NIG from it (1×1 head)."""

    seen: ClassVar[list[torch.Tensor]] = []

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.head = nn.Conv2d(6, 4, 1)
        self.width = width

    def forward(self, left: torch.Tensor, right: torch.Tensor, **kwargs: torch.Tensor) -> BranchOutput:
        Recorder.seen.append(left.detach().clone())
        raw = self.head(torch.cat([left, right], 1))
        soft = nn.functional.softplus(raw[:, 1:])
        return BranchOutput(NIG(4 + raw[:, 0], soft[:, 0] + 0.1, 1.1 + soft[:, 1], soft[:, 2] + 0.1))


class RawNet(Recorder):
    """A user's network that wants 0–1 RGB (mean 0, std 1), a minimum size, and one ground-truth input."""

    input_contract = InputContract(mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), min_input_size=(8, 8),
                                   ground_truth_inputs={"truth": "disparity"})


@pytest.fixture
def carded():
    """``doc_carded`` with a card on its entry, on its weight set ``w`` and on its module's class."""

    class Declaring(Recorder):
        input_contract = InputContract(max_disparity=100, evaluation_max_disparity=90, min_input_size=(4, 4),
                                       mean=(0.1, 0.2, 0.3))

    register_model("doc_carded", lambda width=4: Declaring(width),
                   contract=InputContract(max_disparity=80, evaluation_max_disparity=70))
    register_weights("doc_carded", WeightSet("w", source="code", kind="generated", licence="MIT", trained_on="nothing",
                                             load=lambda model: None, contract=InputContract(max_disparity=60)))
    yield "doc_carded"
    unregister_model("doc_carded")


@pytest.fixture
def raw_net():
    Recorder.seen.clear()
    register_backbone("raw_net", lambda width=4: RawNet(width))
    yield "raw_net"
    unregister_backbone("raw_net")
    Recorder.seen.clear()


def test_each_field_comes_from_the_weight_set_then_the_entry_then_the_module_then_the_defaults(carded):
    card = create_model("doc_carded.w").model_contract
    assert card.max_disparity == 60  # the weight set's
    assert card.evaluation_max_disparity == 70  # the entry's (the weight set says nothing of it)
    assert card.mean == (0.1, 0.2, 0.3) and card.min_input_size == (4, 4)  # the module's own
    assert card.std == DEFAULT_CONTRACT.std and card.calibration_scenes == DEFAULT_CONTRACT.calibration_scenes
    untagged = create_model("doc_carded").model_contract
    assert untagged.max_disparity == 80 and untagged.evaluation_max_disparity == 70  # no weight set: the entry's
    assert model_card("doc_carded.w") == InputContract(max_disparity=60, evaluation_max_disparity=70)  # nothing built
    assert contract_of(nn.Identity()) == DEFAULT_CONTRACT  # a module that declares nothing


def test_a_contract_is_checked_when_declared():
    with pytest.raises(ValueError, match="std must be > 0"):
        InputContract(std=(0.2, 0.0, 0.2))
    with pytest.raises(ValueError, match="not a batch field"):
        InputContract(ground_truth_inputs={"disp": "disp"})
    with pytest.raises(ValueError, match="min_input_size"):
        InputContract(min_input_size=(0, 4))
    with pytest.raises(ValueError, match="no entries colour"):
        InputContract.from_json({"colour": "blue"})
    bad = nn.Identity()
    bad.input_contract = {"mean": (0, 0, 0)}
    with pytest.raises(TypeError, match="must be an InputContract"):
        contract_of(bad)
    with pytest.raises(ValueError, match="no training augmentation named 'blur'"):
        TrainingAugmentation("blur").build()


def test_the_demo_scale_rule():
    largest = demo.largest_disparity(load_sample("motorcycle"))
    rule = {range_: demo.demo_scale(InputContract(max_disparity=range_), largest) for range_ in (192, 48, 33, 25, 8)}
    assert rule == {192: 1.0, 48: 0.5, 33: 0.5, 25: 0.25, 8: 0.25}  # the largest of 1, 1/2, 1/4 that fits


def test_the_contract_survives_a_model_file_and_a_training_checkpoint(carded, tmp_path):
    from evidential_fusion.engine.state import Progress, build_training_state, capture_rng_state, save_training_state

    model = create_model("doc_carded.w", width=3)
    card = model.model_contract
    again, _ = load_model_file(save_model(model, tmp_path / "model.pt", dtype=torch.float32))
    assert again.model_contract == card and again.model_contract.max_disparity == 60  # the weight set's, kept
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    state = build_training_state(model, optimizer, torch.optim.lr_scheduler.StepLR(optimizer, 1), Progress(2, 1, 0),
                                 [capture_rng_state()])
    trained, _ = load_model_file(save_training_state(state, tmp_path / "step_00000002.pt"))
    assert trained.model_contract == card
    payload = torch.load(tmp_path / "model.pt", weights_only=True)
    del payload["contract"]  # a file written before contracts: the zoo's card (no tag recorded) and the module's
    torch.save(payload, tmp_path / "old.pt")
    old, _ = load_model_file(tmp_path / "old.pt")
    assert old.model_contract.max_disparity == 80 and old.model_contract.mean == (0.1, 0.2, 0.3)


def test_a_users_network_runs_with_its_own_normalisation_in_predict_evaluate_and_train(raw_net, tmp_path,
                                                                                       monkeypatch):
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (6, 10, 3), dtype=np.uint8) for _ in range(2)]
    for name, image in zip(("left.png", "right.png"), images):
        write_rgb(tmp_path / name, image)
    assert tool(["predict", "left.png", "right.png", "-o", "out", "--model", raw_net, "--device", "cpu"]) == 0
    received = Recorder.seen[-1]
    assert received.shape == (1, 3, 8, 10)  # padded to the minimum size it declares
    expected = normalize_images(images[0], (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert torch.equal(received[..., :6, :], expected)  # its normalisation, bit for bit: raw 0–255 over 255
    torch.testing.assert_close(received[..., :6, :], torch.from_numpy(images[0]).permute(2, 0, 1)[None] / 255.0)

    Recorder.seen.clear()
    dataset = SyntheticStereoDataset(1, SyntheticSceneConfig(height=16, width=24, disparity_range=(1.0, 4.0)), seed=3)
    evaluate(_as_tool_runs(raw_net), dataset, device="cpu", log=None, progress=False, memory_check=False)
    sample = dataset[0]
    assert torch.equal(Recorder.seen[-1], normalize_images(sample.left, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)))

    Recorder.seen.clear()
    assert tool(["train", "--model", raw_net, "--dataset", "synthetic", "--num-samples", "1", "--synthetic-size",
                 "16x24", "--synthetic-disparity", "1", "4", "--output-dir", "run", "--max-steps", "1",
                 "--device", "cpu"]) == 0
    assert float(Recorder.seen[0].min()) >= 0 and float(Recorder.seen[0].max()) <= 1  # 0–1 RGB, augmented
    assert ground_truth_inputs(_as_tool_runs(raw_net)) == {"truth": "disparity"}


def _as_tool_runs(name: str) -> EvidentialFusion:
    """The model as the tool runs it: the zoo's, as its one-branch composition (its card carried along)."""
    from evidential_fusion.compose import as_composition

    return as_composition(create_model(name))


def test_evaluate_and_calibrate_take_their_defaults_from_the_contract(raw_net, tmp_path, monkeypatch):
    scenes = SyntheticScenes(num_scenes=2, seed=5, size=(16, 24), disparity=(1.0, 6.0))
    card = InputContract(evaluation_max_disparity=3.0, calibration_scenes=scenes)
    register_model("doc_bounded", lambda: RawNet(), contract=card)
    try:
        dataset = SyntheticStereoDataset(2, SyntheticSceneConfig(height=16, width=24, disparity_range=(1.0, 6.0)),
                                         seed=1)
        model = _as_tool_runs("doc_bounded")
        result = evaluate(model, dataset, device="cpu", log=None, progress=False, memory_check=False)
        assert result.config["max_disparity"] == 3.0
        scored = sum(int((s.valid & (s.disparity > 0) & (s.disparity < 3.0)).sum()) for s in dataset)
        assert result.summary["fused"]["pooled"]["num_pixels"] == scored

        monkeypatch.chdir(tmp_path)
        assert tool(["calibrate", "--model", "doc_bounded", "-o", "calibrated.pt", "--device", "cpu"]) == 0
        _, metadata = load_model_file(tmp_path / "calibrated.pt")
        record = metadata["calibration"]
        assert record["data"] == scenes.describe() and record["max_disparity"] == 3.0  # the card's scenes and bound
        assert tool(["calibrate", "--model", "doc_bounded", "-o", "seeded.pt", "--device", "cpu", "--seed", "9"]) == 0
        assert load_model_file(tmp_path / "seeded.pt")[1]["calibration"]["data"]["seed"] == 9  # an option wins
    finally:
        unregister_model("doc_bounded")


def test_calibration_scenes_of_photographs_keep_their_kind_under_options():
    import argparse

    from evidential_fusion.engine.calibrate import add_synthetic_calibration_arguments, scenes_from_arguments

    parser = add_synthetic_calibration_arguments(argparse.ArgumentParser(), None)
    photo = PhotoScenes(4, 2, (32, 40), 8.0, "train")
    assert scenes_from_arguments(parser.parse_args(["--num-scenes", "3"]), photo) == PhotoScenes(3, 2, (32, 40), 8.0)
    assert scenes_from_arguments(parser.parse_args(["--disparity", "1", "5"]), photo) == SyntheticScenes(
        4, 2, (32, 40), (1.0, 5.0))


def test_the_augmentation_is_a_name_of_the_registry_and_builds_the_recipe():
    assert DEFAULT_CONTRACT.augmentation.name in AUGMENTATIONS and DEFAULT_CONTRACT.augmentation.crop is None
    image = np.random.default_rng(0).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    from evidential_fusion.data import StereoSample

    sample = StereoSample(image, image, np.full((40, 60), 2.0, np.float32), np.ones((40, 60), bool))
    built = TrainingAugmentation("flip_shift_colour", (24, 32)).build()(sample, 7)
    direct = flip_shift_colour_augmentation((24, 32))(sample, 7)
    assert np.array_equal(built.left, direct.left) and built.left.shape == (24, 32, 3)


def test_a_branch_occlusion_map_is_a_typed_field_the_tree_and_the_crop_keep():
    import torch.utils._pytree as pytree

    ones = torch.ones(1, 2, 3)
    nig = NIG(ones, ones, 2 * ones, ones)
    with_map, without = BranchOutput(nig, {}, occlusion=torch.zeros(1, 2, 3)), BranchOutput(nig)
    assert len(pytree.tree_leaves(with_map)) == 5 and len(pytree.tree_leaves(without)) == 4  # no None leaf
    doubled = pytree.tree_map(lambda t: 2 * t, with_map)
    assert isinstance(doubled, BranchOutput) and doubled.occlusion is not None
    assert pytree.tree_map(lambda t: t, without).occlusion is None

    class Occluding(nn.Module):
        min_input_size = (6, 6)

        def forward(self, left, right, **_):
            fields = torch.ones_like(left[:, 0])
            return BranchOutput(NIG(fields, fields, 2 * fields, fields), occlusion=left[:, 0].sigmoid())

    model = EvidentialFusion({"o": Occluding()})
    assert min_input_size(model) == (6, 6)
    out = model(torch.rand(1, 3, 4, 5), torch.rand(1, 3, 4, 5))
    assert out["o"].occlusion.shape == (1, 4, 5)  # padded to 6x6 for the branch, cropped back with the NIG
