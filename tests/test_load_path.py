"""Loading a model for a command passes through the core's modules in one direction (issue 25).

The call path of ``tool.models.load_model`` is recorded with ``sys.setprofile``: a *re-entry* is a call
into a core module that is already on the stack below another core module (``zoo → model_file → zoo``),
the path turning back. Adapter frames (``backbones/``) and torch's are transparent: only the core's
modules are counted.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import pytest

import evidential_fusion
from evidential_fusion.tool import models
from evidential_fusion.tool.app import DEFAULT_PROFILE

CORE = str(Path(evidential_fusion.__file__).resolve().parent) + "/"
SHIPPED_FILE = Path(__file__).resolve().parents[1] / "backbones" / "elfnet" / "psm_photo" / "elfnet_psm_photo.pt"


def re_entries(load: Callable[[], object]) -> tuple[list[str], set[str]]:
    """(each re-entry as ``a -> ... -> a``, the core modules entered) while ``load()`` runs."""
    stack: list[str | None] = []
    turns: list[str] = []
    entered: set[str] = set()

    def core_module(frame) -> str | None:
        name = frame.f_code.co_filename
        if not name.startswith(CORE) or frame.f_code.co_name == "<module>":  # imports are not the path
            return None
        return name[len(CORE):]

    def profiler(frame, event, _arg) -> None:
        if event == "call":
            module = core_module(frame)
            below = [m for m in stack if m is not None]
            if module is not None and (not below or below[-1] != module):
                entered.add(module)
                if module in below:
                    turns.append(" -> ".join([*below[below.index(module):], module]))
            stack.append(module)
        elif event == "return" and stack:
            stack.pop()

    previous = sys.getprofile()
    sys.setprofile(profiler)
    try:
        load()
    finally:
        sys.setprofile(previous)
    return turns, entered


def test_the_tracer_sees_a_path_that_turns_back():
    # control: functions compiled as if they were in zoo.py and model_file.py, calling zoo → model_file → zoo
    namespace: dict = {}
    exec(compile("def inner():\n    return 1\ndef outer():\n    return middle()\n", CORE + "zoo.py", "exec"), namespace)
    exec(compile("def middle():\n    return inner()\n", CORE + "model_file.py", "exec"), namespace)
    turns, entered = re_entries(namespace["outer"])
    assert turns == ["zoo.py -> model_file.py -> zoo.py"] and entered == {"zoo.py", "model_file.py"}


@pytest.mark.parametrize("spec", [None, "elfnet_lite.synthetic", "psmnet.kitti2015", str(SHIPPED_FILE)],
                         ids=["default", "zoo-name", "downloaded-weights", "model-file"])
def test_loading_a_model_never_turns_back_into_a_module_it_left(spec, capsys):
    turns, entered = re_entries(lambda: models.load_model(DEFAULT_PROFILE, spec, None))
    assert {"tool/models.py", "zoo.py"} <= entered
    assert turns == []
