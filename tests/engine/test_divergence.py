"""Divergence (issue 28, defect 13): with a learning rate of 1e9 a run used to stop with "its weights or
its input are corrupt" (or skip every later step and end with exit 0), naming neither divergence nor
the learning rate, and the only checkpoint kept was already poisoned. Now the trainer stops in one line
that says where it diverged, the learning rate and the last finite checkpoint, which pruning keeps; no
checkpoint with non-finite weights is written."""

from __future__ import annotations

import json
import math
import warnings

import pytest
import torch
from engine_toys import PairHead

from evidential_fusion import BranchOutput, EvidentialLoss
from evidential_fusion.checkpoint import load_safely
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset
from evidential_fusion.engine import TrainConfig, Trainer, list_checkpoints
from evidential_fusion.engine.sampling import collate_samples
from evidential_fusion.engine.trainer import TrainingDivergedError
from evidential_fusion.registry import list_backbones, register_backbone, unregister_backbone
from evidential_fusion.tool import main as tool

TINY = "divergence_tiny"




def objective(output: BranchOutput, batch) -> torch.Tensor:
    disp = batch["disparity"]
    return EvidentialLoss(tau=0.5)(output.nig, disp, batch["valid"] & (disp > 0))


def dataset() -> SyntheticStereoDataset:
    return SyntheticStereoDataset(4, SyntheticSceneConfig(height=24, width=32, disparity_range=(1.0, 8.0)), seed=0)


def weights_finite(path) -> bool:
    state = load_safely(path)["model"]
    return all(bool(torch.isfinite(value).all()) for value in state.values() if value.is_floating_point())


def fit(tmp_path, lr: float, poison_at: int | None = None) -> tuple[Trainer, pytest.ExceptionInfo]:
    """Train the tiny model with ``lr`` (a checkpoint every step, one kept) until it diverges;
    ``poison_at``: the update of that step turns a weight infinite (an overflow)."""
    torch.manual_seed(0)
    trainer = Trainer(PairHead(), objective, dataset(), TrainConfig(
        epochs=10, max_steps=12, batch_size=1, lr=lr, progress=False, device="cpu", output_dir=str(tmp_path / "run"),
        checkpoint_every=1, keep_checkpoints=1))
    if poison_at is not None:
        def poison(optimizer, args, kwargs):
            if trainer.progress.step + 1 == poison_at:
                next(trainer.model.parameters()).data.view(-1)[0] = math.inf
        trainer.optimizer.register_step_post_hook(poison)
    with warnings.catch_warnings(), pytest.raises(TrainingDivergedError) as caught:
        warnings.simplefilter("ignore")  # the skipped steps' warnings
        trainer.fit()
    return trainer, caught


def test_a_huge_learning_rate_stops_naming_the_step_the_rate_and_the_last_finite_checkpoint(tmp_path):
    _, caught = fit(tmp_path, lr=1e9)
    message = str(caught.value)
    assert "\n" not in message and "diverged at step" in message, message
    assert "1e+09" in message and "lower the learning rate" in message, message
    last = caught.value.checkpoint
    assert last is not None and last.is_file() and str(last) in message, message
    assert weights_finite(last)
    assert all(weights_finite(path) for path in list_checkpoints(tmp_path / "run"))  # none written poisoned
    assert caught.value.step > int(last.stem.removeprefix("step_"))


def test_the_last_finite_checkpoint_gives_a_finite_loss_again(tmp_path):
    _, caught = fit(tmp_path, lr=1e9)
    model = PairHead()
    model.load_state_dict(load_safely(caught.value.checkpoint)["model"])
    batch = collate_samples([dataset()[0]])
    loss = objective(model(batch["left"], batch["right"]), batch)
    assert math.isfinite(float(loss))


def test_weights_that_overflow_stop_at_once_and_no_checkpoint_is_written(tmp_path):
    _, caught = fit(tmp_path, lr=1e-3, poison_at=1)
    message = str(caught.value)
    assert "diverged at step 1" in message and "no finite checkpoint" in message, message
    assert caught.value.checkpoint is None and list_checkpoints(tmp_path / "run") == []


def test_weights_that_overflow_later_name_the_checkpoint_before(tmp_path):
    _, caught = fit(tmp_path, lr=1e-3, poison_at=4)
    assert caught.value.step == 4 and caught.value.checkpoint.name == "step_00000003.pt", str(caught.value)
    assert [path.name for path in list_checkpoints(tmp_path / "run")] == ["step_00000003.pt"]


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    if TINY not in list_backbones():
        register_backbone(TINY, PairHead)
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    unregister_backbone(TINY)


def test_train_says_so_in_one_line_with_exit_2(tiny, capsys):
    (tiny / "recipe.json").write_text(json.dumps({"lr": 1e9, "keep_checkpoints": 1}))
    argv = ["train", "--model", TINY, "--dataset", "synthetic", "--num-samples", "2", "--synthetic-size", "24x32",
            "--output-dir", "run", "--checkpoint-every", "1", "--log-every", "1", "--device", "cpu",
            "--max-steps", "12", "--epochs", "6", "--recipe", "recipe.json"]
    with pytest.warns(UserWarning, match="update is skipped"):
        status = tool(argv)
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line or "Traceback" in line]
    assert status == 2 and len(errors) == 1, errors
    assert "diverged at step" in errors[0] and "1e+09" in errors[0] and "--checkpoint" in errors[0], errors[0]
    named = errors[0].split("last finite checkpoint: ")[1].split(" ")[0].rstrip(";,")
    assert (tiny / named).is_file() and weights_finite(tiny / named)
