"""The shipped ELFNet-lite (``elfnet_lite.synthetic``, the earlier default): what it records, its
uncertainty and calibration on Motorcycle, and the reproducibility of its training recipe."""

from __future__ import annotations

import pytest
import torch

from evidential_fusion.contract import SGBM_MAX_DISPARITY
from evidential_fusion.tool import demo
from evidential_fusion_backbones.elfnet import train_default
from evidential_fusion_backbones.elfnet.lite import LITE_CONFIG
from evidential_fusion_backbones.elfnet.pretrained import DEFAULT_DIR, DEFAULT_MODEL, load_model, read_model_file


@pytest.fixture(scope="module")
def demo_run():
    model, _ = load_model(DEFAULT_MODEL)
    scale = demo.scale_for(model)
    assert scale == 0.5  # its card's trained range: the pair runs at half size, as the README's table
    sample = demo.demo_sample(scale, None)
    return demo.evaluate_demo(model, sample, torch.device("cpu"), SGBM_MAX_DISPARITY * scale)


def pooled(run, name: str) -> dict[str, float]:
    return run.result.summary[name]["pooled"]


def test_the_lite_model_file_is_small_and_records_how_it_was_made():
    assert DEFAULT_MODEL.stat().st_size < 25 * 2**20
    payload = read_model_file(DEFAULT_MODEL)
    assert payload["config"] == LITE_CONFIG
    metadata = payload["metadata"]
    for key in ("trained_on", "command", "train_arguments", "seed", "steps", "training_seconds", "machine"):
        assert key in metadata, key
    log = train_default.read_log(DEFAULT_DIR / train_default.LOG_NAME)
    assert [record["step"] for record in log] == list(range(1, metadata["steps"] + 1))
    assert metadata["train_arguments"] == train_default.train_arguments("RUN")


@pytest.mark.slow  # the demo's run (shared fixture)
def test_fused_uncertainty_tracks_the_error_better_than_a_random_ranking(demo_run):
    fused = pooled(demo_run, "fused")
    for kind in ("aleatoric", "epistemic"):
        assert fused[f"{kind}/pearson"] > 0
        assert fused[f"{kind}/aurg"] > 0  # AUSE below that of a random ranking


@pytest.mark.slow  # 27 s: the default model's recipe rerun
def test_recipe_reproduces_the_logged_loss_curve(tmp_path):
    """The first steps of the recipe, rerun with the logged run's thread count: bit-identical on the
    machine that trained it; elsewhere float32 kernels differ slightly and batch-1 training amplifies
    that, hence the looser bound after the first step (another seed or learning rate misses it by far)."""
    steps = 3
    logged_threads = read_model_file(DEFAULT_MODEL)["metadata"]["machine"]["torch_threads"]
    threads = torch.get_num_threads()
    torch.set_num_threads(logged_threads)
    try:
        assert train_default.main(["--output-dir", str(tmp_path), "--max-steps", str(steps)]) == 0
    finally:
        torch.set_num_threads(threads)
    rerun = train_default.read_log(tmp_path / "log.jsonl")
    logged = train_default.read_log(DEFAULT_DIR / train_default.LOG_NAME)[:steps]
    assert len(rerun) == steps
    for mine, theirs in zip(rerun, logged):
        tolerance = 1e-5 if mine["step"] == 1 else 1e-2
        for key in ("loss", "l1_pcw", "l1", "l1_combine", "epe_combine"):
            assert mine[key] == pytest.approx(theirs[key], rel=tolerance), (mine["step"], key)


@pytest.mark.slow  # the demo's run (shared fixture)
def test_demo_applies_the_shipped_calibration_and_its_intervals_hold_on_motorcycle(demo_run):
    assert demo_run.output.calibration is not None
    fused = pooled(demo_run, "fused")
    # raw: the 90 % interval holds 74 % of the pixels; calibrated on synthetic scenes only
    assert fused["coverage_error"] <= 0.05 and fused["coverage_error"] <= fused["raw/coverage_error"] / 2
    assert 0.85 <= fused["coverage_0.9"] <= 0.95 and fused["raw/coverage_0.9"] < 0.8
    assert fused["nll"] < fused["raw/nll"]
