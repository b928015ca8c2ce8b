"""Issue 28, defects 16 and 11: the command line's details (a symbolic-link loop, an empty ``-o``, a
colour scale of 0, a crop larger than the image, a scale below the model's minimum size) and a full or
read-only disk, each one line on stderr with exit 2 and nothing written, through the tool's ``main`` in
this process with a tiny registered backbone."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest
import torch
from engine_toys import PairHead, run_tool

from evidential_fusion import EvidentialFusion
from evidential_fusion.data.image_io import write_rgb
from evidential_fusion.registry import list_backbones, register_backbone, unregister_backbone
from evidential_fusion.zoo import register_model, unregister_model

TINY = "issue28_cli_tiny"
SIXTEEN = "issue28_cli_min20"  # a backbone whose smallest input is 20x20 (above the 16-pixel floor)
FUSION = "issue28_cli_fusion"




class Sixteen(PairHead):
    min_input_size = (20, 20)


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    """The tiny backbones registered, a pair L/a.png, R/a.png (24x32) in a fresh working folder."""
    for name, builder in ((TINY, PairHead), (SIXTEEN, Sixteen)):
        if name not in list_backbones():
            register_backbone(name, builder)
    register_model(FUSION, lambda: EvidentialFusion({"a": PairHead(), "b": PairHead()}), force=True)
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        write_rgb(tmp_path / side / "a.png", rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    yield tmp_path
    unregister_backbone(TINY)
    unregister_backbone(SIXTEEN)
    unregister_model(FUSION)




def one_error(capsys, *fragments: str) -> str:
    """The one error line on stderr (train's progress lines aside), holding every fragment."""
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert all(fragment in errors[0] for fragment in fragments), errors
    return errors[0]


def files(folder) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


PREDICT = ["predict", "L/a.png", "R/a.png", "--model", TINY, "--device", "cpu"]


# ----------------------------------------------------------------------------- defect 16
def test_a_symbolic_link_loop_is_called_one(tiny, capsys):
    os.symlink("loop.png", tiny / "loop.png")
    before = files(tiny)
    assert run_tool(["predict", "loop.png", "R/a.png", "-o", "out", "--model", TINY]) == 2
    one_error(capsys, "loop.png", "symbolic-link loop")
    assert files(tiny) == before


def test_an_empty_output_path_is_refused(tiny, capsys):
    before = files(tiny)
    assert run_tool([*PREDICT, "-o", ""]) == 2
    one_error(capsys, "--output", "empty")
    assert files(tiny) == before


@pytest.mark.parametrize("value", ["0", "-3"])
def test_a_disparity_colour_scale_of_zero_or_less_is_refused(tiny, capsys, value):
    assert run_tool([*PREDICT, "-o", "out", "--max-disparity-color", value]) == 2
    one_error(capsys, "--max-disparity-color", "> 0")
    assert not (tiny / "out").exists()


def test_a_scale_that_leaves_less_than_16_pixels_a_side_is_refused_with_the_smallest_that_works(tiny, capsys):
    before = files(tiny)
    assert run_tool(["predict", "L/a.png", "R/a.png", "-o", "out", "--model", SIXTEEN, "--scale", "1e-9"]) == 2
    line = one_error(capsys, "--scale", "1x1", "16 pixels")
    assert files(tiny) == before
    smallest = line.split("--scale ")[-1].split()[0].rstrip(";,")
    assert run_tool(["predict", "L/a.png", "R/a.png", "-o", "out", "--model", SIXTEEN, "--scale", smallest]) == 0
    assert "padded" in capsys.readouterr().out  # 16x21: below the model's 20x20, so padded, not refused


def test_a_crop_larger_than_the_image_is_refused_naming_its_size(tiny, capsys):
    assert run_tool(["evaluate", "--dataset", "synthetic", "--num-samples", "1", "--synthetic-size", "24x32",
                "--crop", "48x32", "--model", FUSION, "--device", "cpu", "-o", "eval", "--no-plots"]) == 2
    one_error(capsys, "crop 48x32", "24x32")
    assert not (tiny / "eval").exists() or files(tiny / "eval") == []


# ----------------------------------------------------------------------------- defect 11
def _disk_full(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES])
def test_predict_on_a_full_or_read_only_disk_says_so_in_one_line_and_keeps_what_was_there(
        tiny, capsys, monkeypatch, code):
    assert run_tool([*PREDICT, "-o", "out"]) == 0
    before = {name: (tiny / "out" / name).read_bytes() for name in files(tiny / "out")}
    capsys.readouterr()

    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", fail)
    assert run_tool([*PREDICT, "-o", "out"]) == 2
    one_error(capsys, "out", "full" if code in (errno.ENOSPC, errno.EDQUOT) else "not writable")
    assert {name: (tiny / "out" / name).read_bytes() for name in files(tiny / "out")} == before  # no temporary


def test_train_on_a_full_disk_says_so_in_one_line(tiny, capsys, monkeypatch):
    def chained(*args, **kwargs):  # as torch's writer reports it: a RuntimeError over the OSError
        try:
            _disk_full()
        except OSError as err:
            raise RuntimeError("[enforce fail at inline_container.cc] PytorchStreamWriter failed writing") from err

    monkeypatch.setattr(torch, "save", chained)
    assert run_tool(["train", "--model", TINY, "--dataset", "synthetic", "--num-samples", "2",
                     "--synthetic-size", "24x32", "--output-dir", "run", "--checkpoint-every", "1", "--max-steps", "1",
                     "--device", "cpu"]) == 2
    one_error(capsys, "run", "disk is full")
    assert not [p for p in (tiny / "run").rglob("*.tmp")]


def test_calibrate_and_demo_on_a_full_disk_say_so_in_one_line(tiny, capsys, monkeypatch):
    monkeypatch.setattr(os, "fsync", _disk_full)
    assert run_tool(["calibrate", "--model", FUSION, "--num-scenes", "1", "--size", "24x32", "--disparity", "1", "4",
                "--pixels-per-image", "50", "-o", "c.pt"]) == 2
    one_error(capsys, "c.pt", "disk is full")
    assert not (tiny / "c.pt").exists() and not list(tiny.glob(".c.pt.*"))
    import skimage  # noqa: F401  (the demo reads the bundled pair; the test extra installs scikit-image)
    monkeypatch.setattr(os, "fsync", _disk_full)
    assert run_tool(["demo", "--model", FUSION, "--scale", "0.1", "--device", "cpu", "-o", "d.png"]) == 2
    one_error(capsys, "d.png", "disk is full")
    assert not (tiny / "d.png").exists() and not list(tiny.glob(".d.png.*"))


def test_evaluate_on_a_full_disk_says_so_in_one_line(tiny, capsys, monkeypatch):
    monkeypatch.setattr(os, "fsync", _disk_full)
    assert run_tool(["evaluate", "--dataset", "synthetic", "--num-samples", "1", "--synthetic-size", "24x32",
                "--model", FUSION, "--device", "cpu", "-o", "eval", "--no-plots"]) == 2
    one_error(capsys, "eval", "disk is full")
    written = list((tiny / "eval").rglob("*")) if (tiny / "eval").exists() else []
    assert written == []  # no output and no temporary


def test_a_denied_write_of_a_temporary_is_called_not_writable(tiny, capsys, monkeypatch):
    import tempfile

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(tiny / ".c.pt.abcdefgh.tmp"))

    with monkeypatch.context() as patch:
        patch.setattr(tempfile, "mkstemp", denied)  # the temporary beside calibrate's output
        assert run_tool(["calibrate", "--model", FUSION, "--num-scenes", "1", "--size", "24x32", "--disparity", "1",
                         "4", "--pixels-per-image", "50", "-o", "c.pt"]) == 2
    one_error(capsys, "cannot write", "not writable")


def test_a_denied_read_is_not_called_a_denied_write(tiny, capsys, monkeypatch):
    # an input the process may not read (simulated: the suite may run as root, who reads any file)
    import builtins
    import io

    import numpy as np

    denied = os.path.abspath(tiny / "L" / "a.png")

    def refusing(original):
        def call(file, *args, **kwargs):
            if isinstance(file, (str, os.PathLike)) and os.path.abspath(os.fspath(file)) == denied:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), denied)
            return original(file, *args, **kwargs)
        return call

    for owner, name in ((np, "fromfile"), (builtins, "open"), (io, "open")):
        monkeypatch.setattr(owner, name, refusing(getattr(owner, name)))
    assert run_tool([*PREDICT, "-o", "out"]) == 2
    error = capsys.readouterr().err
    assert "not writable" not in error and len(error.strip().splitlines()) == 1
    assert "a.png" in error and "permission" in error.lower()
