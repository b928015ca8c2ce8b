"""The tool and the calibration: fitted by one command, applied by default, switched off by a flag, and
kept through the one model-file format."""

from __future__ import annotations

import json

import pytest
import torch

from evidential_fusion import create_model
from evidential_fusion.model_file import load_model_file, save_model
from evidential_fusion_backbones.elfnet import cli


@pytest.mark.slow  # 7 s on the AMD kind: calibrate and evaluate commands
def test_calibrate_command_then_raw_and_calibrated_evaluation(tmp_path, capsys):
    calibrated = tmp_path / "calibrated.pt"
    assert cli.main(["calibrate", "--checkpoint", "default", "--output", str(calibrated), "--num-scenes", "2",
                     "--size", "128x160", "--pixels-per-image", "4000"]) == 0
    reports = {}
    for flag in ([], ["--raw-uncertainty"]):
        out = tmp_path / ("raw" if flag else "calibrated")
        assert cli.main(["evaluate", "--checkpoint", str(calibrated), "--scale", "0.25", "-o", str(out), "--no-plots",
                         "--device", "cpu", *flag]) == 0
        reports[bool(flag)] = json.loads((out / "metrics.json").read_text())["outputs"]["fused"]["pooled"]
    calibrated_run, raw_run = reports[False], reports[True]
    assert calibrated_run["epe"] == raw_run["epe"]
    assert calibrated_run["aleatoric/ause"] == raw_run["aleatoric/ause"]
    assert calibrated_run["coverage_0.9"] != raw_run["coverage_0.9"]  # the calibration is applied by default
    assert "calibration: off (--raw-uncertainty)" in capsys.readouterr().out


def test_model_files_keep_the_calibration_exactly(tmp_path):
    model = create_model("elfnet_lite.synthetic")
    assert model.calibration is not None
    path = save_model(model, tmp_path / "lite.pt")
    again, _ = load_model_file(path)
    ours, theirs = model.calibration.state_dict(), again.calibration.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        assert theirs[key].dtype == ours[key].dtype == torch.float64 and torch.equal(theirs[key], ours[key]), key


def test_predict_writes_calibrated_interval_bounds(tmp_path):
    import numpy as np

    from evidential_fusion.data import load_sample
    from evidential_fusion.data.image_io import write_rgb
    from evidential_fusion.data.pfm import read_pfm
    from evidential_fusion.data.resize import rescale_sample

    pair = rescale_sample(load_sample("motorcycle"), 0.25)
    write_rgb(tmp_path / "left.png", pair.left)
    write_rgb(tmp_path / "right.png", pair.right)
    bounds = {}
    for flag in ([], ["--raw-uncertainty"]):
        out = tmp_path / ("raw" if flag else "calibrated")
        assert cli.main(["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "-o", str(out),
                         "--interval", "0.9", "--device", "cpu", *flag]) == 0
        low, high = (read_pfm(out / f"left_interval90_{side}.pfm")[0] for side in ("low", "high"))
        disparity = read_pfm(out / "left_disp.pfm")[0]
        assert (low < disparity).all() and (disparity < high).all()
        np.testing.assert_array_equal(np.load(out / "left_interval90_low.npy"), low)
        bounds[bool(flag)] = (low, high, disparity)
    np.testing.assert_array_equal(bounds[False][2], bounds[True][2])  # the same disparity
    assert not np.array_equal(bounds[False][1], bounds[True][1])  # other bounds
    assert cli.main(["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "-o", str(tmp_path / "x"),
                     "--interval", "1.5"]) == 2
