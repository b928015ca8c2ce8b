"""Bad input to the ``elfnet`` tool: each case gives one line naming the problem and the fix, exit 2 (130
for Ctrl-C), no traceback and nothing written; small inputs run with a notice. The README's "Bad
inputs" table is rendered from these cases and their real answers:

    python tests/backbones/test_bad_inputs.py --write-readme     # after changing a message
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
START, END = "<!-- bad-inputs:start -->", "<!-- bad-inputs:end -->"


def write_constant_png(path: Path, height: int, width: int, value: int = 128) -> None:
    """A real constant-colour RGB PNG of any size, streamed row by row (no full image in memory)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    row = b"\x00" + bytes([value]) * (3 * width)
    compressor = zlib.compressobj(1)
    body = b"".join([compressor.compress(row) for _ in range(height)] + [compressor.flush()])
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", body) + chunk(b"IEND", b""))


def _write(path: Path, image: np.ndarray) -> None:
    cv2.imwrite(str(path), image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def make_workspace(root: Path) -> Path:
    """Every file the cases use, in ``root``."""
    from evidential_fusion.data import load_sample
    from evidential_fusion.data.pfm import write_pfm
    from evidential_fusion.model_file import MODEL_FILE_FORMAT, MODEL_FILE_VERSION
    from evidential_fusion_backbones.elfnet.pretrained import DEFAULT_MODEL, export_model, read_model_file

    motorcycle = load_sample("motorcycle")
    left = cv2.resize(motorcycle.left, (185, 125), interpolation=cv2.INTER_AREA)
    right = cv2.resize(motorcycle.right, (185, 125), interpolation=cv2.INTER_AREA)
    _write(root / "left.png", left)
    _write(root / "right.png", right)
    _write(root / "grey.png", cv2.cvtColor(right, cv2.COLOR_RGB2GRAY))
    _write(root / "thin_left.png", left[:, :1])
    _write(root / "thin_right.png", right[:, :1])
    write_constant_png(root / "big_left.png", 20000, 20000)
    write_constant_png(root / "big_right.png", 20000, 20000)
    payload = read_model_file(DEFAULT_MODEL)
    broken = {k: torch.full_like(v, float("nan")) if k.startswith("sttr.") and v.is_floating_point() else v
              for k, v in payload["state_dict"].items()}
    export_model(broken, payload["config"], root / "nan_sttr.pt")
    (root / "noise.pt").write_bytes(bytes(range(256)) * 40)
    torch.save({"state_dict": {}, "args": Opaque()}, root / "needs_code.pt")
    torch.save({"state_dict": {}, "hook": CallsSystem()}, root / "calls_system.pt")
    torch.save({"format": MODEL_FILE_FORMAT, "version": MODEL_FILE_VERSION, "model": "subprocess:run",
                "config": {"args": ["touch", "PWNED"]}, "state_dict": {}, "metadata": {}}, root / "hostile.pt")
    (root / "a_file").write_text("not a folder")
    for side, image in (("L", left), ("R", right)):  # a folder pair
        (root / "pairs" / side).mkdir(parents=True)
        _write(root / "pairs" / side / "left.png", image)
    _write(root / "left_disp.png", right)  # a right image named as left.png's disparity output
    (root / "used_run").mkdir()
    (root / "used_run" / "log.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    (root / "picture.png").mkdir()
    os.symlink("loop.png", root / "loop.png")  # a link that leads back to itself
    (root / "taken" / "left_disp.png").mkdir(parents=True)
    for name, truth in (("no_truth", None), ("nan_truth", np.full((125, 185), np.nan, np.float32))):
        scene = root / name / "trainingQ" / "Scene"
        scene.mkdir(parents=True)
        _write(scene / "im0.png", left)
        _write(scene / "im1.png", right)
        if truth is not None:
            write_pfm(scene / "disp0GT.pfm", truth)
    return root


class Opaque:
    """Pickled into a checkpoint: loading it would need this class's code."""


class CallsSystem:
    """Pickled into a checkpoint: unpickling it without ``weights_only`` would call ``os.system``."""

    def __reduce__(self) -> tuple:
        return os.system, ("touch PWNED",)


@dataclass(frozen=True)
class Case:
    """One row of the table: what was tried (the command line) and what must come back."""

    tried: str
    argv: str
    status: int
    fragment: str
    creates: str | None = None  # a path the run must not create (nothing half-written)

    def args(self) -> list[str]:
        return self.argv.split()


CASES = (
    Case("a 20000×20000 pair (1.2 MB PNGs)", "predict big_left.png big_right.png -o out_big", 2,
         "would need about", creates="out_big"),
    Case("a checkpoint whose STTR weights are NaN", "predict left.png right.png -o out_nan --checkpoint nan_sttr.pt",
         2, "branch 'sttr' produced non-finite values", creates="out_nan"),
    Case("an output name taken by a folder", "predict left.png right.png -o taken", 2,
         "a folder of that name exists", creates="taken/left_disp.pfm"),
    Case("an output folder that is an input folder", "predict pairs/L pairs/R -o pairs/L", 2,
         "is the input folder", creates="pairs/L/left_disp.png"),
    Case("an output that would replace an input image", "predict left.png left_disp.png -o .", 2,
         "would replace the input image", creates="left_disp.pfm"),
    Case("a symbolic-link loop as the left image", "predict loop.png right.png -o out_loop", 2,
         "is a symbolic-link loop", creates="out_loop"),
    Case("an empty output folder", "predict left.png right.png --output=", 2, "must name a path"),
    Case("a disparity colour scale of 0", "predict left.png right.png -o out_color --max-disparity-color 0", 2,
         "must be > 0", creates="out_color"),
    Case("a scale that leaves less than 16 pixels a side",
         "predict left.png right.png -o out_tiny --scale 1e-9", 2, "pixels a side that a scaled run keeps",
         creates="out_tiny"),
    Case("a grey left image and a colour right one", "predict grey.png right.png -o out_grey", 2,
         "is greyscale but", creates="out_grey"),
    Case("a checkpoint of random bytes", "predict left.png right.png -o out_noise --checkpoint noise.pt", 2,
         "corrupt, truncated or not a PyTorch checkpoint", creates="out_noise"),
    Case("a backbone with a checkpoint of random bytes",
         "predict left.png right.png -o out_pcw --model pcwnet --checkpoint noise.pt", 2,
         "corrupt, truncated or not a PyTorch checkpoint", creates="out_pcw"),
    Case("a checkpoint that needs code to unpickle",
         "predict left.png right.png -o out_code --checkpoint needs_code.pt", 2, "which would run code",
         creates="out_code"),
    Case("a checkpoint whose pickle calls os.system",
         "predict left.png right.png -o out_system --checkpoint calls_system.pt", 2, "contains code objects",
         creates="PWNED"),
    Case("a model file naming subprocess:run with arguments that would create a file",
         "predict left.png right.png -o out_run --model hostile.pt", 2, "--trust-builder subprocess:run",
         creates="PWNED"),
    Case("a built-in function as the model", "predict left.png right.png -o out_builtin --model os:system", 2,
         "is a built-in function", creates="out_builtin"),
    Case("a negative sample limit", "evaluate --limit -1 -o out_eval", 2, "must be >= 1"),
    Case("an empty evaluation folder", "evaluate --output=", 2, "the output folder is empty"),
    Case("a zero scale", "evaluate --scale 0 -o out_eval", 2, "must be > 0"),
    Case("a zero demo scale", "demo --scale 0", 2, "must be > 0"),
    Case("a demo picture whose name is a folder", "demo -o picture.png", 2, "a folder of that name exists"),
    Case("a training folder that is a file", "train --dataset synthetic --output-dir a_file", 2,
         "is not a folder"),
    Case("a training folder that holds a run", "train --dataset synthetic --output-dir used_run", 2,
         "--overwrite"),
    Case("zero calibration scenes", "calibrate --output c.pt --num-scenes 0", 2, "must be a whole number >= 1",
         creates="c.pt"),
    Case("zero calibration threads", "calibrate --output c.pt --threads 0", 2, "must be a whole number >= 1",
         creates="c.pt"),
    Case("zero pixels per calibration image", "calibrate --output c.pt --pixels-per-image 0", 2,
         "must be a whole number >= 1", creates="c.pt"),
    Case("a calibrated model file written over an image", "calibrate --output left.png --num-scenes 1 --size 128x160",
         2, "is not a model file"),
    Case("a MiddEval3 tree without ground truth", "evaluate --dataset middlebury --root no_truth -o out_mb", 2,
         "expected disp0GT.pfm"),
    Case("ground truth that is all NaN", "evaluate --dataset middlebury --root nan_truth -o out_nan_gt --no-plots",
         2, "has a valid ground-truth pixel", creates="out_nan_gt/metrics.json"),
    Case("a crop larger than the image", "evaluate --crop 1000x1000 -o out_big_crop --no-plots", 2,
         "is larger than the image", creates="out_big_crop"),
    Case("a 20×20 crop (below STTR's 121×121)",
         "evaluate --crop 20x20 -o out_crop --no-plots --model elfnet_lite.synthetic", 0,
         "padded (edge replication) and the outputs cropped back"),
    Case("a 1-pixel-wide pair", "predict thin_left.png thin_right.png -o out_thin --model elfnet_lite.synthetic", 0,
         "padded (edge replication) and the outputs cropped back"),
)


def answer_line(stdout: str, stderr: str, case: Case) -> str:
    """The line that answers the case: the error line, or the notice of a run that succeeds."""
    lines = [line for line in (stderr + stdout).splitlines() if case.fragment in line]
    return lines[0] if lines else ""


def normalise(line: str) -> str:
    """The answer without what changes from machine to machine (free memory, the scale that fits)."""
    line = re.sub(r"[0-9.]+ GB is free", "N GB is free", line)
    line = re.sub(r"object [\w.]*\.Opaque", "object Opaque", line)  # __main__ or the test module
    line = re.sub(r"--scale [0-9.e-]+ --output-size processed", "--scale S --output-size processed", line)
    return re.sub(r"--scale [0-9.e-]+ or less", "--scale S or less", line)


def run_tool(argv: list[str]) -> int:
    """``elfnet ARGV`` in this process; its exit status (argparse's errors exit through SystemExit)."""
    from evidential_fusion_backbones.elfnet.cli import main

    try:
        return main(argv)
    except SystemExit as stop:
        return int(stop.code or 0)


def run_case(case: Case, workspace: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.chdir(workspace)
    status = run_tool(case.args())
    captured = capsys.readouterr()
    line = answer_line(captured.out, captured.err, case)
    assert status == case.status, (case.tried, status, captured.err)
    assert line, (case.tried, captured.out, captured.err)
    if case.status:
        errors = captured.err.splitlines()
        assert len(errors) == 1 and errors[0].startswith("elfnet ") and "Traceback" not in captured.err, errors
    if case.creates:
        assert not (workspace / case.creates).exists(), f"{case.tried}: {case.creates} was written"
    return normalise(line)


def render_table(answers: dict[str, str]) -> str:
    rows = ["| what was tried | command | what the tool answers |", "|---|---|---|"]
    for case in CASES:
        answer = answers[case.tried].replace("|", "\\|")
        rows.append(f"| {case.tried} | `elfnet {case.argv}` | {answer} (exit {case.status}) |")
    return "\n".join(rows)


def readme_table() -> str:
    text = README.read_text()
    return text[text.index(START) + len(START):text.index(END)].strip()


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    folder = make_workspace(tmp_path_factory.mktemp("bad_inputs"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.slow  # 21 s: every README bad input through the tool (with its fixture)
def test_each_bad_input_is_answered_in_one_line_and_the_readme_table_is_true(workspace, capsys, monkeypatch):
    answers = {case.tried: run_case(case, workspace, capsys, monkeypatch) for case in CASES}
    assert readme_table() == render_table(answers), "README's bad-inputs table is stale: python " \
        "tests/backbones/test_bad_inputs.py --write-readme"


def test_the_huge_pair_is_refused_fast_and_small(workspace):
    """In a fresh process: refused within 10 s with a peak RSS under 2 GB, nothing written."""
    script = ("import resource; from evidential_fusion_backbones.elfnet.cli import main; "
              "code = main(['predict', 'big_left.png', 'big_right.png', '-o', 'out_big_fresh']); "
              "print(code, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)")
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", script], cwd=workspace, capture_output=True, text=True, timeout=60)
    seconds = time.perf_counter() - started  # the whole process: start-up, model, headers, estimate
    code, peak = done.stdout.splitlines()[-1].split()
    assert int(code) == 2 and "would need about" in done.stderr
    assert seconds < 10 and int(peak) < 2 * 2**30, (seconds, peak)
    assert not (workspace / "out_big_fresh").exists()


@pytest.mark.parametrize("command", ["predict", "train"])
def test_ctrl_c_exits_130_with_one_line(workspace, capsys, monkeypatch, command):
    from evidential_fusion.tool import predict, train
    from evidential_fusion_backbones.elfnet import cli

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.chdir(workspace)
    monkeypatch.setattr(predict, "predict_files", interrupted)
    monkeypatch.setattr(train, "training_dataset", interrupted)
    argv = {"predict": ["predict", "left.png", "right.png", "-o", "out_ctrl_c"],
            "train": ["train", "--dataset", "synthetic", "--output-dir", "run_ctrl_c"]}[command]
    assert cli.main(argv) == 130
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 1 and errors[0].startswith(f"elfnet {command}: interrupted")
    if command == "train":
        assert "no checkpoint was written yet" in errors[0]


def _write_readme(workspace_root: Path) -> None:
    import contextlib
    import io

    workspace = make_workspace(workspace_root)
    answers = {}
    os.chdir(workspace)
    for case in CASES:
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            run_tool(case.args())
        answers[case.tried] = normalise(answer_line(out.getvalue(), err.getvalue(), case))
    text = README.read_text()
    head, tail = text.split(START)[0], text.split(END)[1]
    README.write_text(f"{head}{START}\n{render_table(answers)}\n{END}{tail}")


if __name__ == "__main__" and sys.argv[1:] == ["--write-readme"]:
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        _write_readme(Path(folder))


def test_help_says_which_weights_run_without_a_checkpoint(capsys):
    assert run_tool(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "Without --model or --checkpoint the commands run the project's default model" in text
    assert "untrained reference weights" in text and "Without --checkpoint the weights are the untrained" not in text
