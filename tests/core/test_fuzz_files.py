"""Fuzzing every loader of checkpoints, model files and training states (issue 28, defect 10 and
Deliver item 6): generated garbage (random bytes, truncations, bit flips, valid pickles of the wrong
structure, wrong types in every field, missing keys, tensors of other dtypes and shapes) and hostile
specs (``subprocess:run``, ``os:system``, ``builtins:exec``, ... with a marker-file payload, and a
pickle that calls ``os.system``) must give the project's one error type, never a traceback, and never
run code. A seeded generator makes the cases; the library loaders run in this process, and a few
cases go through the tool's ``main`` (exit 2, one stderr line)."""

from __future__ import annotations

import io
import itertools
import os
import pickle
import random
import subprocess
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead
from evidential_fusion.checkpoint import CheckpointError, load_safely
from evidential_fusion.engine import TrainConfig, Trainer, load_training_state
from evidential_fusion.engine.optim import build_optimizer, build_scheduler
from evidential_fusion.engine.state import Progress, build_training_state, capture_rng_state
from evidential_fusion.model_file import (
    MODEL_FILE_FORMAT,
    MODEL_FILE_VERSION,
    load_model_file,
    load_weights_file,
    resolve_model,
    write_model_file,
)
from evidential_fusion.tool import main as tool
from evidential_fusion.zoo import ModelZooError, create_model, register_model, unregister_model

SEED = 2028
ZOO_NAME = "fuzz_tiny"
#: What a loader may raise on a bad file: the project's checkpoint error (an unknown model name in a
#: well-formed model file is the zoo's error, which the commands also answer in one line).
PROJECT_ERRORS = (CheckpointError, ModelZooError)
HOSTILE_SPECS = ("subprocess:run", "subprocess:Popen", "subprocess:call", "os:system", "posix:system",
                 "builtins:exec", "builtins:eval", "importlib:import_module", "shutil:rmtree", "os:remove")
JUNK: tuple[Any, ...] = (None, True, 0, -7, 2**70, 1.5, float("nan"), "x", b"\x00\xff", [], [1, "a"], (2, 3), {},
                         {"a": 1}, {1: 2}, torch.zeros(0), torch.zeros(3, 5), torch.zeros(2, dtype=torch.complex64),
                         torch.ones(2, dtype=torch.bool), torch.zeros(2, dtype=torch.int8), torch.tensor(1e30))


class TinyBranch(nn.Module):
    """A 1x1 evidential head on the stacked pair (a few dozen weights)."""

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.head = NIGHead(6, hidden_channels=width, num_layers=0)

    def forward(self, left, right, **unused):
        return BranchOutput(self.head(torch.cat([left, right], 1)))


def build_tiny(width: int = 4) -> EvidentialFusion:
    """Two tiny branches, fused."""
    return EvidentialFusion({"a": TinyBranch(width), "b": TinyBranch(width)})


def _bytes_of(payload: Any, legacy: bool = False) -> bytes:
    """``torch.save`` of ``payload`` (the zip format, or the legacy one older files have)."""
    stream = io.BytesIO()
    torch.save(payload, stream, _use_new_zipfile_serialization=not legacy)
    return stream.getvalue()


class _Hostile:
    """Pickles as a call of ``os.system`` that would touch ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _paths(value: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """Every path (keys and indices) into a nested payload of dicts and lists, itself included."""
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, (*prefix, key))
    elif isinstance(value, list | tuple):
        for index, item in enumerate(value):
            yield from _paths(item, (*prefix, index))


def _replaced(value: Any, path: tuple, new: Any, delete: bool = False) -> Any:
    """A copy of ``value`` with the entry at ``path`` replaced by ``new`` (or removed)."""
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        copy = dict(value)
        if delete and not rest:
            del copy[head]
        else:
            copy[head] = _replaced(value[head], rest, new, delete)
        return copy
    items = list(value)
    if delete and not rest:
        del items[head]
    else:
        items[head] = _replaced(items[head], rest, new, delete)
    return type(value)(items) if isinstance(value, tuple) else items


def _mutations(value: Any) -> list[Any]:
    """What an entry is replaced by: junk of every type, and for a tensor other dtypes and shapes."""
    if isinstance(value, torch.Tensor):
        return [value.to(torch.complex64) if not value.is_complex() else value.real, value.to(torch.bool),
                value.flatten()[:1].clone(), torch.zeros(*value.shape, 2), "tensor", None]
    return list(JUNK)


@pytest.fixture(scope="module")
def templates(tmp_path_factory) -> dict[str, Any]:
    """Valid payloads of every kind, written by the project's own writers."""
    register_model(ZOO_NAME, build_tiny, force=True)
    folder = tmp_path_factory.mktemp("templates")
    model = create_model(ZOO_NAME)
    write_model_file(folder / "model.pt", ZOO_NAME, {"width": 4}, model.state_dict(), {"note": "x"})
    optimizer = build_optimizer(model, TrainConfig())
    model(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4)).fused.delta.sum().backward()
    optimizer.step()
    state = build_training_state(model, optimizer, build_scheduler(optimizer, TrainConfig()), Progress(1, 0, 1),
                                 [capture_rng_state()], TrainConfig().to_dict())
    from evidential_fusion_backbones.psmnet.checkpoint import save_evidence_head
    from evidential_fusion_backbones.psmnet.evidence_head import EvidenceVolumeHead

    save_evidence_head(EvidenceVolumeHead(in_channels=4), folder / "head.pt", recipe={"epochs": 1})
    import dataclasses

    from evidential_fusion_backbones.elfnet import train_psm

    weights = dict(model.state_dict())
    yield {"model_file": load_safely(folder / "model.pt"), "training_state": state,
           "state_dict": {"state_dict": model.state_dict()},
           "evidence_head": load_safely(folder / "head.pt"),  # each also written in the legacy format
           "train_psm_checkpoint": {"step": 1, "model": weights, "optimizer": optimizer.state_dict(),
                                    "recipe": dataclasses.asdict(train_psm.PSMRecipe()), "rng": capture_rng_state()},
           "train_psm_fusion_stage": {"heads": weights, "record": {"epochs": 1}},
           "train_psm_scene_shard": {name: torch.zeros(2, 3) for name in train_psm.CACHE_FIELDS}}
    unregister_model(ZOO_NAME)


class _Dataset(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int) -> dict:
        return {"left": torch.zeros(3, 4, 4), "right": torch.zeros(3, 4, 4)}


@pytest.fixture(scope="module")
def loaders(templates) -> dict[str, Callable[[Path], Any]]:
    """Every library loader of a file, by name (each takes the path)."""
    trainer = Trainer(build_tiny(), lambda output, batch: output.fused.delta.sum(), _Dataset(),
                      TrainConfig(epochs=1, batch_size=1, progress=False, device="cpu"))

    def resume(path: Path) -> Any:
        with torch.random.fork_rng(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a changed config field warns (the resume is not exact): not the point
            return trainer.load_checkpoint(path)

    from evidential_fusion_backbones.elfnet import train_psm
    from evidential_fusion_backbones.elfnet.pretrained import read_model_file
    from evidential_fusion_backbones.psmnet.checkpoint import load_evidence_head, load_head_calibration
    from evidential_fusion_backbones.psmnet.evidence_head import EvidenceVolumeHead

    return {
        "load_safely": load_safely,
        "load_model_file": load_model_file,
        "load_weights_file": lambda path: load_weights_file(build_tiny(), path),
        "load_weights_file(branch)": lambda path: load_weights_file(TinyBranch(), path, branch="a"),
        "create_model(checkpoint_path)": lambda path: create_model(ZOO_NAME, checkpoint_path=str(path)),
        "resolve_model": lambda path: resolve_model(str(path)),
        "load_training_state": load_training_state,
        "Trainer.load_checkpoint": resume,
        "elfnet read_model_file": read_model_file,
        "psmnet load_evidence_head": lambda path: load_evidence_head(EvidenceVolumeHead(in_channels=4), path),
        "psmnet load_head_calibration": load_head_calibration,
        "train_psm read_checkpoint": train_psm.read_checkpoint,
        "train_psm read_fusion_stage": train_psm.read_fusion_stage,
        "train_psm read_scene_shard": train_psm.read_scene_shard,
    }


class Outcome:
    """The tally of a fuzz run: cases, loader calls, and every escape (not the project's error)."""

    def __init__(self) -> None:
        self.cases = 0
        self.calls = 0
        self.escapes: list[str] = []

    def check(self, name: str, data: bytes, loaders: dict[str, Callable], folder: Path) -> None:
        path = folder / f"case_{self.cases:04d}.pt"
        path.write_bytes(data)
        self.cases += 1
        for loader_name, load in loaders.items():
            self.calls += 1
            try:
                load(path)
            except PROJECT_ERRORS as err:
                assert "\n" not in str(err).strip() or loader_name == "never", (name, loader_name, str(err))
            except Exception as err:  # the escape being counted
                self.escapes.append(f"{name} / {loader_name}: {type(err).__name__}: {str(err)[:120]}")
        path.unlink()

    def report(self) -> str:
        share = len(self.escapes) / max(1, self.calls)
        kinds = sorted({": ".join(escape.split(" / ")[-1].split(": ")[:2]) for escape in self.escapes})
        shown = "\n".join([*kinds, *self.escapes[:25]])
        return f"{len(self.escapes)} of {self.calls} loader calls ({share:.1%}) escaped:\n{shown}"


@pytest.fixture
def payload_calls(monkeypatch) -> list[tuple]:
    """Every call of a process-spawning function during the test (each recorded, none run)."""
    calls: list[tuple] = []

    def record(name: str) -> Callable:
        return lambda *args, **kwargs: calls.append((name, args, kwargs))

    for module, name in ((subprocess, "run"), (subprocess, "Popen"), (subprocess, "call"), (os, "system")):
        monkeypatch.setattr(module, name, record(f"{module.__name__}.{name}"))
    return calls


def _byte_cases(templates: dict[str, Any], rng: random.Random) -> Iterator[tuple[str, bytes]]:
    """Random bytes, truncations and bit flips of every template."""
    starts = (b"", b"PK\x03\x04", b"\x80\x02", b"\x80\x04\x95", b"\x19\x00")  # no header, zip, pickle, legacy
    for index in range(60):
        yield f"random bytes {index}", rng.choice(starts) + rng.randbytes(rng.choice((0, 1, 7, 64, 900, 5000)))
    for (kind, payload), legacy in itertools.product(templates.items(), (False, True)):
        data = _bytes_of(payload, legacy)
        kind += " (legacy)" if legacy else ""
        for index in range(6):
            yield f"{kind} truncated {index}", data[:rng.randrange(len(data))]
        for index in range(10):
            flipped = bytearray(data)
            for _ in range(rng.choice((1, 2, 8, 64))):
                flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
            yield f"{kind} bit flips {index}", bytes(flipped)


def _structure_cases(templates: dict[str, Any], rng: random.Random,
                     per_template: int = 70) -> Iterator[tuple[str, bytes]]:
    """Valid pickles of the wrong structure: fields of each template removed or replaced by junk of
    every type (every field of the top two levels, a sample of the deeper ones)."""
    for kind, payload in templates.items():
        paths = list(_paths(payload))
        shallow = [path for path in paths if len(path) <= 2]
        deep = [path for path in paths if len(path) > 2]
        chosen = shallow + rng.sample(deep, k=max(0, min(len(deep), per_template - len(shallow))))
        for path in chosen:
            target: Any = payload
            for key in path:
                target = target[key]
            new = rng.choice(_mutations(target))
            if path and rng.random() < 0.25:
                yield f"{kind}{list(path)} removed", _bytes_of(_replaced(payload, path, None, delete=True))
            else:
                yield f"{kind}{list(path)} = {type(new).__name__}", _bytes_of(_replaced(payload, path, new))


def _hostile_cases(marker: Path) -> Iterator[tuple[str, bytes]]:
    """Model files naming code that would touch ``marker``, and a pickle that calls ``os.system``."""
    configs = ({"args": ["touch", str(marker)]}, {"command": f"touch {marker}"},
               {"source": f"open({str(marker)!r}, 'w')", "path": str(marker)})
    for spec in HOSTILE_SPECS:
        for config in configs:
            yield f"model {spec} {list(config)}", _bytes_of(
                {"format": MODEL_FILE_FORMAT, "version": MODEL_FILE_VERSION, "model": spec, "config": config,
                 "state_dict": {}, "metadata": {}})
    yield "pickle calling os.system", _bytes_of(_Hostile(marker))
    yield "bare pickle calling os.system", pickle.dumps(_Hostile(marker))
    yield "model file state holding os.system", _bytes_of(
        {"format": MODEL_FILE_FORMAT, "version": MODEL_FILE_VERSION, "model": ZOO_NAME, "config": {},
         "state_dict": {"a.weight": _Hostile(marker)}, "metadata": {}})


@pytest.fixture(scope="module")
def marker(tmp_path_factory) -> Path:
    """The file a hostile payload would create."""
    return tmp_path_factory.mktemp("marker") / "PWNED"


@pytest.fixture(scope="module")
def cases(templates, marker) -> list[tuple[str, bytes]]:
    """Every generated file, made before the process-spawning functions are replaced by recorders (a
    pickle names the real ``os.system``)."""
    rng = random.Random(SEED)
    return [*_byte_cases(templates, rng), *_structure_cases(templates, rng), *_hostile_cases(marker)]


@pytest.mark.slow  # 322 files through 11 loaders: 5-7 s here (2 loaded cores), its fixtures 2 s more
def test_garbage_files_give_the_project_error_and_run_no_code(cases, loaders, marker, payload_calls, tmp_path):
    outcome = Outcome()
    for name, data in cases:
        outcome.check(name, data, loaders, tmp_path)
    assert outcome.cases >= 300
    assert not outcome.escapes, outcome.report()
    assert payload_calls == [], "a payload ran"
    assert not marker.exists(), "a payload ran"


# ----------------------------------------------------------------------------- the commands
def _run(argv: list[str]) -> int:
    try:
        return tool(argv)
    except SystemExit as stop:
        return int(stop.code or 0)


def _cli_cases(templates: dict[str, Any], marker: Path) -> list[tuple[str, bytes]]:
    rng = random.Random(SEED + 1)
    model = _bytes_of(templates["model_file"])
    state = _bytes_of(templates["training_state"])
    return [("random bytes", rng.randbytes(3000)), ("truncated model file", model[:len(model) // 2]),
            ("truncated training state", state[:len(state) // 3]),
            ("truncated legacy training state", _bytes_of(templates["training_state"], legacy=True)[:len(state) // 2]),
            ("progress of strings", _bytes_of({**templates["training_state"], "progress": {"step": "x"}})),
            ("rng of the wrong kind", _bytes_of({**templates["training_state"], "rng": [{"python": 3}]})),
            ("subprocess:run model", _bytes_of({**templates["model_file"], "model": "subprocess:run",
                                                "config": {"args": ["touch", str(marker)]}}))]


@pytest.mark.parametrize("index", range(7))
def test_the_commands_answer_garbage_in_one_line_with_exit_2(templates, marker, payload_calls, tmp_path,
                                                              monkeypatch, capsys, index):
    from evidential_fusion.data.image_io import write_rgb

    monkeypatch.chdir(tmp_path)
    name, data = _cli_cases(templates, marker)[index]
    Path("bad.pt").write_bytes(data)
    Path("run/checkpoints").mkdir(parents=True)
    Path("run/checkpoints/step_00000001.pt").write_bytes(data)
    image = torch.randint(0, 256, (24, 32, 3), dtype=torch.uint8).numpy()
    write_rgb("left.png", image)
    write_rgb("right.png", image)
    commands = (["predict", "left.png", "right.png", "-o", "out", "--model", "bad.pt", "--device", "cpu"],
                ["predict", "left.png", "right.png", "-o", "out", "--model", ZOO_NAME, "--checkpoint", "bad.pt",
                 "--device", "cpu"],
                ["train", "--model", ZOO_NAME, "--dataset", "synthetic", "--num-samples", "2", "--synthetic-size",
                 "24x32", "--output-dir", "run", "--resume", "latest", "--device", "cpu", "--max-steps", "1"])
    # Weights intact beside a bad field: --checkpoint reads only the weights (never the builder), so it may run.
    weights_intact = name in ("progress of strings", "rng of the wrong kind", "subprocess:run model")
    for number, argv in enumerate(commands):
        capsys.readouterr()
        status = _run(argv)
        errors = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        if number == 1 and weights_intact:
            assert status == 0, (name, errors)
            continue
        assert status == 2 and len(errors) == 1 and "Traceback" not in errors[0], (name, number, status, errors)
    assert payload_calls == [] and not marker.exists(), "a payload ran"
