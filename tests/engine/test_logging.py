"""JSONL records, resume truncation, the quiet progress bar and the optional TensorBoard writer."""

from __future__ import annotations

import builtins
import io
import json

import pytest
import torch
from engine_toys import ToyObjective, build_model, train_dataset

from evidential_fusion.engine import JsonlLog, ProgressDisplay, TrainConfig, read_jsonl, train
from evidential_fusion.engine.logging import TensorBoardLog, truncate_jsonl


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_jsonl_log_writes_one_valid_json_object_per_line(tmp_path):
    log = JsonlLog(tmp_path / "sub" / "log.jsonl")
    log.write({"step": 1, "loss": torch.tensor(0.5), "bad": float("nan"), "big": float("inf")})
    log.write({"step": 2, "loss": 0.25})
    log.close()
    lines = (tmp_path / "sub" / "log.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == [
        {"step": 1, "loss": 0.5, "bad": "nan", "big": "inf"},
        {"step": 2, "loss": 0.25},
    ]


def test_truncate_drops_steps_after_the_resume_point_and_torn_lines(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text("".join(json.dumps({"step": s}) + "\n" for s in range(1, 6)) + '{"step": 6, "lo')
    assert [r["step"] for r in read_jsonl(path)] == [1, 2, 3, 4, 5]
    truncate_jsonl(path, 3)
    assert [r["step"] for r in read_jsonl(path)] == [1, 2, 3]


def test_progress_prints_plain_lines_off_a_terminal_and_a_bar_on_one():
    pipe = io.StringIO()
    progress = ProgressDisplay(10, desc="train", keys=("loss", "epe*"), stream=pipe, line_every_s=3600)
    for step in range(1, 11):
        progress.update(step, {"loss": 1.0 / step, "epe": 2.0, "epe_fused": 1.5, "other": 9.0})
    progress.close()
    lines = pipe.getvalue().splitlines()
    assert len(lines) == 10  # the first update, then each tenth of the work (the timer never fires)
    assert lines[-1].startswith("train: 10/10 steps (100%), loss 0.1, epe 2, epe_fused 1.5, ")
    assert lines[-1].endswith(" left") and "other" not in lines[-1]

    terminal = FakeTerminal()
    progress = ProgressDisplay(10, desc="train", stream=terminal)
    progress.update(5, {"loss": 0.123456})
    progress.close()
    text = terminal.getvalue()
    assert "\r" in text and "5/10" in text and "loss=0.1235" in text and text.endswith("\n")
    silent = io.StringIO()
    ProgressDisplay(10, stream=silent, enabled=False).update(10, {"loss": 1.0})
    assert silent.getvalue() == ""


def test_training_writes_the_log_and_the_bar_follows_the_flag(tmp_path, capsys):
    config = TrainConfig(epochs=1, max_steps=3, batch_size=1, output_dir=str(tmp_path), log_every=2, progress=True)
    train(build_model(direct=False), ToyObjective(), train_dataset(4), config)
    records = read_jsonl(tmp_path / "log.jsonl")
    assert [r["step"] for r in records] == [2, 3]  # every 2nd step and the last one
    assert {"loss", "fused", "epe", "volume", "grad_norm", "lr/default", "epoch", "time_s"} <= set(records[0])
    lines = capsys.readouterr().err.splitlines()  # pytest's stderr is not a terminal: plain lines
    assert lines[0] == "training 3 steps (1 epoch of 4 steps, 1 samples per step, 4 samples) on cpu"  # said first
    assert lines[1].startswith("train: 1/3 steps") and lines[-1].startswith("train: 3/3 steps (100%), loss ")


def test_tensorboard_is_optional(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith(("torch.utils.tensorboard", "tensorboard")):
            raise ImportError("No module named 'tensorboard'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    with pytest.warns(UserWarning, match="pip install tensorboard"):
        board = TensorBoardLog(tmp_path)
    assert not board.active
    board.write(1, {"loss": 1.0})
    board.close()


def _read_all(fd: int) -> str:
    """Everything written to a pseudo-terminal so far (one read may return only the first write)."""
    import os
    import select

    chunks = []
    while select.select([fd], [], [], 0.5)[0]:
        chunks.append(os.read(fd, 65536))
    return b"".join(chunks).decode(errors="replace")


def test_progress_bar_draws_on_a_pseudo_terminal_that_reports_no_size():
    import os
    import pty

    master, slave = pty.openpty()  # a fresh pseudo-terminal reports 0 columns and 0 rows
    stream = os.fdopen(slave, "w")
    try:
        assert os.get_terminal_size(slave).columns == 0
        progress = ProgressDisplay(3, desc="train", stream=stream)
        assert progress.mode == "bar"
        progress.update(3, {"loss": 0.5})
        progress.close()
        stream.flush()
        drawn = _read_all(master)
    finally:
        stream.close()
        os.close(master)
    assert "3/3" in drawn and "loss=0.5" in drawn
