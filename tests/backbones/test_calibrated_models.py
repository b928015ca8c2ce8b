"""The shipped models carry their post-hoc calibration: in the file, at full precision, with a record of
how it was fitted (held-out synthetic seeds only), and loaded back by the builders."""

from __future__ import annotations

import torch

from evidential_fusion.calibration import OutputCalibration, fit_quantile_recalibration
from evidential_fusion_backbones.elfnet.pretrained import DEFAULT_MODEL, export_model, load_model, read_model_file
from evidential_fusion_backbones.psmnet import EvidentialPSMNet, psmnet_composition
from evidential_fusion_backbones.psmnet.checkpoint import BUNDLED_HEAD_PATH, load_head_calibration, save_evidence_head
from evidential_fusion_backbones.recorded_commands import current_command

TRAINING_SEEDS = {0, 8}  # ELFNet-lite's scenes, PSMNet's head scenes
REPORT_SEED = 2103  # benchmarks/calibration_report.py scores on it


def test_default_model_file_carries_its_calibration_at_full_precision():
    payload = read_model_file(DEFAULT_MODEL)
    calibration_keys = [k for k in payload["state_dict"] if k.startswith("calibration.")]
    assert calibration_keys and all(payload["state_dict"][k].dtype == torch.float64 for k in calibration_keys)
    assert all(v.dtype == torch.float16 for k, v in payload["state_dict"].items()
               if v.is_floating_point() and not k.startswith("calibration."))
    record = payload["metadata"]["calibration"]
    assert record["data"]["seed"] not in TRAINING_SEEDS | {REPORT_SEED}
    assert current_command(record["command"]).startswith("python -m evidential_fusion_backbones.elfnet.calibrate")
    model, metadata = load_model(DEFAULT_MODEL)
    assert model.calibration.outputs == ("pcwnet", "sttr", "fused") and metadata["calibration"] == record


def test_export_keeps_a_calibration_and_load_attaches_it(tmp_path):
    model, metadata = load_model(DEFAULT_MODEL)
    model.calibration = OutputCalibration(fused=fit_quantile_recalibration(torch.rand(1000, dtype=torch.float64)))
    path = export_model(model, read_model_file(DEFAULT_MODEL)["config"], tmp_path / "m.pt", metadata)
    again, _ = load_model(path)
    assert again.calibration.outputs == ("fused",)
    assert torch.equal(again.calibration.fused.knots, model.calibration.fused.knots)


def test_head_file_calibration_round_trips_and_the_bundled_head_has_one(tmp_path):
    head = EvidentialPSMNet(max_disp=32).evidence_head
    calibration = OutputCalibration({"psmnet": fit_quantile_recalibration(torch.rand(500) ** 2)})
    path = save_evidence_head(head, tmp_path / "head.pt", {"tau": 0.05}, calibration, {"note": "test"})
    loaded, record = load_head_calibration(path)
    assert record == {"note": "test"} and torch.equal(loaded.branches["psmnet"].values,
                                                       calibration.branches["psmnet"].values)
    assert load_head_calibration(save_evidence_head(head, tmp_path / "plain.pt"))[0] is None
    model = psmnet_composition(pretrained=False, head=path, max_disp=32)
    assert model.calibration.outputs == ("psmnet",)
    assert psmnet_composition(pretrained=False, head=path, calibrated=False, max_disp=32).calibration is None
    bundled, record = load_head_calibration(BUNDLED_HEAD_PATH)
    assert bundled.outputs == ("psmnet", "fused")
    assert record["data"]["seed"] not in TRAINING_SEEDS | {REPORT_SEED}
    assert current_command(record["command"]).startswith("python -m evidential_fusion_backbones.psmnet.calibrate")
    from evidential_fusion_backbones.psmnet import calibrate

    # the bundled map is of the family its command fits by default, and says so in the file and the record
    assert {bundled.map_for(name).family_name for name in bundled.outputs} == {record["family"], calibrate.FAMILY}
    assert record["data"] == calibrate.SCENES.describe()


def test_psmnet_calibrate_command_keeps_the_head_and_writes_the_chosen_family(tmp_path):
    from evidential_fusion_backbones.psmnet import calibrate

    output = tmp_path / "head.pt"
    assert calibrate.main(["--output", str(output), "--num-scenes", "1", "--size", "64x128", "--disparity", "1", "16",
                           "--pixels-per-image", "300", "--seed", "77", "--threads", str(torch.get_num_threads())]) == 0
    before, after = (torch.load(path, map_location="cpu", weights_only=True) for path in (BUNDLED_HEAD_PATH, output))
    assert set(before) == set(after)
    for key, value in before.items():
        if key in ("calibration", "calibration_json"):
            continue
        if isinstance(value, dict):
            assert value.keys() == after[key].keys()
            assert all(not torch.is_tensor(v) or torch.equal(v, after[key][k]) for k, v in value.items()), key
        else:
            assert value == after[key], key
    calibration, record = load_head_calibration(output)
    assert record["num_pixels"] == 300 and record["data"]["size"] == [64, 128] and record["data"]["seed"] == 77
    assert record["family"] == calibrate.FAMILY == calibration.fused.family_name
    assert record["command"].startswith("python -m evidential_fusion_backbones.psmnet.calibrate --output")


def test_calibrate_command_writes_the_same_weights_and_a_calibration(tmp_path):
    from evidential_fusion_backbones.elfnet import calibrate

    output = tmp_path / "calibrated.pt"
    assert calibrate.main(["--checkpoint", "default", "--output", str(output), "--num-scenes", "1", "--size", "128x160",
                           "--pixels-per-image", "300", "--seed", "77", "--threads", str(torch.get_num_threads())]) == 0
    before, after = read_model_file(DEFAULT_MODEL), read_model_file(output)
    weights = {k for k in before["state_dict"] if not k.startswith("calibration.")}
    assert weights == {k for k in after["state_dict"] if not k.startswith("calibration.")}
    assert all(torch.equal(before["state_dict"][k], after["state_dict"][k]) for k in weights)
    record = after["metadata"]["calibration"]
    assert record["num_pixels"] == 300 and record["data"]["seed"] == 77 and record["data"]["size"] == [128, 160]
    assert load_model(output)[0].calibration.outputs == ("pcwnet", "sttr", "fused")
