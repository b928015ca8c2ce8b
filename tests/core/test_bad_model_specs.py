"""``--model package.module:function`` that is wrong in every way a user manages (issue 28, defects 8 and
9): each is one line on stderr naming the problem and the fix, exit 2, no traceback; and a plain
network (not a composition) named this way runs as a one-branch fusion."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from evidential_fusion.data.image_io import write_rgb
from evidential_fusion.model_file import resolve_model
from evidential_fusion.tool import as_composition
from evidential_fusion.tool import main as tool


@pytest.fixture
def pair(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A small pair in the current folder, and a module there that raises when imported."""
    rng = np.random.default_rng(0)
    for name in ("left.png", "right.png"):
        write_rgb(tmp_path / name, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    (tmp_path / "raises_on_import.py").write_text("raise RuntimeError('this module is broken')\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("raises_on_import", None)


CASES = {
    "raises_on_import:build": "importing the module 'raises_on_import'",
    "os:system": "is a built-in function of Python, not a model builder",
    "builtins:eval": "is a built-in function of Python, not a model builder",
    "trust_builders:build_raises": "building the model 'trust_builders:build_raises' failed (RuntimeError",
    "trust_builders:build_tensor_branch": "returned Tensor, not a BranchOutput",
}


@pytest.mark.parametrize("spec", list(CASES))
def test_a_bad_spec_is_one_line_and_exit_2(pair, capsys, spec):
    status = tool(["predict", "left.png", "right.png", "-o", "out", "--model", spec, "--device", "cpu"])
    captured = capsys.readouterr()
    errors = captured.err.splitlines()
    assert status == 2, captured.err
    assert len(errors) == 1 and CASES[spec] in errors[0] and "Traceback" not in captured.err, errors
    assert errors[0].startswith("evidential-fusion predict: error: ")
    assert not (pair / "out").exists() or not any((pair / "out").iterdir()), "something was written"


def test_a_plain_network_as_module_function_builds_as_one_branch():
    model = as_composition(resolve_model("evidential_fusion_backbones.pcwnet:build_pcwnet"))
    assert model.branch_names == ("pcwnet",)


def test_a_plain_network_as_module_function_predicts(pair, capsys):
    status = tool(["predict", "left.png", "right.png", "-o", "out", "--model", "trust_builders:TinyBranch",
                   "--device", "cpu"])
    assert status == 0, capsys.readouterr().err
    assert (pair / "out" / "left_disp.pfm").is_file()


def test_a_branch_named_like_an_attribute_is_refused_clearly():
    from torch import nn

    from evidential_fusion import EvidentialFusion

    with pytest.raises(ValueError, match="'branch' must be a Python identifier that is not an attribute"):
        EvidentialFusion({"branch": nn.Identity()})
