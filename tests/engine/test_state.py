"""Training checkpoints: weights_only-loadable, RNG round trip, atomic writes, clear errors on bad files."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from engine_toys import ToyObjective, build_model, train_dataset

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.engine import TrainConfig, Trainer, list_checkpoints, load_training_state
from evidential_fusion.engine.state import STATE_FORMAT, capture_rng_state, restore_rng_state


def _trained(tmp_path, steps=2):
    config = TrainConfig(epochs=1, max_steps=steps, batch_size=1, checkpoint_every=1, output_dir=str(tmp_path),
                         progress=False)
    trainer = Trainer(build_model(direct=False), ToyObjective(), train_dataset(4), config)
    trainer.fit()
    return trainer


def test_rng_state_round_trip_restores_every_stream():
    random.seed(1)
    np.random.seed(1)
    torch.manual_seed(1)
    np.random.standard_normal()  # leaves a cached Gaussian in NumPy's legacy state
    state = capture_rng_state()
    expected = (random.random(), random.gauss(0, 1), np.random.standard_normal(3), torch.rand(3))
    random.seed(2)
    np.random.seed(2)
    torch.manual_seed(2)
    restore_rng_state(state)
    got = (random.random(), random.gauss(0, 1), np.random.standard_normal(3), torch.rand(3))
    assert got[:2] == expected[:2]
    assert np.array_equal(got[2], expected[2]) and torch.equal(got[3], expected[3])


def test_checkpoint_loads_with_weights_only_and_holds_the_whole_state(tmp_path):
    trainer = _trained(tmp_path)
    path = list_checkpoints(tmp_path)[-1]
    payload = torch.load(path, map_location="cpu", weights_only=True)  # plain tensors and values only
    assert payload["format"] == STATE_FORMAT and payload["version"] == 1
    assert payload["progress"] == {"step": 2, "epoch": 0, "step_in_epoch": 2}
    assert payload["world_size"] == 1 and set(payload["rng"][0]) == {"python", "numpy", "torch", "cuda"}
    assert [g["name"] for g in payload["optimizer"]["param_groups"]] == ["default"]
    assert payload["scheduler"]["last_epoch"] == 0
    for key, value in trainer.model.state_dict().items():
        assert torch.equal(payload["model"][key], value)
    assert payload["config"]["max_steps"] == 2


def test_failed_save_leaves_the_previous_checkpoint_intact(tmp_path, monkeypatch):
    trainer = _trained(tmp_path, steps=1)
    path = list_checkpoints(tmp_path)[-1]
    original_bytes = path.read_bytes()
    real_save = torch.save

    def save_half_then_die(obj, stream, *args, **kwargs):
        real_save(obj, stream, *args, **kwargs)
        stream.truncate(100)  # a partial file on disk ...
        raise OSError("disk full")  # ... and then the write fails

    monkeypatch.setattr(torch, "save", save_half_then_die)
    with pytest.raises(OSError, match="disk full"):
        trainer.save_checkpoint(path)
    monkeypatch.undo()
    assert path.read_bytes() == original_bytes
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary file left behind
    assert load_training_state(path)["progress"]["step"] == 1


def test_truncated_checkpoint_gives_a_clear_error(tmp_path):
    _trained(tmp_path, steps=1)
    path = list_checkpoints(tmp_path)[-1]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    trainer = Trainer(build_model(direct=False), ToyObjective(), train_dataset(4),
                      TrainConfig(epochs=1, batch_size=1, progress=False))
    with pytest.raises(CheckpointError, match="corrupt, truncated or not a PyTorch checkpoint"):
        trainer.fit(resume=path)


def test_files_that_are_not_training_states_are_named(tmp_path):
    weights = tmp_path / "weights.pt"
    torch.save(build_model().state_dict(), weights)
    with pytest.raises(CheckpointError, match="not a training checkpoint"):
        load_training_state(weights)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"definitely not a zip file")
    with pytest.raises(CheckpointError, match=r"garbage\.pt"):
        load_training_state(garbage)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_training_state(tmp_path / "missing.pt")
    future = tmp_path / "future.pt"
    torch.save({"format": STATE_FORMAT, "version": 99}, future)
    with pytest.raises(CheckpointError, match="version 99"):
        load_training_state(future)


def test_keep_checkpoints_prunes_the_oldest(tmp_path):
    config = TrainConfig(epochs=1, max_steps=4, batch_size=1, checkpoint_every=1, keep_checkpoints=2,
                         output_dir=str(tmp_path), progress=False)
    Trainer(build_model(direct=False), ToyObjective(), train_dataset(4), config).fit()
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000003.pt", "step_00000004.pt"]
