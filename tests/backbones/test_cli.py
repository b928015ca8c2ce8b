"""The ``elfnet`` command: predict / evaluate / demo / train through ``main(argv)``, exit codes and one-line
errors, the SGBM reference, and one run of the real ELFNet (reference weights) on a small crop."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion
from evidential_fusion.baselines import fill_invalid_rows, sgbm_disparity
from evidential_fusion.compose import set_gradient_checkpointing
from evidential_fusion.data import load_sample, read_pfm, write_rgb
from evidential_fusion.data.resize import centre_crop, rescale_sample
from evidential_fusion.engine.prediction_outputs import output_names
from evidential_fusion.tool import models as tool_models
from evidential_fusion_backbones.elfnet import cli
from evidential_fusion_backbones.elfnet.lite import build_elfnet_lite
from evidential_fusion_backbones.elfnet.model import ELFNet

REPO = Path(__file__).resolve().parents[2]


class TinyBranch(nn.Module):
    """A learnable per-pixel NIG (one 1×1 convolution), standing in for PCWNet or STTR."""

    def __init__(self, occlusion: bool = False) -> None:
        super().__init__()
        self.conv = nn.Conv2d(6, 4, 1)
        self.occlusion = occlusion

    def forward(self, left, right, **_):
        raw = self.conv(torch.cat([left, right], 1))
        soft = nn.functional.softplus(raw[:, 1:])
        nig = NIG(8.0 + raw[:, 0], soft[:, 0] + 1e-3, 1.0 + soft[:, 1] + 1e-3, soft[:, 2] + 1e-3)
        occlusion = torch.sigmoid(raw[:, 0]) if self.occlusion else None  # as STTR: an extra and the field
        return BranchOutput(nig, {"occ_pred": occlusion} if self.occlusion else {}, occlusion=occlusion)


def tiny_elfnet(seed: int = 0) -> EvidentialFusion:
    """A stand-in for the shipped default model, with its outputs' labels and its weights' card (the
    zoo's, read without building it: its trained range, so the demo runs at the default's scale)."""
    from evidential_fusion.zoo import model_card

    torch.manual_seed(seed)
    model = EvidentialFusion({"pcwnet": TinyBranch(), "sttr": TinyBranch(occlusion=True)})
    model.output_labels = ELFNet.output_labels
    model.model_contract = model_card("elfnet_psm.photo")
    return model


@pytest.fixture
def tiny(monkeypatch):
    """Replace the (slow) ELFNet load by the tiny model; records what each load was asked for."""
    built = []

    def fake_load_model(profile, spec, checkpoint, raw_uncertainty=False, log=print):
        built.append((profile.model_spec(spec), checkpoint))
        return tiny_elfnet(0)

    monkeypatch.setattr(tool_models, "load_model", fake_load_model)
    return built


@pytest.fixture
def motorcycle_pair(motorcycle_png_pair):
    return motorcycle_png_pair[:2]


def error_lines(text: str, command: str) -> list[str]:
    lines = [line for line in text.splitlines() if line.strip()]
    assert all(line.startswith(f"elfnet {command}: error: ") for line in lines), lines
    return lines


def test_predict_on_the_motorcycle_pair_writes_every_file(tiny, motorcycle_pair, tmp_path, capsys):
    left, right = motorcycle_pair
    assert cli.main(["predict", str(left), str(right), "-o", str(tmp_path / "out"), "--device", "cpu"]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(output_names("im0").values())
    assert tiny == [("elfnet_psm.photo", None)]  # no --model, no --checkpoint: the shipped default model
    out = capsys.readouterr().out
    assert "[1/1] im0: 500x741" in out and "predicted 1 pair(s) on cpu" in out


@pytest.mark.parametrize("case", ["missing", "sizes", "non-image", "unwritable"])
def test_bad_inputs_print_one_line_exit_2_and_write_nothing(tiny, motorcycle_pair, tmp_path, capsys, case):
    left, right = motorcycle_pair
    output = tmp_path / "out"
    if case == "missing":
        left = tmp_path / "absent.png"
    elif case == "sizes":
        right = tmp_path / "small.png"
        write_rgb(right, np.zeros((100, 100, 3), np.uint8))
    elif case == "non-image":
        left = tmp_path / "notes.txt"
        left.write_text("hello")
    else:
        (tmp_path / "file").write_text("x")
        output = tmp_path / "file" / "out"
    before = sorted(tmp_path.rglob("*"))
    assert cli.main(["predict", str(left), str(right), "-o", str(output), "--device", "cpu"]) == 2
    captured = capsys.readouterr()
    assert len(error_lines(captured.err, "predict")) == 1
    assert captured.out == ""
    assert tiny == []  # nothing slow happens before the inputs are known to be good
    assert sorted(tmp_path.rglob("*")) == before


def test_several_bad_inputs_give_one_line_each(tiny, tmp_path, capsys):
    for folder in ("L", "R"):
        (tmp_path / folder).mkdir()
    write_rgb(tmp_path / "L" / "a.png", np.zeros((20, 20, 3), np.uint8))
    write_rgb(tmp_path / "R" / "a.png", np.zeros((20, 24, 3), np.uint8))
    (tmp_path / "L" / "b.png").write_bytes(b"garbage")
    write_rgb(tmp_path / "R" / "b.png", np.zeros((20, 20, 3), np.uint8))
    write_rgb(tmp_path / "R" / "c.png", np.zeros((20, 20, 3), np.uint8))
    (tmp_path / "file").write_text("x")
    code = cli.main(["predict", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "file" / "o"),
                     "--device", "cpu", "--max-uncertainty", "-1"])
    lines = error_lines(capsys.readouterr().err, "predict")
    assert code == 2 and len(lines) == 5  # threshold, the unmatched c.png, sizes of a, b is no image, output
    assert "threshold" in lines[0] and "c.png" in lines[1] and "20x24" in lines[2]
    assert "b.png" in lines[3] and "file" in lines[4]
    assert tiny == []


def test_evaluate_on_synthetic_data_and_the_motorcycle_sample(tiny, tmp_path, capsys):
    out = tmp_path / "synthetic"
    assert cli.main(["evaluate", "--dataset", "synthetic", "--num-samples", "3", "--synthetic-size", "48x80",
                     "-o", str(out), "--device", "cpu", "--sgbm", "--plot-backend", "opencv"]) == 0
    report = json.loads((out / "metrics.json").read_text())
    assert list(report["outputs"]) == ["pcwnet", "sttr", "fused", "sgbm"]
    assert report["outputs"]["sgbm"]["label"] == "OpenCV SGBM"
    assert report["outputs"]["sttr"]["pooled"]["occ_iou"] is not None
    assert report["num_images"] == 3
    for name in ("metrics.md", "sparsification_aleatoric.png", "sparsification_epistemic.png",
                 "correlation_fused.png", "correlation_pcwnet.png", "correlation_sttr.png"):
        assert (out / name).is_file(), name
    printed = capsys.readouterr().out
    assert "| local (pcwnet)" in printed and "| OpenCV SGBM" in printed

    out = tmp_path / "motorcycle"
    assert cli.main(["evaluate", "--dataset", "motorcycle", "--scale", "0.25", "-o", str(out), "--device", "cpu",
                     "--plot-backend", "opencv"]) == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["dataset"] == "motorcycle (scale 0.25)"
    assert report["outputs"]["fused"]["pooled"]["num_pixels"] > 10000
    assert (out / "correlation_fused.png").is_file() and (out / "metrics.md").read_text().count("| fused") >= 3


def test_evaluate_needs_a_root_for_real_datasets(tiny, tmp_path, capsys):
    assert cli.main(["evaluate", "--dataset", "kitti2015", "-o", str(tmp_path / "o")]) == 2
    (line,) = error_lines(capsys.readouterr().err, "evaluate")
    assert "--root" in line
    assert cli.main(["evaluate", "--dataset", "kitti2015", "--root", str(tmp_path / "nowhere"), "-o",
                     str(tmp_path / "o")]) == 2
    (line,) = error_lines(capsys.readouterr().err, "evaluate")
    assert "nowhere" in line
    assert tiny == []


def test_demo_writes_the_picture_and_prints_the_table(tiny, tmp_path, capsys):
    picture = tmp_path / "demo.png"
    assert cli.main(["demo", "-o", str(picture), "--device", "cpu"]) == 0
    import cv2

    image = cv2.imread(str(picture))
    assert image is not None and image.shape[0] > 200 and image.shape[1] > 600
    out = capsys.readouterr().out
    assert "run at 250x370" in out
    for row in ("| local (pcwnet)", "| global (sttr)", "| fused (ELFNet)", "| OpenCV SGBM"):
        assert row in out
    for column in ("EPE (px)", "D1-1px (%)", "D1-3px (%)", "AUSE al.", "AUSE ep.", "Pearson al.", "Pearson ep."):
        assert column in out
    assert "model forward" in out and "total" in out
    assert cli.main(["demo", "-o", str(tmp_path / "demo.jpg")]) == 2


def test_demo_picture_title_names_the_model_the_output_and_its_epe(tiny, tmp_path, capsys, monkeypatch):
    from evidential_fusion.tool import demo

    def named_model(*args, **kwargs):
        model = tiny_elfnet(0)
        model.model_name, model.model_tag = "tiny_elfnet", "seed0"
        return model

    monkeypatch.setattr(tool_models, "load_model", named_model)
    headings, heading = [], demo.demo_heading

    def recorded_heading(*args):
        headings.append(heading(*args))
        return headings[-1]

    monkeypatch.setattr(demo, "demo_heading", recorded_heading)
    assert cli.main(["demo", "-o", str(tmp_path / "demo.png"), "--device", "cpu"]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| fused (ELFNet)")]
    epe = row.split("|")[2].strip()  # the table's EPE, as printed
    title = headings[0][0]
    assert title.startswith("tiny_elfnet.seed0, fused (ELFNet) output: ") and f"EPE {epe} px" in title
    assert "250x370" in title and "grey" in headings[0][1] and "standard deviations in px" in headings[0][1]


def test_train_runs_the_engine_and_writes_log_and_checkpoint(tiny, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["train", "--dataset", "synthetic", "--num-samples", "4", "--synthetic-size", "40x80",
                     "--train-crop", "32", "64", "--output-dir", str(out), "--max-steps", "2", "--device", "cpu"]) == 0
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2] and all(np.isfinite(r["loss"]) for r in records)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_00000002.pt"]
    assert "trained to step 2" in capsys.readouterr().out
    assert tiny == [("elfnet", None)]  # elfnet train: the official configuration by default
    assert cli.main(["train", "--dataset", "sceneflow", "--output-dir", str(tmp_path / "run_sceneflow")]) == 2
    assert "--root" in error_lines(capsys.readouterr().err, "train")[0]
    assert cli.main(["train", "--dataset", "synthetic", "--output-dir", str(out)]) == 2  # a run is there already
    assert "--resume latest" in error_lines(capsys.readouterr().err, "train")[0]


def test_gradient_checkpointing_option_switches_every_branch():
    from evidential_fusion_backbones.elfnet.lite import build_elfnet_lite

    model = build_elfnet_lite()
    flags = lambda: {name: m.gradient_checkpointing for name, m in model.named_modules()  # noqa: E731
                     if hasattr(m, "gradient_checkpointing")}
    assert flags() == {"pcwnet": False, "sttr": True, "sttr.transformer": True}  # the defaults
    set_gradient_checkpointing(model, "default")
    assert flags() == {"pcwnet": False, "sttr": True, "sttr.transformer": True}
    set_gradient_checkpointing(model, "all")
    assert set(flags().values()) == {True}
    set_gradient_checkpointing(model, "none")
    assert set(flags().values()) == {False}
    with pytest.raises(ValueError, match="one of default, all, none"):
        set_gradient_checkpointing(model, "some")


def test_the_training_objective_is_the_elfnet_loss_on_batches():
    from evidential_fusion.engine.objective import objective_for

    model = build_elfnet_lite()
    objective = objective_for(model, preset="paper")
    from evidential_fusion.contract import ground_truth_inputs

    assert objective.loss.weight_reg == 0.5 and objective.keys == ("disparity", "occlusion", "occlusion_right")
    assert objective_for(model).loss.weight_reg == 0.5  # official_pretrain, the default
    assert ground_truth_inputs(model) == {"disp": "disparity", "occ_mask": "occlusion",
                                          "occ_mask_right": "occlusion_right"}  # STTR's keywords, the batch fields
    assert tuple(ground_truth_inputs(model).values()) == objective.keys and model.training_recipe == "elfnet_lite"
    with pytest.raises(ValueError, match="its presets are official, official_pretrain, paper"):
        objective_for(model, preset="mine")


def test_sgbm_recovers_a_constant_shift_and_holes_are_filled():
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (64, 140, 3), dtype=np.uint8)
    texture = np.repeat(np.repeat(texture[::2, ::2], 2, 0), 2, 1)[:64, :140]
    left = np.ascontiguousarray(texture[:, 2:130])  # texture column c sits at x = c − 2 on the left
    right = np.ascontiguousarray(texture[:, 8:136])  # and at x − 6 on the right: disparity 6
    disparity = sgbm_disparity(left, right, max_disparity=32)
    interior = disparity[8:-8, 40:-8]
    assert np.isfinite(disparity).all()
    assert (np.abs(interior - 6) < 0.5).mean() > 0.95
    holes = np.array([[np.nan, 3.0, np.nan, np.nan, 5.0, np.nan], [np.nan] * 6], dtype=np.float32)
    np.testing.assert_array_equal(fill_invalid_rows(holes), [[3, 3, 3, 3, 5, 5], [0] * 6])


def test_rescale_and_crop_keep_ground_truth_consistent():
    sample = load_sample("motorcycle")
    small = rescale_sample(sample, 0.25)
    assert (small.height, small.width) == (125, 185)
    assert small.disparity[small.valid].max() == pytest.approx(0.25 * sample.disparity[sample.valid].max(), rel=0.05)
    crop = centre_crop(small, (64, 80))
    assert crop.left.shape == (64, 80, 3) and crop.valid.shape == (64, 80)
    np.testing.assert_array_equal(crop.left, small.left[30:94, 52:132])


def test_help_through_the_example_script():
    result = subprocess.run([sys.executable, str(REPO / "examples" / "elfnet.py"), "--help"], capture_output=True,
                            text=True, timeout=120, check=False)
    assert result.returncode == 0
    for command in ("predict", "evaluate", "demo", "train"):
        assert command in result.stdout


def test_real_elfnet_predicts_a_small_motorcycle_crop(tmp_path, capsys):
    """The genuine path: ELFNet with the seed-0 reference weights, the official normalisation, 128×128."""
    sample = load_sample("motorcycle")
    window = (slice(180, 308), slice(300, 428))
    write_rgb(tmp_path / "left.png", sample.left[window])
    write_rgb(tmp_path / "right.png", sample.right[window])
    assert cli.main(["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "-o",
                     str(tmp_path / "out"), "--device", "cpu", "--model", "elfnet.reference_seed0"]) == 0
    out = capsys.readouterr().out
    assert "model: elfnet.reference_seed0; weights: generated" in out and "untrained" in out
    disparity, _ = read_pfm(tmp_path / "out" / "left_disp.pfm")
    aleatoric = np.load(tmp_path / "out" / "left_aleatoric.npy")
    epistemic = np.load(tmp_path / "out" / "left_epistemic.npy")
    assert disparity.shape == aleatoric.shape == epistemic.shape == (128, 128)
    assert np.isfinite(disparity).all() and (aleatoric > 0).all() and (epistemic > 0).all()
