"""The shipped default model, ELFNet-PSM trained on photo-based scenes (``elfnet_psm.photo``): what its
file records, the demo's numbers against the README and the model card (computed now, from the file),
its held-out report, and the reproducibility of its training recipe."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest
import torch

from evidential_fusion import create_model
from evidential_fusion.contract import SGBM_MAX_DISPARITY
from evidential_fusion.model_file import check_model_file_payload
from evidential_fusion.tool import demo
from evidential_fusion.zoo import default_model
from evidential_fusion_backbones.elfnet import train_psm
from evidential_fusion_backbones.elfnet.cli import DEFAULT_MODEL as ELFNET_DEFAULT
from evidential_fusion_backbones.elfnet.psm import PSM_CONFIG
from evidential_fusion_backbones.elfnet.zoo import PSM_PHOTO_MODEL
from evidential_fusion_backbones.recorded_commands import current_command

REPO = Path(__file__).resolve().parents[2]
RECORD = PSM_PHOTO_MODEL.parent
TABLE_START, TABLE_END = "<!-- demo-table:start -->", "<!-- demo-table:end -->"
# How far a number may move between machines (float32 kernels differ slightly across CPUs).
TOLERANCE = {"EPE (px)": 0.01, "D1-1px (%)": 0.1, "D1-3px (%)": 0.1}
DEFAULT_TOLERANCE = 0.01
LABELS = {"psmnet": "local (psmnet)", "sttr": "global (sttr-lite)", "fused": "fused (ELFNet-PSM)"}


def demo_table(text: str) -> dict[str, dict[str, float | None]]:
    """The demo table between the markers of ``text``, as {row label: {column header: value or None for —}}."""
    block = text[text.index(TABLE_START) + len(TABLE_START) : text.index(TABLE_END)]
    lines = [line.strip() for line in block.splitlines() if line.strip().startswith("|")]
    headers = [cell.strip() for cell in lines[0].strip("|").split("|")]
    table = {}
    for line in lines[2:]:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        table[cells[0]] = {h: (None if c == "—" else float(c)) for h, c in zip(headers[1:], cells[1:])}
    return table


def payload() -> dict:
    return check_model_file_payload(torch.load(PSM_PHOTO_MODEL, map_location="cpu", weights_only=True),
                                    PSM_PHOTO_MODEL)


@pytest.fixture(scope="module")
def demo_run():
    model = create_model(default_model())
    scale = demo.scale_for(model)
    assert scale == 0.5  # its card's trained range: the pair runs at half size, as the README's table
    sample = demo.demo_sample(scale, None)
    return demo.evaluate_demo(model, sample, torch.device("cpu"), SGBM_MAX_DISPARITY * scale)


def pooled(run, name: str) -> dict[str, float]:
    return run.result.summary[name]["pooled"]


def test_the_default_is_elfnet_psm_on_photo_scenes_for_both_tools():
    assert default_model() == ELFNET_DEFAULT == "elfnet_psm.photo"


def test_the_default_file_is_small_and_records_how_it_was_made():
    assert PSM_PHOTO_MODEL.stat().st_size < 25 * 2**20
    content = payload()
    assert content["config"] == PSM_CONFIG
    metadata = content["metadata"]
    recipe = train_psm.PSMRecipe(**metadata["recipe"])
    # the file records the command as it was run (`python -m backbones.…`, the adapters' name then)
    command = current_command(metadata["command"])
    assert recipe.scene_kind == "photo" and command == recipe.command()
    assert metadata["fusion_stage"]["recipe"] == dataclasses.asdict(train_psm.PHOTO_STAGE)
    assert metadata["calibration"]["data"]["dataset"] == "PhotoStereoDataset"
    assert metadata["calibration"]["data"]["split"] == "train"
    log = train_psm.read_log(RECORD / "training_log.jsonl")
    assert [record["step"] for record in log] == list(range(1, recipe.steps + 1))
    card = (RECORD / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert command in card and "second stage" in card


@pytest.mark.slow  # 5 s: the demo's run of the default model (shared fixture)
def test_demo_numbers_are_the_ones_the_readme_and_the_model_card_show(demo_run):
    computed = {demo_run.result.labels[name]: name for name in demo_run.result.summary}
    for document in (REPO / "README.md", RECORD / "MODEL_CARD.md"):
        claimed = demo_table(document.read_text(encoding="utf-8"))
        assert set(claimed) == set(computed), document
        for label, row in claimed.items():
            values = pooled(demo_run, computed[label])
            for column in demo.DEMO_COLUMNS:
                shown, value = row[column.header], values.get(column.key)
                if shown is None:
                    assert value is None or not math.isfinite(value), (label, column.header)
                    continue
                tolerance = TOLERANCE.get(column.header, DEFAULT_TOLERANCE)
                assert abs(value * column.factor - shown) <= tolerance, (document, label, column.header)


@pytest.mark.slow  # the demo's run (shared fixture)
def test_on_motorcycle_the_fused_output_beats_sgbm_and_its_uncertainty_follows_the_error(demo_run):
    assert demo_run.output.calibration is not None
    fused, local, attention = (pooled(demo_run, name) for name in ("fused", "psmnet", "sttr"))
    assert fused["epe"] < pooled(demo_run, "sgbm")["epe"]
    assert attention["epe"] <= 1.5 * local["epe"]
    for kind in ("aleatoric", "epistemic"):
        assert fused[f"{kind}/aurg"] > 0 and fused[f"{kind}/pearson"] > max(local[f"{kind}/pearson"], 0)


def test_readme_table_is_delimited_once():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert text.count(TABLE_START) == text.count(TABLE_END) == 1
    assert re.search(r"\| fused \(ELFNet-PSM\)", text)


@pytest.mark.slow  # 10 s: the example in a subprocess
def test_the_example_assembles_the_default_by_hand_and_gets_the_demo_numbers():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(REPO / "examples" / "elfnet.py")], capture_output=True, text=True,
                          timeout=300, check=True)
    rows = {line.split()[0]: float(line.split()[1]) for line in done.stdout.splitlines()[1:]}
    table = demo_table((REPO / "README.md").read_text(encoding="utf-8"))
    for name, label in LABELS.items():
        assert abs(rows[name] - table[label]["EPE (px)"]) <= TOLERANCE["EPE (px)"], name


@pytest.mark.slow  # 45 s: 16 held-out photo scenes
def test_on_held_out_photo_scenes_the_fused_output_beats_each_branch_as_the_file_records():
    from evidential_fusion_backbones.elfnet.psm_report import PHOTO_HELD_OUT, held_out_report

    recorded = payload()["metadata"]["held_out"]
    assert recorded["scenes"] == PHOTO_HELD_OUT.describe()
    report = held_out_report(create_model(default_model()), PHOTO_HELD_OUT)
    for name, row in report.items():
        assert row["epe"] == pytest.approx(recorded["report"][name]["epe"], abs=0.01), name
    assert report["fused"]["epe"] < min(report["psmnet"]["epe"], report["sttr"]["epe"])


@pytest.mark.slow  # 40 s: three recipe steps of the photo recipe
def test_the_photo_recipe_reproduces_the_recorded_curve(tmp_path):
    """The first steps from the same seed (only the scenes they draw are rendered and run through
    PSMNet): equal to float32 rounding; another seed or learning rate misses by far."""
    steps = 3
    recipe = train_psm.PSMRecipe(**payload()["metadata"]["recipe"])
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the thread count of the run's first steps
    try:
        train_psm.train(tmp_path, recipe, max_steps=steps, log=lambda _: None)
    finally:
        torch.set_num_threads(threads)
    rerun = train_psm.read_log(tmp_path / "log.jsonl")
    recorded = train_psm.read_log(RECORD / "training_log.jsonl")[:steps]
    for mine, theirs in zip(rerun, recorded, strict=True):
        for key in ("loss", "epe_local", "epe_global", "epe_fused"):
            assert mine[key] == pytest.approx(theirs[key], rel=1e-3, abs=1e-3), (mine["step"], key)


CALIBRATION_ROWS = {"fused": "fused", "PSMNet's head": "psmnet", "STTR-lite": "sttr"}


@pytest.mark.slow  # the demo's run (shared fixture)
def test_the_readme_calibration_rows_for_motorcycle_are_what_the_file_gives(demo_run):
    # README, "Calibrated uncertainty": raw → calibrated coverage error, 90 % coverage and NLL on Motorcycle
    text = (REPO / "README.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| (fused|PSMNet's head|STTR-lite) \| Motorcycle 250×370 \| (.+) → (.+) \| (.+) → (.+) \| "
                      r"(.+) → (.+) \|$", text, flags=re.MULTILINE)
    assert sorted(row[0] for row in rows) == sorted(CALIBRATION_ROWS)
    for label, *shown in rows:
        values = pooled(demo_run, CALIBRATION_ROWS[label])
        computed = [100 * values["raw/coverage_error"], 100 * values["coverage_error"],
                    100 * values["raw/coverage_0.9"], 100 * values["coverage_0.9"], values["raw/nll"], values["nll"]]
        for number, value, tolerance in zip(map(float, shown), computed, (0.1, 0.1, 0.1, 0.1, 0.002, 0.002)):
            assert abs(number - value) <= tolerance, (label, number, value)
