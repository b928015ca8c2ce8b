"""A run's training checkpoint is a model (issue 25 item 2, the must-show): ``train --model M`` followed
by ``evaluate``, ``predict`` and ``calibrate`` with ``--model run/checkpoints/step_N.pt`` works for M a
zoo name with nothing else, and for M an outside ``module:function`` with only the explicit
``--trust-builder`` (without it the file is refused in one line and the module is never imported)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.contract import DEFAULT_CONTRACT
from evidential_fusion.data.image_io import read_rgb, write_rgb
from evidential_fusion.data.pfm import read_pfm
from evidential_fusion.engine.state import build_training_state, check_training_state
from evidential_fusion.model_file import load_model_file
from evidential_fusion.tool import main as tool

SIZE = "32x48"
TRAIN = ["--dataset", "synthetic", "--num-samples", "2", "--synthetic-size", SIZE, "--synthetic-disparity", "1", "8",
         "--output-dir", "run", "--max-steps", "2", "--device", "cpu"]
CHECKPOINT = "run/checkpoints/step_00000002.pt"
#: An outside builder whose module leaves a marker when it is imported.
OUTSIDE_MODULE = '''
import pathlib

from evidential_fusion import EvidentialFusion

pathlib.Path("IMPORTED").touch()


def build(hidden_channels: int = 8) -> EvidentialFusion:
    return EvidentialFusion({"a": "sgbm", "b": {"backbone": "sgbm", "hidden_channels": hidden_channels}})
'''
OUTSIDE = "trained_outside:build"


@pytest.fixture
def folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A working folder with a small pair and the outside module on ``sys.path``."""
    rng = np.random.default_rng(0)
    for name in ("left.png", "right.png"):
        write_rgb(tmp_path / name, rng.integers(0, 256, (32, 48, 3), dtype=np.uint8))
    (tmp_path / "trained_outside.py").write_text(OUTSIDE_MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("trained_outside", None)


def use_commands(trust: list[str]) -> dict[str, list[str]]:
    """evaluate, predict and calibrate, each with ``--model`` the run's checkpoint."""
    model = ["--model", CHECKPOINT, *trust]
    return {
        "evaluate": ["evaluate", *model, "--dataset", "synthetic", "--num-samples", "2", "--synthetic-size", SIZE,
                     "--synthetic-disparity", "1", "8", "-o", "eval", "--no-plots", "--device", "cpu"],
        "predict": ["predict", "left.png", "right.png", "-o", "pred", *model, "--device", "cpu"],
        "calibrate": ["calibrate", *model, "-o", "calibrated.pt", "--num-scenes", "2", "--size", SIZE,
                      "--disparity", "1", "8", "--device", "cpu"],
    }


def predicted_disparity(model: torch.nn.Module) -> np.ndarray:
    images = [DEFAULT_CONTRACT.preprocess(read_rgb(name)[None]) for name in ("left.png", "right.png")]
    with torch.inference_mode():
        return model.eval()(*images).fused.delta[0].numpy()


def check_uses(folder: Path, trust: list[str], outputs: list[str], trust_builder: str | None) -> None:
    """The three commands on the checkpoint: the trained weights are the ones they run."""
    trained = torch.load(folder / CHECKPOINT, weights_only=True)["model"]
    model, metadata = load_model_file(CHECKPOINT, trust_builder=trust_builder)
    assert metadata == {"training_step": 2, "training_epoch": 1}
    assert model.state_dict().keys() == trained.keys()
    assert all(torch.equal(model.state_dict()[key], value) for key, value in trained.items())
    for name, argv in use_commands(trust).items():
        assert tool(argv) == 0, name
    report = json.loads((folder / "eval" / "metrics.json").read_text())
    assert list(report["outputs"]) == outputs and report["outputs"]["fused"]["pooled"]["num_images"] == 2
    np.testing.assert_allclose(read_pfm(folder / "pred" / "left_disp.pfm")[0], predicted_disparity(model),
                               rtol=1e-6, atol=1e-5)
    calibrated, _ = load_model_file("calibrated.pt", trust_builder=trust_builder)
    assert calibrated.calibration is not None and calibrated.calibration.outputs == tuple(outputs)
    for key, value in trained.items():  # the calibration leaves the trained weights as they are
        assert torch.equal(calibrated.state_dict()[key], value), key


def test_a_zoo_model_trained_by_name_is_used_through_its_checkpoint_alone(folder):
    assert tool(["train", "--model", "sgbm", *TRAIN]) == 0
    spec = torch.load(folder / CHECKPOINT, weights_only=True)["model_spec"]
    contract = spec.pop("contract")  # the branch's card, carried by the composition it trained as
    assert spec == {"model": "sgbm", "config": {}, "as_branch": "sgbm"}
    assert contract["max_disparity"] == 64.0 and contract["augmentation"] == {"name": "flip_shift_colour",
                                                                              "crop": [360, 640]}
    check_uses(folder, [], ["sgbm", "fused"], trust_builder=None)


def test_an_outside_builder_trained_by_path_needs_the_explicit_trust(folder, capsys):
    assert tool(["train", "--model", OUTSIDE, *TRAIN]) == 0  # typed by the user: trusted
    spec = torch.load(folder / CHECKPOINT, weights_only=True)["model_spec"]
    assert spec.pop("contract")["ground_truth_inputs"] == {}  # the defaults: it declares nothing
    assert spec == {"model": OUTSIDE, "config": {}, "as_branch": None}
    sys.modules.pop("trained_outside")
    (folder / "IMPORTED").unlink()
    capsys.readouterr()
    for name, argv in use_commands([]).items():
        assert tool(argv) == 2, name
        errors = capsys.readouterr().err.splitlines()
        assert len(errors) == 1 and f"--trust-builder {OUTSIDE}" in errors[0] and "training checkpoint" in errors[0], \
            errors
        assert not (folder / "IMPORTED").exists() and "trained_outside" not in sys.modules, name
    assert not any((folder / out).exists() for out in ("eval", "pred", "calibrated.pt"))
    with pytest.raises(CheckpointError, match=f"--trust-builder {OUTSIDE}"):
        load_model_file(CHECKPOINT)
    assert not (folder / "IMPORTED").exists()

    check_uses(folder, ["--trust-builder", OUTSIDE], ["a", "b", "fused"], trust_builder=OUTSIDE)
    assert (folder / "IMPORTED").exists()  # imported once trusted


def test_trusting_another_builder_does_not_import_the_recorded_one(folder, capsys):
    assert tool(["train", "--model", OUTSIDE, *TRAIN]) == 0
    sys.modules.pop("trained_outside")
    (folder / "IMPORTED").unlink()
    capsys.readouterr()
    assert tool(use_commands(["--trust-builder", "other_pkg:build"])["predict"]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 1 and "not the trusted 'other_pkg:build'" in errors[0], errors
    assert not (folder / "IMPORTED").exists() and "trained_outside" not in sys.modules


def training_state(model: torch.nn.Module) -> dict:
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, 1)
    from evidential_fusion.engine.state import Progress, capture_rng_state

    return build_training_state(model, optimizer, scheduler, Progress(3, 1, 0), [capture_rng_state()])


def test_a_checkpoint_of_a_model_without_a_name_says_to_name_it(tmp_path):
    torch.save(training_state(torch.nn.Linear(2, 1)), tmp_path / "step.pt")
    with pytest.raises(CheckpointError, match=r"records no model to rebuild.*--model NAME --checkpoint"):
        load_model_file(tmp_path / "step.pt")


def test_a_corrupt_model_record_is_refused_before_anything_is_built(tmp_path):
    model = torch.nn.Linear(2, 1)
    model.model_name, model.model_config = "torch.nn:Linear", {"in_features": 2, "out_features": 1}
    payload = training_state(model)
    assert payload["model_spec"]["model"] == "torch.nn:Linear"
    assert check_training_state(payload, "good.pt") is payload
    payload["model_spec"] = {"model": "torch.nn:Linear", "config": ["in_features"], "as_branch": None}
    torch.save(payload, tmp_path / "step.pt")
    with pytest.raises(CheckpointError, match="its model_spec entry is not a model name"):
        load_model_file(tmp_path / "step.pt", trust_builder="torch.nn:Linear")
