"""Safe checkpoint I/O: atomic writes, refusal of pickled code, clear key reports."""

import collections
import os

import pytest
import torch
from torch import nn

from evidential_fusion.checkpoint import (
    CheckpointError,
    extract_state_dict,
    load_matching_state_dict,
    load_safely,
    save_atomic,
    strip_prefix,
)


class NeedsCode:
    """An arbitrary object: unpickling it would need this module's code."""

    def __init__(self):
        self.payload = [1, 2, 3]


def test_atomic_save_round_trip_and_no_partial_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    save_atomic({"state_dict": {"w": torch.ones(2)}}, path)
    assert torch.equal(load_safely(path)["state_dict"]["w"], torch.ones(2))
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # ordinary permissions, not mkstemp's 0600

    def broken_save(obj, stream):
        stream.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_atomic({"state_dict": {"w": torch.zeros(2)}}, path)
    monkeypatch.undo()
    assert torch.equal(load_safely(path)["state_dict"]["w"], torch.ones(2))  # old file intact
    assert sorted(os.listdir(tmp_path)) == ["ckpt.pt"]  # no temporary left behind


def test_pickled_objects_are_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": {"w": torch.ones(1)}, "extra": NeedsCode()}, path)
    with pytest.raises(CheckpointError, match=r"code objects: .*NeedsCode .*which would run code") as caught:
        load_safely(path)
    assert "weights_only=False" not in str(caught.value) and "\x1b" not in str(caught.value)


def test_random_bytes_are_called_corrupt_not_unsafe(tmp_path):
    path = tmp_path / "noise.pt"
    path.write_bytes(bytes(range(256)) * 20)
    with pytest.raises(CheckpointError, match="corrupt, truncated or not a PyTorch checkpoint") as caught:
        load_safely(path)
    message = str(caught.value)
    assert "code" not in message and "weights_only" not in message and "\n" not in message


def test_truncated_and_missing_files(tmp_path):
    path = tmp_path / "ok.pt"
    torch.save({"w": torch.ones(100)}, path)
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt, truncated"):
        load_safely(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_safely(tmp_path / "nope.pt")


def test_key_report_lists_every_problem():
    model = nn.Sequential(nn.Linear(2, 3), nn.Linear(3, 1))
    state = collections.OrderedDict(model.state_dict())
    state["0.weight"] = torch.zeros(4, 2)
    del state["1.bias"]
    state["2.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError) as info:
        load_matching_state_dict(model, state)
    message = str(info.value)
    assert "1 missing from the checkpoint: 1.bias" in message
    assert "1 unexpected: 2.weight" in message
    assert "0.weight (checkpoint (4, 2) vs model (3, 2))" in message


def test_extract_and_strip():
    inner = {"module.a": torch.ones(1)}
    assert strip_prefix(extract_state_dict({"state_dict": inner, "epoch": 3})) == {"a": inner["module.a"]}
    assert extract_state_dict(inner) == inner
    with pytest.raises(CheckpointError, match="no state dict found"):
        extract_state_dict({"epoch": 3})
