"""Issue 28, defect 5: the memory guard counts what a run on image files allocates besides the model
(the full-size decode, the maps and files at the size they are written), honours RLIMIT_AS and the
cgroup limit besides MemAvailable, and a suggested ``--scale`` (with ``--output-size processed`` where
only the outputs at the input's size stand in the way) is one that then passes the same check."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from evidential_fusion.data.image_io import read_rgb, reduction_for, write_rgb
from evidential_fusion.engine import memory
from evidential_fusion.engine.memory import (
    DECODE_BYTES_PER_PIXEL,
    ENCODE_BYTES_PER_PIXEL,
    MAP_BYTES_PER_PIXEL,
    MemoryBudgetError,
    address_space_room,
    cgroup_free_bytes,
    check_inference_memory,
    estimate_host_bytes,
)
from evidential_fusion.engine.predict import PROCESSED_OUTPUT_OPTION, read_resized

GB = 2**30
ROOT = Path(__file__).resolve().parents[2]


def declared_model(bytes_per_pixel: int = 1000) -> nn.Module:
    model = nn.Conv2d(3, 4, 1)
    model.inference_bytes_per_pixel = bytes_per_pixel
    return model


@pytest.fixture
def free(monkeypatch):
    """Set what ``available_bytes`` reports, per test."""
    room = {"bytes": 0}
    monkeypatch.setattr(memory, "available_bytes", lambda device="cpu": room["bytes"])
    return room


def test_the_address_space_limit_bounds_what_is_available(monkeypatch):
    monkeypatch.setattr(memory, "_mem_available", lambda: 100 * GB)
    monkeypatch.setattr(memory, "cgroup_free_bytes", lambda: None)
    monkeypatch.setattr(memory, "_rlimit_as", lambda: 4 * GB)
    monkeypatch.setattr(memory, "_address_space_in_use", lambda: 3 * GB)
    assert memory.available_bytes("cpu") == GB
    monkeypatch.setattr(memory, "_rlimit_as", lambda: None)  # unlimited: MemAvailable
    assert memory.available_bytes("cpu") == 100 * GB


def test_the_real_address_space_limit_is_read():
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    room = address_space_room()
    assert room is None if soft == resource.RLIM_INFINITY else 0 <= room <= soft


def test_cgroup_v1_and_v2_limits_are_read(tmp_path, monkeypatch):
    v2, v1 = tmp_path / "v2", tmp_path / "v1"
    v2.mkdir(), v1.mkdir()
    (v2 / "memory.max").write_text("max\n")
    (v1 / "memory.limit_in_bytes").write_text(f"{8 * GB}\n")
    (v1 / "memory.usage_in_bytes").write_text(f"{3 * GB}\n")
    assert cgroup_free_bytes(v2, v1) == 5 * GB
    (v1 / "memory.limit_in_bytes").write_text("9223372036854771712\n")  # v1's "no limit"
    assert cgroup_free_bytes(v2, v1) is None
    (v2 / "memory.max").write_text(f"{2 * GB}\n")
    (v2 / "memory.current").write_text(f"{GB}\n")
    assert cgroup_free_bytes(v2, v1) == GB
    monkeypatch.setattr(memory, "_mem_available", lambda: 100 * GB)
    monkeypatch.setattr(memory, "_rlimit_as", lambda: None)
    monkeypatch.setattr(memory, "cgroup_free_bytes", lambda: cgroup_free_bytes(v2, v1))
    assert memory.available_bytes("cpu") == GB


def test_the_decode_and_the_outputs_at_the_input_size_are_counted(free):
    """The issue's 5000² pair at --scale 0.03 peaked at 3.0 GB, about 120 bytes per input pixel; the old
    estimate (the model at 150x150 only) let it pass with far less free."""
    model = declared_model()
    free["bytes"] = 2 * GB
    check_inference_memory(model, 150, 150, current_scale=0.03)  # without the input size: passes
    assert estimate_host_bytes((5000, 5000)) >= 3.0e9
    with pytest.raises(MemoryBudgetError, match="no --scale fits"):
        check_inference_memory(model, 150, 150, current_scale=0.03, input_size=(5000, 5000))


def test_a_suggested_scale_passes_the_same_check(free):
    model = declared_model(16_384)
    free["bytes"] = estimate_host_bytes((4000, 4000)) + 2 * 10**9  # the outputs fit, the model at 1x does not
    with pytest.raises(MemoryBudgetError) as refusal:
        check_inference_memory(model, 4000, 4000, input_size=(4000, 4000))
    suggested = float(str(refusal.value).split("--scale ")[1].split()[0])
    size = round(4000 * suggested)
    assert check_inference_memory(model, size, size, current_scale=suggested, input_size=(4000, 4000)) <= free["bytes"]
    larger = round(4000 * (suggested + 0.02))
    with pytest.raises(MemoryBudgetError):  # and it is about the largest that does
        check_inference_memory(model, larger, larger, current_scale=suggested + 0.02, input_size=(4000, 4000))


def test_a_suggestion_from_a_scaled_run_passes_too(free):
    model = declared_model(16_384)
    free["bytes"] = 10**9
    with pytest.raises(MemoryBudgetError) as refusal:
        check_inference_memory(model, 2000, 2000, current_scale=0.5)
    suggested = float(str(refusal.value).split("--scale ")[1].split()[0])
    assert suggested < 0.5
    size = round(4000 * suggested)
    check_inference_memory(model, size, size, current_scale=suggested)


def test_a_reduced_decode_is_chosen_only_where_it_keeps_the_run_size(tmp_path):
    assert reduction_for((20000, 20000), (1320, 1320)) == 8
    assert reduction_for((20000, 20000), (2600, 2600)) == 4
    assert reduction_for((27, 27), (14, 14)) == 1  # 27 // 2 = 13 < 14
    assert reduction_for((100, 100), (100, 100)) == 1
    image = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    write_rgb(tmp_path / "a.png", image)
    assert read_rgb(tmp_path / "a.png", 4).shape == (16, 24, 3)
    np.testing.assert_array_equal(read_rgb(tmp_path / "a.png", 1), image)
    resized = read_resized([tmp_path / "a.png"], (64, 96), (10, 15))
    assert resized.shape == (1, 10, 15, 3) and resized.dtype == np.uint8
    with pytest.raises(ValueError, match="reduce"):
        read_rgb(tmp_path / "a.png", 3)


def tiny_fusion(bytes_per_pixel: int | None = None) -> nn.Module:
    """Two one-layer evidential branches on the stacked pair, fused (declaring ``bytes_per_pixel``)."""
    from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead

    class Tiny(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.head = NIGHead(6, hidden_channels=4, num_layers=0)

        def forward(self, left, right, **unused):
            return BranchOutput(self.head(torch.cat([left, right], 1)))

    model = EvidentialFusion({"a": Tiny(), "b": Tiny()})
    if bytes_per_pixel is not None:
        model.inference_bytes_per_pixel = bytes_per_pixel
    return model


def test_predict_refuses_and_then_runs_at_its_suggested_scale(tmp_path, monkeypatch, capsys):
    from evidential_fusion.tool import main as tool
    from evidential_fusion.zoo import register_model, unregister_model

    register_model("issue28_memory_tiny", tiny_fusion, force=True)
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    for side in ("L", "R"):
        write_rgb(tmp_path / f"{side}.png", rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    model_part = memory.estimate_inference_bytes(tiny_fusion(), 96, 128)
    room = estimate_host_bytes((96, 128), file_bytes=(tmp_path / "L.png").stat().st_size) + model_part // 4
    monkeypatch.setattr(memory, "available_bytes", lambda device="cpu": room)
    argv = ["predict", "L.png", "R.png", "-o", "out", "--model", "issue28_memory_tiny", "--device", "cpu"]
    try:
        assert tool(argv) == 2
        errors = capsys.readouterr().err.strip().splitlines()
        assert len(errors) == 1 and "--scale" in errors[0] and not (tmp_path / "out").exists(), errors
        suggested = errors[0].split("--scale ")[1].split()[0]
        assert 0 < float(suggested) <= 0.5
        assert tool([*argv, "--scale", suggested]) == 0
        assert np.load(tmp_path / "out" / "L_aleatoric.npy").shape == (96, 128)
    finally:
        unregister_model("issue28_memory_tiny")


def suggested_options(message: str) -> list[str]:
    """The options a refusal suggests: ``--scale S`` and, where it names it, ``--output-size processed``."""
    found = re.search(r"use (--scale [0-9.e-]+(?: --output-size processed)?)", message)
    assert found, message
    return found[1].split()


def test_the_outputs_are_counted_at_the_size_they_are_written(free):
    assert estimate_host_bytes((20000, 20000), 2, 1000, output_size=(100, 200)) == (
        1000 + 20000**2 * DECODE_BYTES_PER_PIXEL + 100 * 200 * (2 * MAP_BYTES_PER_PIXEL + ENCODE_BYTES_PER_PIXEL))
    model = declared_model()
    free["bytes"] = 3 * GB  # the decode at 20000² fits, the maps at 20000² do not
    with pytest.raises(MemoryBudgetError):
        check_inference_memory(model, 200, 200, current_scale=0.01, input_size=(20000, 20000))
    check_inference_memory(model, 200, 200, current_scale=0.01, input_size=(20000, 20000), processed_outputs=True)


def test_where_only_processed_outputs_fit_the_suggestion_names_them_and_passes(free):
    model, full = declared_model(16_384), (20000, 20000)
    free["bytes"] = 3 * GB
    with pytest.raises(MemoryBudgetError) as refusal:
        check_inference_memory(model, *full, input_size=full, processed_option=PROCESSED_OUTPUT_OPTION)
    message = str(refusal.value)
    assert "no --scale fits with the outputs at the input's size 20000x20000" in message
    options = suggested_options(message)
    assert options[2:] == ["--output-size", "processed"], message
    scale = float(options[1])
    size = round(20000 * scale)
    assert check_inference_memory(model, size, size, current_scale=scale, input_size=full,
                                  processed_outputs=True) <= free["bytes"]  # the same check passes
    larger = round(20000 * scale * 1.05)
    with pytest.raises(MemoryBudgetError):  # and it is about the largest that does
        check_inference_memory(model, larger, larger, current_scale=scale * 1.05, input_size=full,
                               processed_outputs=True)
    with pytest.raises(MemoryBudgetError) as same:  # the suggested scale without the option: the same way out
        check_inference_memory(model, size, size, current_scale=scale, input_size=full,
                               processed_option=PROCESSED_OUTPUT_OPTION)
    assert suggested_options(str(same.value)) == options
    with pytest.raises(MemoryBudgetError) as processed:  # the option without the scale: the same scale
        check_inference_memory(model, *full, input_size=full, processed_outputs=True,
                               processed_option=PROCESSED_OUTPUT_OPTION)
    assert suggested_options(str(processed.value)) == options[:2]
    with pytest.raises(MemoryBudgetError, match="no --scale fits, as the outputs at the input's size"):
        check_inference_memory(model, *full, input_size=full)  # a caller that offers no such option


def test_where_the_decode_alone_is_too_much_nothing_is_suggested(free):
    free["bytes"] = GB  # below the 2.2 GB of a 20000² decode
    with pytest.raises(MemoryBudgetError, match="no --scale fits, even with the outputs at the processed size"):
        check_inference_memory(declared_model(), 200, 200, current_scale=0.01, input_size=(20000, 20000),
                               processed_outputs=True, processed_option=PROCESSED_OUTPUT_OPTION)


def test_predict_suggests_the_processed_output_size_and_then_runs_with_it(tmp_path, monkeypatch, capsys):
    from evidential_fusion.tool import main as tool
    from evidential_fusion.zoo import register_model, unregister_model

    def build() -> nn.Module:
        return tiny_fusion(bytes_per_pixel=100)  # so that the maps at the input's size are what does not fit

    register_model("issue28_output_size_tiny", build, force=True)
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(1)
    for side in ("L", "R"):
        write_rgb(tmp_path / f"{side}.png", rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    file_bytes = max((tmp_path / f"{side}.png").stat().st_size for side in ("L", "R"))
    half = memory.estimate_inference_bytes(build(), 48, 64)
    room = estimate_host_bytes((96, 128), file_bytes=file_bytes, output_size=(48, 64)) + half + 10_000
    assert room < estimate_host_bytes((96, 128), file_bytes=file_bytes)  # no scale fits at the input's size
    monkeypatch.setattr(memory, "available_bytes", lambda device="cpu": room)
    argv = ["predict", "L.png", "R.png", "-o", "out", "--model", "issue28_output_size_tiny", "--device", "cpu"]
    try:
        assert tool(argv) == 2
        errors = capsys.readouterr().err.strip().splitlines()
        assert len(errors) == 1 and not (tmp_path / "out").exists(), errors
        options = suggested_options(errors[0])
        assert options[2:] == ["--output-size", "processed"] and 0.5 <= float(options[1]) < 0.6, errors
        assert tool([*argv, *options]) == 0
        run = (round(96 * float(options[1])), round(128 * float(options[1])))
        assert np.load(tmp_path / "out" / "L_aleatoric.npy").shape == run
        legend = json.loads((tmp_path / "out" / "L_legend.json").read_text())
        assert (legend["size"]["maps_at"], legend["size"]["scale"]) == ("processed", float(options[1]))
    finally:
        unregister_model("issue28_output_size_tiny")


def _write_constant_png(path: Path, height: int, width: int) -> None:
    """The bad-inputs table's constant PNG writer (streamed, so a 20000² file costs no 1.2 GB)."""
    source = ROOT / "tests" / "backbones" / "test_bad_inputs.py"
    spec = importlib.util.spec_from_file_location("bad_inputs_cases", source)
    cases = sys.modules.setdefault(spec.name, importlib.util.module_from_spec(spec))  # its dataclasses need it
    if not hasattr(cases, "write_constant_png"):
        spec.loader.exec_module(cases)
    cases.write_constant_png(path, height, width)


#: Runs its arguments as a child and prints the child's exit status and peak RSS in bytes.
_PEAK = ("import resource, subprocess, sys; code = subprocess.run(sys.argv[1:]).returncode; "
         "print('RESULT', code, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024)")


def _predict_under_ulimit(folder: Path, options: list[str]) -> tuple[int, int, str]:
    """``evidential-fusion predict big_L.png big_R.png -o out OPTIONS`` in a fresh process under
    ``ulimit -v 4000000``: (exit status, peak RSS in bytes, stderr)."""
    tool = [sys.executable, "-m", "evidential_fusion.tool", "predict", "big_L.png", "big_R.png", "-o", "out", *options]
    line = f"ulimit -v 4000000; exec {shlex.quote(sys.executable)} -c {shlex.quote(_PEAK)} {shlex.join(tool)}"
    done = subprocess.run(["bash", "-c", line], cwd=folder, capture_output=True, text=True, timeout=300)
    result = [row for row in done.stdout.splitlines() if row.startswith("RESULT ")]
    assert result, (done.stdout, done.stderr)
    _, code, peak = result[-1].split()
    return int(code), int(peak), done.stderr


@pytest.mark.slow  # about 30 s: two processes of the default model on a 20000x20000 pair
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="ulimit -v and /proc are Linux's")
def test_the_huge_pair_runs_under_4_gb_with_the_refusals_own_suggestion(tmp_path):
    """The issue's must-show: refused under ``ulimit -v 4000000`` with one line naming ``--scale S
    --output-size processed``; exactly that then exits 0 with a peak RSS under 2 GB."""
    for side in ("L", "R"):
        _write_constant_png(tmp_path / f"big_{side}.png", 20000, 20000)
    code, peak, errors = _predict_under_ulimit(tmp_path, [])
    assert code == 2 and len(errors.strip().splitlines()) == 1 and "Traceback" not in errors, errors
    assert not (tmp_path / "out").exists()
    options = suggested_options(errors)
    assert options[2:] == ["--output-size", "processed"], errors
    code, peak, errors = _predict_under_ulimit(tmp_path, options)
    assert code == 0, errors
    assert peak < 2 * GB, peak
    run = round(20000 * float(options[1]))
    assert np.load(tmp_path / "out" / "big_L_aleatoric.npy").shape == (run, run)
    legend = json.loads((tmp_path / "out" / "big_L_legend.json").read_text())
    assert legend["size"] == {"maps_at": "processed", "height": run, "width": run, "input_height": 20000,
                              "input_width": 20000, "scale": float(options[1]), "x_to_input": 20000 / run,
                              "y_to_input": 20000 / run}
