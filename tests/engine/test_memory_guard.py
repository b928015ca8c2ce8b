"""Issue 28, defect 5: the memory guard counts what a run on image files allocates besides the model
(the full-size decode, the maps and files at the input's size), honours RLIMIT_AS and the cgroup limit
besides MemAvailable, and a suggested ``--scale`` is one that then passes the same check."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from evidential_fusion.data.image_io import read_rgb, reduction_for, write_rgb
from evidential_fusion.engine import memory
from evidential_fusion.engine.memory import (
    MemoryBudgetError,
    address_space_room,
    cgroup_free_bytes,
    check_inference_memory,
    estimate_host_bytes,
)
from evidential_fusion.engine.predict import read_resized

GB = 2**30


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


def test_predict_refuses_and_then_runs_at_its_suggested_scale(tmp_path, monkeypatch, capsys):
    from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead
    from evidential_fusion.tool import main as tool
    from evidential_fusion.zoo import register_model, unregister_model

    class Tiny(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.head = NIGHead(6, hidden_channels=4, num_layers=0)

        def forward(self, left, right, **unused):
            return BranchOutput(self.head(torch.cat([left, right], 1)))

    register_model("issue28_memory_tiny", lambda: EvidentialFusion({"a": Tiny(), "b": Tiny()}), force=True)
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    for side in ("L", "R"):
        write_rgb(tmp_path / f"{side}.png", rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    model_part = memory.estimate_inference_bytes(EvidentialFusion({"a": Tiny(), "b": Tiny()}), 96, 128)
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
