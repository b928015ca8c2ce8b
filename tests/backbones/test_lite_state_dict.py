"""A plain state dict of ELFNet-lite loads into the configuration the user named (issue 28, defect 15):
``--model elfnet_lite --checkpoint state.pt`` with ``{'state_dict': ...}`` (the format the tool's own
error suggests) used to be loaded into the full official configuration and refused for its shapes."""

from __future__ import annotations

import pytest
import torch

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.tool import main as tool
from evidential_fusion.zoo import create_model


@pytest.fixture(scope="module")
def lite_state(tmp_path_factory):
    """A randomly initialised ELFNet-lite and the ``{'state_dict': ...}`` file of its weights."""
    torch.manual_seed(1)
    model = create_model("elfnet_lite")
    path = tmp_path_factory.mktemp("lite") / "state.pt"
    torch.save({"state_dict": model.state_dict()}, path)
    return model, path


def test_a_plain_lite_state_dict_loads_into_elfnet_lite(lite_state):
    model, path = lite_state
    loaded = create_model("elfnet_lite", checkpoint_path=str(path))
    expected = model.state_dict()
    assert loaded.state_dict().keys() == expected.keys()
    assert all(torch.equal(value, expected[key]) for key, value in loaded.state_dict().items())


def test_a_plain_lite_state_dict_with_module_prefixes_loads_too(lite_state, tmp_path):
    model, _ = lite_state
    path = tmp_path / "parallel.pt"
    torch.save({"state_dict": {f"module.{key}": value for key, value in model.state_dict().items()}}, path)
    loaded = create_model("elfnet_lite", checkpoint_path=str(path))
    expected = model.state_dict()
    assert all(torch.equal(value, expected[key]) for key, value in loaded.state_dict().items())


def test_a_lite_state_dict_for_the_official_configuration_is_refused_in_one_line(lite_state):
    _, path = lite_state
    with pytest.raises(CheckpointError, match="elfnet_lite") as caught:
        create_model("elfnet", checkpoint_path=str(path))
    assert "\n" not in str(caught.value)


def test_predict_with_elfnet_lite_and_its_state_dict_runs(lite_state, tmp_path, capsys):
    import numpy as np

    from evidential_fusion.data.image_io import write_rgb

    _, path = lite_state
    rng = np.random.default_rng(0)
    for side in ("left", "right"):
        write_rgb(tmp_path / f"{side}.png", rng.integers(0, 256, (32, 64, 3), dtype=np.uint8))
    argv = ["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "-o", str(tmp_path / "out"),
            "--model", "elfnet_lite", "--checkpoint", str(path), "--device", "cpu"]
    assert tool(argv) == 0, capsys.readouterr().err
