"""Outputs never destroy data (issue 28, defects 2, 3, 4, 6, 12): ``train`` into a used run folder,
``predict`` over its inputs, ``calibrate -o`` over a file that is not a model file, a ``--checkpoint``
that is not honoured, and calibrate's numbers; each refused in one line with exit 2 and nothing written,
through the tool's ``main`` in this process with a tiny registered backbone."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from engine_toys import PairHead, run_tool
from torch import nn

from evidential_fusion import EvidentialFusion
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.data.image_io import write_rgb
from evidential_fusion.registry import list_backbones, register_backbone, unregister_backbone
from evidential_fusion.zoo import create_model, register_model, unregister_model

TINY = "issue28_tiny"
FUSION = "issue28_fusion"  # a zoo model (calibrate writes a model file, which needs a zoo name)




@pytest.fixture
def tiny(tmp_path, monkeypatch):
    """The tiny backbone registered, the working folder a fresh temporary one."""
    if TINY not in list_backbones():
        register_backbone(TINY, PairHead)
    register_model(FUSION, lambda: EvidentialFusion({"a": PairHead(), "b": PairHead()}), force=True)
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    unregister_backbone(TINY)
    unregister_model(FUSION)




def one_error(capsys, fragment: str) -> str:
    errors = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(errors) == 1 and fragment in errors[0] and "Traceback" not in errors[0], errors
    return errors[0]


def write_pair(folder, name: str = "a.png", seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for side in ("L", "R"):
        (folder / side).mkdir(exist_ok=True)
        write_rgb(folder / side / name, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))


# ----------------------------------------------------------------------------- defect 2: train
TRAIN = ["train", "--model", TINY, "--dataset", "synthetic", "--num-samples", "2", "--synthetic-size", "24x32",
         "--output-dir", "run", "--checkpoint-every", "1", "--log-every", "1", "--device", "cpu"]


def _steps(folder) -> list[int]:
    return [json.loads(line)["step"] for line in (folder / "run" / "log.jsonl").read_text().splitlines()]


def test_train_into_a_used_run_folder_is_refused_unless_resume_or_overwrite(tiny, capsys):
    assert run_tool([*TRAIN, "--max-steps", "3"]) == 0
    before = sorted(p.name for p in (tiny / "run" / "checkpoints").iterdir())
    capsys.readouterr()
    assert run_tool([*TRAIN, "--max-steps", "1"]) == 2
    one_error(capsys, "--overwrite")
    assert _steps(tiny) == [1, 2, 3] and sorted(p.name for p in (tiny / "run" / "checkpoints").iterdir()) == before
    assert run_tool([*TRAIN, "--max-steps", "1", "--overwrite"]) == 0
    assert _steps(tiny) == [1]
    assert [p.name for p in (tiny / "run" / "checkpoints").iterdir()] == ["step_00000001.pt"]


def test_overwrite_and_resume_together_are_refused(tiny, capsys):
    assert run_tool([*TRAIN, "--max-steps", "1", "--overwrite", "--resume", "latest"]) == 2
    one_error(capsys, "give one of them")


def test_the_printed_last_checkpoint_exists_and_pruning_keeps_the_newest(tiny, capsys):
    (tiny / "recipe.json").write_text(json.dumps({"keep_checkpoints": 1, "checkpoint_every": 2}))
    assert run_tool([*TRAIN, "--max-steps", "3", "--recipe", "recipe.json"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    printed = line.split("last checkpoint: ")[1].split(";")[0]
    assert (tiny / printed).is_file() if not printed.startswith("/") else torch.load(printed, weights_only=True)
    assert [p.name for p in (tiny / "run" / "checkpoints").iterdir()] == ["step_00000003.pt"]
    assert run_tool([*TRAIN, "--max-steps", "3", "--resume", "latest"]) == 0  # nothing left to do
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "None" not in line and "step_00000003.pt" in line


def test_pruning_never_deletes_the_newest_checkpoint_of_the_run(tmp_path):
    from evidential_fusion.engine import TrainConfig
    from evidential_fusion.engine.trainer import Trainer, checkpoint_path

    old = checkpoint_path(tmp_path, 40)  # a later step of some earlier run in the same folder
    old.parent.mkdir(parents=True)
    old.write_bytes(b"old")
    dataset = [{"left": torch.zeros(3, 4, 4), "right": torch.zeros(3, 4, 4)}] * 2
    trainer = Trainer(nn.Linear(1, 1), lambda output, batch: torch.zeros(()), dataset,
                      TrainConfig(output_dir=str(tmp_path), keep_checkpoints=1, device="cpu", progress=False))
    written = trainer.save_checkpoint()
    assert written.is_file() and trainer.last_checkpoint == written


def test_the_librarys_train_refuses_a_used_run_folder_unless_resume_or_overwrite(tmp_path):
    from engine_toys import ToyObjective, build_model, train_dataset

    from evidential_fusion.engine import RunFolderInUseError, TrainConfig, train

    def config(steps: int) -> TrainConfig:
        return TrainConfig(epochs=4, max_steps=steps, batch_size=2, checkpoint_every=1, keep_checkpoints=None,
                           output_dir=str(tmp_path / "run"), progress=False, device="cpu", seed=0)

    def run(steps: int, **options):
        return train(build_model(seed=0), ToyObjective(), train_dataset(4), config(steps), **options)

    run(3)
    log = tmp_path / "run" / "log.jsonl"
    before = {path.name: path.read_bytes() for path in [log, *sorted((tmp_path / "run" / "checkpoints").iterdir())]}
    with pytest.raises(RunFolderInUseError, match=r"resume='latest'.*overwrite=True") as refused:
        run(2)
    assert refused.value.held == ["log.jsonl", "checkpoints"]
    after = {path.name: path.read_bytes() for path in [log, *sorted((tmp_path / "run" / "checkpoints").iterdir())]}
    assert after == before  # the earlier run is untouched
    with pytest.raises(ValueError, match="give one of them"):
        run(2, resume="latest", overwrite=True)
    assert run(4, resume="latest").step == 4  # continues the earlier run
    assert run(2, overwrite=True).step == 2  # starts afresh: the earlier run's steps are gone
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 2]
    assert [p.name for p in sorted((tmp_path / "run" / "checkpoints").iterdir())] == ["step_00000001.pt",
                                                                                      "step_00000002.pt"]


def test_every_process_looks_at_the_run_folder_before_any_writes(tmp_path, monkeypatch):
    # a torchrun job's other processes must not take the main one's first log line for an earlier run
    # (seen in CI: rank 1 refused the folder rank 0 had just begun): the check ends at a barrier
    from engine_toys import ToyObjective, build_model, train_dataset

    from evidential_fusion.engine import TrainConfig, distributed, train

    order: list[str] = []
    monkeypatch.setattr(distributed, "barrier", lambda context: order.append("barrier"))
    config = TrainConfig(epochs=1, max_steps=1, batch_size=2, output_dir=str(tmp_path / "run"), progress=False,
                         device="cpu")

    class Watched(ToyObjective):
        def __call__(self, output, batch):
            order.append("step")
            return super().__call__(output, batch)

    train(build_model(seed=0), Watched(), train_dataset(2), config)
    assert order[:2] == ["barrier", "step"], order


# ----------------------------------------------------------------------------- defect 3: predict
@pytest.mark.parametrize("output", ["L", "R", "L/."])
def test_predict_refuses_an_input_folder_as_output(tiny, capsys, output):
    write_pair(tiny)
    before = {p: p.read_bytes() for p in (tiny / "L").iterdir()}
    assert run_tool(["predict", "L", "R", "-o", output, "--model", TINY, "--device", "cpu"]) == 2
    one_error(capsys, "input")
    assert {p: p.read_bytes() for p in (tiny / "L").iterdir()} == before


def test_predict_refuses_an_output_that_would_replace_an_input_file(tiny, capsys):
    write_pair(tiny)
    (tiny / "a_disp.png").write_bytes((tiny / "R" / "a.png").read_bytes())  # a right image named like an output
    (tiny / "view").symlink_to(tiny)
    before = (tiny / "a_disp.png").read_bytes()
    for output in (".", "view"):  # the folder itself, and through a link to it
        assert run_tool(["predict", "L/a.png", "a_disp.png", "-o", output, "--model", TINY, "--device", "cpu"]) == 2
        one_error(capsys, "would replace the input image a_disp.png")
    assert (tiny / "a_disp.png").read_bytes() == before and not (tiny / "a_disp.pfm").exists()


def test_predict_beside_its_input_files_still_runs(tiny, capsys):
    write_pair(tiny)
    assert run_tool(["predict", "L/a.png", "R/a.png", "-o", "L/out", "--model", TINY, "--device", "cpu"]) == 0
    assert (tiny / "L" / "out" / "a_disp.pfm").is_file()


# ----------------------------------------------------------------------------- defect 4: calibrate -o
CALIBRATE = ["calibrate", "--model", FUSION, "--num-scenes", "1", "--size", "24x32", "--disparity", "1", "4",
             "--pixels-per-image", "50"]


@pytest.mark.parametrize("name", ["left.png", "model", "notes.txt"])
def test_calibrate_writes_only_a_model_file_name(tiny, capsys, name):
    (tiny / "left.png").write_bytes(b"\x89PNG not really")
    before = (tiny / "left.png").read_bytes()
    assert run_tool([*CALIBRATE, "-o", name]) == 2
    one_error(capsys, ".pt")
    assert (tiny / "left.png").read_bytes() == before and not (tiny / "model").exists()
    assert not (tiny / "notes.txt").exists()


@pytest.mark.parametrize("content", [b"random bytes, not a checkpoint", "state_dict"])
def test_calibrate_refuses_to_replace_a_file_that_is_not_a_model_file(tiny, capsys, content):
    target = tiny / "weights.pt"
    if content == "state_dict":
        torch.save({"state_dict": PairHead().state_dict()}, target)
    else:
        target.write_bytes(content)
    before = target.read_bytes()
    assert run_tool([*CALIBRATE, "-o", "weights.pt"]) == 2
    one_error(capsys, "not a model file")
    assert target.read_bytes() == before


def test_calibrate_replaces_a_model_file(tiny, capsys):
    assert run_tool([*CALIBRATE, "-o", "calibrated.pt"]) == 0
    assert run_tool([*CALIBRATE, "-o", "calibrated.pt", "--seed", "5"]) == 0
    from evidential_fusion.model_file import load_model_file

    assert json.dumps(load_model_file(tiny / "calibrated.pt")[1]["calibration"]["data"]["seed"]) == "5"


# ----------------------------------------------------------------------------- defect 12: calibrate's numbers
@pytest.mark.parametrize("option", ["--num-scenes", "--threads", "--pixels-per-image"])
@pytest.mark.parametrize("value", ["0", "-1"])
def test_calibrate_refuses_non_positive_counts_at_parsing(tiny, capsys, option, value):
    assert run_tool(["calibrate", "--model", TINY, "-o", "c.pt", option, value]) == 2
    one_error(capsys, option)
    assert not (tiny / "c.pt").exists()


# ----------------------------------------------------------------------------- defect 6: --checkpoint
def test_a_backbones_checkpoint_is_loaded(tmp_path):
    register_backbone(TINY, PairHead)
    try:
        source = PairHead()
        torch.save({"state_dict": source.state_dict()}, tmp_path / "w.pt")
        model = create_model(TINY, checkpoint_path=str(tmp_path / "w.pt"))
        for key, value in source.state_dict().items():
            assert torch.equal(model.state_dict()[key], value), key
        torch.save({"state_dict": nn.Conv2d(6, 4, 1).state_dict()}, tmp_path / "other.pt")
        with pytest.raises(CheckpointError, match="does not fit"):
            create_model(TINY, checkpoint_path=str(tmp_path / "other.pt"))
        with pytest.raises(CheckpointError, match="/nonexistent"):
            create_model(TINY, checkpoint_path="/nonexistent")
    finally:
        unregister_backbone(TINY)


def test_the_tool_loads_a_backbones_checkpoint_or_refuses_it(tiny, capsys):
    write_pair(tiny)
    torch.save({"state_dict": nn.Conv2d(6, 4, 1).state_dict()}, "random.pt")
    assert run_tool(["predict", "L", "R", "-o", "out", "--model", TINY, "--checkpoint", "random.pt"]) == 2
    one_error(capsys, "does not fit")
    assert not (tiny / "out").exists()
    source = PairHead()
    torch.save({"state_dict": source.state_dict()}, "fits.pt")
    assert run_tool(["predict", "L", "R", "-o", "out", "--model", TINY, "--checkpoint", "fits.pt"]) == 0
    assert run_tool([*TRAIN, "--max-steps", "1"]) == 0  # a training checkpoint of the backbone as a one-branch model
    assert run_tool(["predict", "L", "R", "-o", "out2", "--model", TINY, "--checkpoint",
                "run/checkpoints/step_00000001.pt"]) == 0


def test_a_model_file_never_replaces_a_file_that_is_not_one(tmp_path):
    """The library's writer refuses too, so every command that writes model files (elfnet calibrate
    included) keeps an image or a training checkpoint it was pointed at."""
    from evidential_fusion.model_file import write_model_file

    picture = tmp_path / "left.png"
    picture.write_bytes(b"\x89PNG an image")
    with pytest.raises(CheckpointError, match="is not a model file"):
        write_model_file(picture, TINY, {}, PairHead().state_dict())
    assert picture.read_bytes() == b"\x89PNG an image" and [p.name for p in tmp_path.iterdir()] == ["left.png"]
    model = write_model_file(tmp_path / "m.pt", TINY, {}, PairHead().state_dict())
    assert write_model_file(model, TINY, {}, PairHead().state_dict()) == model  # a model file is replaced
