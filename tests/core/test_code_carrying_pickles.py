"""A pickle that carries code (a ``__reduce__`` calling a function) is refused as code, never called
corrupt, whichever of torch's ``weights_only`` refusals it meets (issue 28, defect 14): a global torch
does not allow, or one of a module it blocks outright (``os``/``posix``, ``subprocess``, ...)."""

from __future__ import annotations

import builtins
import os
import subprocess
from pathlib import Path

import pytest
import torch

from evidential_fusion.checkpoint import CheckpointError, load_safely


class Payload:
    """Unpickled without ``weights_only``, this would call ``function(*args)``."""

    def __init__(self, function, *args) -> None:
        self.function, self.args = function, args

    def __reduce__(self):
        return self.function, self.args


def payloads(marker: Path) -> dict[str, Payload]:
    return {"os.system": Payload(os.system, f"touch {marker}"),
            "subprocess.run": Payload(subprocess.run, ["touch", str(marker)]),
            "builtins.exec": Payload(builtins.exec, f"open({str(marker)!r}, 'w')")}


@pytest.mark.parametrize("name", ["os.system", "subprocess.run", "builtins.exec"])
def test_a_code_carrying_pickle_is_refused_as_code(tmp_path, name):
    marker = tmp_path / "PWNED"
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": {"w": torch.ones(1)}, "hook": payloads(marker)[name]}, path)
    with pytest.raises(CheckpointError) as caught:
        load_safely(path)
    message = str(caught.value)
    assert "contains code objects" in message and "refused for safety" in message, message
    assert "corrupt" not in message and "weights_only=False" not in message and "\n" not in message, message
    assert not marker.exists()
