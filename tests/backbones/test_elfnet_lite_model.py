"""The shipped default model: what it records, the demo's numbers against the README (they are
computed now, from the checkpoint), its uncertainty on Motorcycle, and the reproducibility of its
training recipe."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch

from backbones.elfnet import train_default
from backbones.elfnet.lite import LITE_CONFIG
from backbones.elfnet.pretrained import DEFAULT_DIR, DEFAULT_MODEL, load_model, read_model_file
from evidential_fusion.tool import demo

REPO = Path(__file__).resolve().parents[2]
TABLE_START, TABLE_END = "<!-- demo-table:start -->", "<!-- demo-table:end -->"
# How far a number may move between machines (float32 kernels differ slightly across CPUs).
TOLERANCE = {"EPE (px)": 0.01, "D1-1px (%)": 0.1, "D1-3px (%)": 0.1}
DEFAULT_TOLERANCE = 0.01


def readme_demo_table() -> dict[str, dict[str, float | None]]:
    """The demo table of README.md, as {row label: {column header: value or None for —}}."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    block = text[text.index(TABLE_START) + len(TABLE_START) : text.index(TABLE_END)]
    lines = [line.strip() for line in block.splitlines() if line.strip().startswith("|")]
    headers = [cell.strip() for cell in lines[0].strip("|").split("|")]
    table = {}
    for line in lines[2:]:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        table[cells[0]] = {h: (None if c == "—" else float(c)) for h, c in zip(headers[1:], cells[1:])}
    return table


@pytest.fixture(scope="module")
def demo_run():
    model, _ = load_model(DEFAULT_MODEL)
    sample = demo.demo_sample(demo.DEMO_SCALE, None)
    return demo.evaluate_demo(model, sample, torch.device("cpu"), demo.MAX_DISPARITY * demo.DEMO_SCALE)


def pooled(run, name: str) -> dict[str, float]:
    return run.result.summary[name]["pooled"]


def test_default_model_is_small_and_records_how_it_was_made():
    assert DEFAULT_MODEL.stat().st_size < 25 * 2**20
    payload = read_model_file(DEFAULT_MODEL)
    assert payload["config"] == LITE_CONFIG
    metadata = payload["metadata"]
    for key in ("trained_on", "command", "train_arguments", "seed", "steps", "training_seconds", "machine"):
        assert key in metadata, key
    log = train_default.read_log(DEFAULT_DIR / train_default.LOG_NAME)
    assert [record["step"] for record in log] == list(range(1, metadata["steps"] + 1))
    assert metadata["train_arguments"] == train_default.train_arguments("RUN")


@pytest.mark.slow  # 14 s: the demo's run of the default model (shared fixture)
def test_demo_numbers_are_the_ones_the_readme_shows(demo_run):
    claimed = readme_demo_table()
    computed = {demo_run.result.labels[name]: name for name in demo_run.result.summary}
    assert set(claimed) == set(computed)
    for label, row in claimed.items():
        values = pooled(demo_run, computed[label])
        for column in demo.DEMO_COLUMNS:
            shown, value = row[column.header], values.get(column.key)
            if shown is None:
                assert value is None or not math.isfinite(value), (label, column.header)
                continue
            tolerance = TOLERANCE.get(column.header, DEFAULT_TOLERANCE)
            assert abs(value * column.factor - shown) <= tolerance, (label, column.header, value * column.factor)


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


def test_readme_table_is_delimited_once():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert text.count(TABLE_START) == text.count(TABLE_END) == 1
    assert re.search(r"\| fused \(ELFNet\)", text)


@pytest.mark.slow  # 12 s: the example in a subprocess
def test_the_example_assembles_elfnet_by_hand_and_gets_the_demo_numbers():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(REPO / "examples" / "elfnet.py")], capture_output=True, text=True,
                          timeout=300, check=True)
    rows = {line.split()[0]: float(line.split()[1]) for line in done.stdout.splitlines()[1:]}
    table = readme_demo_table()
    for name, label in (("pcwnet", "local (pcwnet)"), ("sttr", "global (sttr)"), ("fused", "fused (ELFNet)")):
        assert abs(rows[name] - table[label]["EPE (px)"]) <= TOLERANCE["EPE (px)"], name


@pytest.mark.slow  # the demo's run (shared fixture)
def test_demo_applies_the_shipped_calibration_and_its_intervals_hold_on_motorcycle(demo_run):
    assert demo_run.output.calibration is not None
    fused = pooled(demo_run, "fused")
    # raw: the 90 % interval holds 74 % of the pixels; calibrated on synthetic scenes only
    assert fused["coverage_error"] <= 0.05 and fused["coverage_error"] <= fused["raw/coverage_error"] / 2
    assert 0.85 <= fused["coverage_0.9"] <= 0.95 and fused["raw/coverage_0.9"] < 0.8
    assert fused["nll"] < fused["raw/nll"]
