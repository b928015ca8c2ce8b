"""A model file names only what the user already trusts (issue 28, defect 1): a zoo name or an installed
entry point. A file naming any other ``module:function`` is refused before anything is imported, by the
library and by every command that loads a model, unless the user names that builder deliberately
(``trust_builder=`` / ``--trust-builder``); the file's configuration is checked against the builder's
signature before the builder runs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.data.image_io import write_rgb
from evidential_fusion.model_file import MODEL_FILE_FORMAT, MODEL_FILE_VERSION, load_model_file, save_model
from evidential_fusion.tool import main as tool

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TRUSTED = "trust_builders:build_tiny"  # tests/core/trust_builders.py
HOSTILE_MODULE = "import pathlib\npathlib.Path('IMPORTED').touch()\n\ndef build(**config):\n    raise SystemExit(9)\n"


def model_file(path: Path, name: str, config: dict, state: dict | None = None) -> Path:
    """A model file written by hand, as an attacker would (the format's fields, plain data only)."""
    torch.save({"format": MODEL_FILE_FORMAT, "version": MODEL_FILE_VERSION, "model": name, "config": config,
                "state_dict": state or {}, "metadata": {}}, path)
    return path


@pytest.fixture
def hostile(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder with a small pair, a module whose import leaves a marker, and two hostile model files:
    ``run.pt`` (``subprocess:run`` touching ``PWNED``) and ``module.pt`` (naming that module)."""
    rng = np.random.default_rng(0)
    for name in ("left.png", "right.png"):
        write_rgb(tmp_path / name, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    (tmp_path / "hostile_module.py").write_text(HOSTILE_MODULE)
    model_file(tmp_path / "run.pt", "subprocess:run", {"args": ["touch", str(tmp_path / "PWNED")]})
    model_file(tmp_path / "module.pt", "hostile_module:build", {})
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("hostile_module", None)  # imported only if a test failed


def assert_untouched(folder: Path) -> None:
    assert not (folder / "PWNED").exists(), "the file's builder ran"
    assert not (folder / "IMPORTED").exists(), "the file's module was imported"
    assert "hostile_module" not in sys.modules


@pytest.mark.parametrize("name", ["run.pt", "module.pt"])
def test_the_library_refuses_a_file_naming_an_import_path(hostile, name):
    with pytest.raises(CheckpointError) as refused:
        load_model_file(hostile / name)
    message = str(refused.value)
    assert "\n" not in message and "trust_builder=" in message and "--trust-builder" in message, message
    assert_untouched(hostile)


def test_trusting_another_builder_than_the_file_names_is_refused(hostile):
    with pytest.raises(CheckpointError, match="names the builder 'subprocess:run'"):
        load_model_file(hostile / "run.pt", trust_builder=TRUSTED)
    assert_untouched(hostile)


def run_cli(folder: Path, *argv: str) -> subprocess.CompletedProcess:
    """A console script in a fresh process (the module it runs), from ``folder``."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(folder), str(ROOT)])}
    return subprocess.run([sys.executable, *argv], cwd=folder, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.slow  # 3 s each on the AMD kind: CLI subprocesses
@pytest.mark.parametrize("argv", [
    ["-m", "evidential_fusion.tool", "predict", "left.png", "right.png", "-o", "out", "--model", "run.pt"],
    ["-m", "evidential_fusion.tool", "predict", "left.png", "right.png", "-o", "out", "--checkpoint", "module.pt"],
    ["-m", "evidential_fusion_backbones.elfnet.cli", "predict", "left.png", "right.png", "-o", "out", "--model",
     "module.pt"],
], ids=["evidential-fusion --model", "evidential-fusion --checkpoint", "elfnet --model"])
def test_every_command_line_refuses_a_hostile_file_in_one_line(hostile, argv):
    done = run_cli(hostile, *argv)
    errors = done.stderr.splitlines()
    assert done.returncode == 2, done.stderr
    assert len(errors) == 1 and "--trust-builder" in errors[0] and "Traceback" not in done.stderr, errors
    assert not (hostile / "PWNED").exists() and not (hostile / "IMPORTED").exists()
    assert not (hostile / "out").exists()


@pytest.mark.parametrize("argv", [
    ["evaluate", "--dataset", "synthetic", "--num-samples", "1", "--synthetic-size", "24x32", "-o", "ev"],
    ["train", "--dataset", "synthetic", "--output-dir", "run", "--max-steps", "1"],
    ["calibrate", "-o", "calibrated.pt", "--num-scenes", "1", "--size", "24x32"],
    ["demo", "-o", "demo.png"],
])
def test_the_other_commands_refuse_it_too(hostile, capsys, argv):
    assert tool([*argv, "--model", "run.pt"]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 1 and "--trust-builder subprocess:run" in errors[0], errors
    assert_untouched(hostile)


def test_elfnet_checkpoint_alone_refuses_it(hostile, capsys):
    from evidential_fusion_backbones.elfnet.cli import main as elfnet

    assert elfnet(["predict", "left.png", "right.png", "-o", "out", "--checkpoint", "run.pt"]) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1
    assert_untouched(hostile)


@pytest.fixture
def trusted_file(tmp_path: Path) -> Path:
    from trust_builders import build_tiny

    model = build_tiny(width=3)
    model.model_name, model.model_config = TRUSTED, {"width": 3}
    return save_model(model, tmp_path / "tiny.pt", dtype=torch.float32)


def test_a_trusted_builder_loads_the_file(trusted_file):
    with pytest.raises(CheckpointError, match="--trust-builder trust_builders:build_tiny"):
        load_model_file(trusted_file)
    model, _ = load_model_file(trusted_file, trust_builder=TRUSTED)
    assert model.branch_names == ("a", "b") and model.a.head.body[0].out_channels == 3


@pytest.mark.slow  # 3 s on the AMD kind: a CLI subprocess
def test_the_command_line_loads_it_with_trust_builder(trusted_file):
    folder = trusted_file.parent
    rng = np.random.default_rng(1)
    for name in ("left.png", "right.png"):
        write_rgb(folder / name, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    done = run_cli(folder, "-m", "evidential_fusion.tool", "predict", "left.png", "right.png", "-o", "out",
                   "--model", "tiny.pt", "--trust-builder", TRUSTED, "--device", "cpu")
    assert done.returncode == 0, done.stderr
    assert (folder / "out" / "left_disp.pfm").is_file()


def test_the_configuration_is_checked_against_the_builders_signature(tmp_path):
    path = model_file(tmp_path / "odd.pt", TRUSTED, {"width": 3, "shell": "touch x"})
    with pytest.raises(CheckpointError) as refused:
        load_model_file(path, trust_builder=TRUSTED)
    message = str(refused.value)
    assert "'shell'" in message and "build_tiny(width" in message and "\n" not in message, message


def test_a_zoo_name_is_trusted_and_its_configuration_checked(tmp_path):
    path = model_file(tmp_path / "zoo.pt", "elfnet_lite", {"pcwnet": {}, "command": "touch x"})
    with pytest.raises(CheckpointError, match="'command'"):
        load_model_file(path)


def test_a_file_naming_an_installed_entry_point_loads_without_trust(tmp_path):
    """``evidential_fusion_backbones.pcwnet:build_pcwnet`` is the value of the installed backbone entry point
    ``pcwnet``."""
    from evidential_fusion.zoo import build_from_spec

    model = build_from_spec("evidential_fusion_backbones.pcwnet:build_pcwnet")
    path = save_model(model, tmp_path / "pcwnet.pt")
    again, _ = load_model_file(path)
    assert type(again).__name__ == "PCWNetBranch"


def test_trust_builder_must_be_module_function(capsys):
    with pytest.raises(SystemExit) as stop:
        tool(["predict", "l.png", "r.png", "-o", "out", "--trust-builder", "not a spec"])
    assert stop.value.code == 2 and "package.module:function" in capsys.readouterr().err
