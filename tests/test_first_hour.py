"""The smaller defects a new user hit in the first hour (issue 26): help texts with their defaults,
quiet pipes, an empty ``models`` filter, the weight sets' wording, the runs' opening lines."""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from evidential_fusion.data.optional import MissingOptionalDependencyError
from evidential_fusion.tool import build_parser
from evidential_fusion.tool import main as tool
from evidential_fusion.tool.app import DEFAULT_PROFILE
from evidential_fusion.zoo import describe_weights
from evidential_fusion_backbones.elfnet.cli import PROFILE as ELFNET_PROFILE

REPO = Path(__file__).resolve().parents[1]


def _options(profile) -> Iterator[tuple[str, argparse.ArgumentParser, argparse.Action]]:
    """Every (command, its parser, option) of the tool built for ``profile``, help options left out."""
    parser = build_parser(profile)
    commands = next(action for action in parser._actions if isinstance(action, argparse._SubParsersAction))
    for name, command in commands.choices.items():
        for action in command._actions:
            if not isinstance(action, argparse._HelpAction):
                yield name, command, action


def _shown(default: object) -> list[str]:
    """How a default must appear in the help: each value of a pair, as typed, else the value itself."""
    values = default if isinstance(default, (tuple, list)) else [default]
    return [f"{value:g}" if isinstance(value, float) else str(value) for value in values]


@pytest.mark.parametrize("profile", [DEFAULT_PROFILE, ELFNET_PROFILE], ids=lambda p: p.prog)
def test_every_option_has_help_that_states_its_default(profile):
    problems = []
    for command, parser, action in _options(profile):
        name = f"{profile.prog} {command} {'/'.join(action.option_strings) or action.dest}"
        text = parser._get_formatter()._expand_help(action) if action.help else ""
        if not text.strip():
            problems.append(f"{name}: no help text")
            continue
        default = action.default
        if default is None or default is False:
            continue  # nothing to state: no value unless given, or an off-by-default flag
        missing = [value for value in _shown(default) if value not in text]
        if "default" not in text or missing:
            problems.append(f"{name}: default {default!r} not stated in {text!r}")
    assert not problems, "\n".join(problems)


def test_help_renders_pairs_as_typed():
    parser = build_parser(DEFAULT_PROFILE)
    commands = next(action for action in parser._actions if isinstance(action, argparse._SubParsersAction))
    text = " ".join(commands.choices["evaluate"].format_help().split())
    assert "(default: 256x512)" in text and "(default: 1 64)" in text and "(default: 0)" in text


def test_help_states_the_training_overrides_default_and_every_flag_says_what_it_does():
    parser = build_parser(ELFNET_PROFILE)
    commands = next(action for action in parser._actions if isinstance(action, argparse._SubParsersAction))
    text = " ".join(commands.choices["train"].format_help().split())
    assert "--epochs EPOCHS passes over the dataset (default: the recipe's" in text
    assert "--seed SEED seed of the synthetic scenes" in text


def _run(*argv: str, stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "evidential_fusion.tool", *argv], cwd=REPO, stdout=stdout,
                          stderr=subprocess.PIPE, text=True, timeout=120)


def test_models_into_a_closed_pipe_stops_quietly():
    """``evidential-fusion models | head``: the reader has gone before the table is written."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # no reader: every write fails as it does once `head` has its lines
    try:
        done = _run("models", stdout=write_end)
    finally:
        os.close(write_end)
    assert done.returncode in (0, 141), done.stderr
    assert "Traceback" not in done.stderr and "BrokenPipeError" not in done.stderr, done.stderr


def test_models_with_a_pattern_that_matches_nothing_says_so(capsys):
    assert tool(["models", "nomatch*"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.splitlines() == [
        "evidential-fusion models: error: no model or weight set matches 'nomatch*'; evidential-fusion models "
        "lists them all"]
    assert tool(["models", "elfnet*"]) == 0 and "elfnet.reference_seed0" in capsys.readouterr().out


def test_no_weight_set_reads_trained_on_untrained(capsys):
    assert tool(["models"]) == 0
    listing = capsys.readouterr().out
    assert "trained on: nothing (untrained)" in listing
    for row in describe_weights():
        assert not row["trained_on"].startswith("untrained"), row
    assert "trained on: untrained" not in listing


def test_psmnet_fetch_help_names_the_command():
    done = subprocess.run([sys.executable, "-m", "evidential_fusion_backbones.psmnet", "--help"], cwd=REPO,
                          capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.startswith("usage: python -m evidential_fusion_backbones.psmnet ")


def test_demo_without_the_sample_extra_says_so_before_loading_the_model(monkeypatch, tmp_path, capsys):
    from evidential_fusion.tool import models

    def no_skimage(module: str, extra: str, feature: str):
        raise MissingOptionalDependencyError(f"{feature} needs the optional package 'skimage': "
                                             f"pip install evidential-fusion[{extra}]")

    def loading(*args, **kwargs):
        raise AssertionError("the model was loaded before the missing extra was reported")

    monkeypatch.setattr("evidential_fusion.data.bundled.import_optional", no_skimage)
    monkeypatch.setattr(models, "load_model", loading)
    assert tool(["demo", "-o", str(tmp_path / "demo.png"), "--device", "cpu"]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 1 and "skimage" in errors[0] and "evidential-fusion[sample]" in errors[0], errors


def test_the_example_labels_its_columns_with_units():
    spec = importlib.util.spec_from_file_location("elfnet_example", REPO / "examples" / "elfnet.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    header, row = example.table([("sttr", 9.259, 14199.891, 10186709.0)])
    assert header.split() == ["output", "EPE", "(px)", "mean", "aleatoric", "variance", "(px²)", "mean",
                              "epistemic", "variance", "(px²)"]
    assert row.split() == ["sttr", "9.259", "14199.891", "10186709.000"]
    assert len(row) == len(header)  # each number under its header


TINY_MODULE = '''
import torch
from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead, register_backbone
from evidential_fusion.registry import list_backbones


class Tiny(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.head = NIGHead(6, hidden_channels=4, num_layers=1)

    def forward(self, left, right, **unused):
        return BranchOutput(self.head(torch.cat([left, right], 1)))


if "first_hour_tiny" not in list_backbones():
    register_backbone("first_hour_tiny", Tiny)


def build() -> EvidentialFusion:
    return EvidentialFusion({"a": "first_hour_tiny", "b": "first_hour_tiny"})
'''


@pytest.fixture
def tiny_module(tmp_path, monkeypatch):
    """A two-branch composition a test can train in a second, as ``first_hour_pkg:build``."""
    (tmp_path / "first_hour_pkg.py").write_text(TINY_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    from evidential_fusion.registry import list_backbones, unregister_backbone

    if "first_hour_tiny" in list_backbones():
        unregister_backbone("first_hour_tiny")
    monkeypatch.delitem(sys.modules, "first_hour_pkg", raising=False)


def test_train_says_what_it_does_why_it_stopped_early_and_where_it_resumed(tiny_module, capsys):
    common = ["train", "--model", "first_hour_pkg:build", "--dataset", "synthetic", "--num-samples", "2",
              "--synthetic-size", "32x48", "--output-dir", "run", "--device", "cpu", "--epochs", "1"]
    assert tool([*common, "--max-steps", "5"]) == 0
    captured = capsys.readouterr()
    assert captured.out.splitlines()[0] == (
        "evidential-fusion train: model first_hour_pkg:build; data: synthetic (2 scenes of 32x48, disparities "
        "1-64 px, seed 0); device: cpu; log and checkpoints in run")
    errors = captured.err.splitlines()
    assert errors[0] == "training 2 steps (1 epoch of 2 steps, 1 samples per step, 2 samples) on cpu", errors
    assert errors[-1] == ("stopped at step 2, not max_steps 5: the run's 1 epoch of 2 steps ended first; for 5 "
                          "steps set epochs to 3 (--epochs 3) or give more samples"), errors
    assert tool([*common[:-1], "2", "--resume", "latest"]) == 0
    errors = capsys.readouterr().err.splitlines()
    assert errors[0] == (f"resuming from {Path('run') / 'checkpoints' / 'step_00000002.pt'} at step 2 (epoch 1) "
                         "of 4 steps (2 epochs of 2 steps, 1 samples per step, 2 samples) on cpu"), errors
    assert not any(line.startswith("stopped at step") for line in errors)  # no --max-steps: nothing cut short


def test_an_objective_names_its_logged_values_explicitly_beside_the_old_keys(tmp_path):
    from evidential_fusion.engine import TrainConfig, train
    from evidential_fusion.engine.trainer import BatchObjective

    sys.path.insert(0, str(REPO / "tests" / "engine"))
    try:
        from engine_toys import ToyObjective, build_model, train_dataset
    finally:
        sys.path.remove(str(REPO / "tests" / "engine"))

    class Terse:
        """The toy's loss, its error logged as ``epe`` and, explicitly, as ``epe_fused``."""

        def __init__(self) -> None:
            self.toy = ToyObjective()
            self.log_aliases = {"epe_fused": "epe", "absent_name": "not_logged"}

        def __call__(self, output, *targets):
            return self.toy(output, dict(zip(("disparity", "valid"), targets)))

    objective = BatchObjective(Terse(), keys=("disparity", "valid"))
    result = train(build_model(), objective, train_dataset(2), TrainConfig(epochs=1, batch_size=1, progress=False,
                                                                         output_dir=tmp_path))
    for record in result.history:
        assert record["epe_fused"] == record["epe"] and "absent_name" not in record


def _readme_python(title: str) -> str:
    """The first ```python block after the README heading ``title``."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text[text.index(f"\n{title}\n"):]
    return section[section.index("```python\n") + len("```python\n"):section.index("\n```", section.index("```python"))]


def test_the_readme_core_example_runs_as_written():
    names: dict = {}
    exec(compile(_readme_python("## The core in five lines"), "README core example", "exec"), names)
    assert names["fused"].delta.shape == (1, 32, 48) and torch.isfinite(names["loss"])


def test_the_readme_elfnet_example_runs_as_written_and_marks_its_download():
    code = _readme_python("## ELFNet")
    needing = [line for line in code.splitlines() if "elfnet_pretrain.tar" in line or "path/to" in line]
    assert needing and all(line.lstrip().startswith("#") for line in needing), needing  # not run; said why
    assert "# NEEDS A DOWNLOAD" in code
    names: dict = {}
    exec(compile(code, "README ELFNet example", "exec"), names)
    assert names["out"].disparity.shape == (1, 96, 128)
    assert torch.equal(names["official_outputs"](names["out"])["disp_pred"], names["out"].branches["sttr"].nig.delta)


def _make_recipe(target: str) -> list[str]:
    """The command lines of a Makefile target."""
    lines = (REPO / "Makefile").read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"{target}:"))
    recipe = []
    for line in lines[start + 1:]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip())
    return recipe


def test_make_test_runs_everything_with_durations_and_test_fast_leaves_out_the_slow_marker():
    assert "$(PY) -m pytest --durations=25" in _make_recipe("test-main")  # all tests, no -m filter
    assert not any("-m " in line and "slow" in line for line in _make_recipe("test-main"))
    fast = _make_recipe("test-fast")
    assert "$(VENV)/bin/ruff check ." in fast and '$(PY) -m pytest -m "not slow"' in fast


@pytest.mark.slow  # 5 s on the AMD kind: pytest's collection in a subprocess
def test_the_slow_marker_is_registered_and_deselects_the_slow_tests():
    """Collected (not run) with ``-m "not slow"`` under ``--strict-markers``: the torchrun run is left out, the
    quick tests of its file stay."""
    done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--collect-only",  # -q: addopts
                           "--strict-markers", "-m", "not slow", "tests/engine/test_distributed.py"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    collected = [line for line in done.stdout.splitlines() if "::" in line]
    assert "tests/engine/test_distributed.py::test_detect_launch_reads_torchrun_environment" in collected
    assert not any("test_torchrun_two_gloo" in line for line in collected), collected
    assert "(1 deselected)" in done.stdout


def test_one_cache_variable_moves_every_cache_folder(tmp_path, monkeypatch):
    from evidential_fusion.cache import CACHE_VARIABLE
    from evidential_fusion.data import photos
    from evidential_fusion_backbones.common.native import build as native_build
    from evidential_fusion_backbones.psmnet import weights

    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "cache"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    folders = {"psmnet": weights.default_cache_dir(), "photos": photos.cache_dir(), "native": native_build.cache_dir()}
    assert folders == {name: tmp_path / "cache" / name for name in folders}
    assert weights.CACHE_ENV == photos.CACHE_ENV == CACHE_VARIABLE  # what their error messages name
    monkeypatch.delenv(CACHE_VARIABLE)
    monkeypatch.setenv("XDG_CACHE_HOME", "")  # empty is unset, as the XDG specification says
    assert native_build.cache_dir() == Path.home() / ".cache" / "evidential_fusion" / "native"
