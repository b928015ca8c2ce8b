"""The shipped weight sets in the zoo: listed with source and licence, and each one loads exactly the
weights the older entry points load."""

from __future__ import annotations

import pytest
import torch

from evidential_fusion import create_model, list_models
from evidential_fusion.contract import SGBM_MAX_DISPARITY
from evidential_fusion.tool import demo
from evidential_fusion.zoo import describe_weights
from evidential_fusion_backbones.elfnet.model import build_elfnet
from evidential_fusion_backbones.elfnet.pretrained import DEFAULT_MODEL, load_model


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


def test_weight_sets_are_listed_with_source_and_licence():
    names = list_models(pretrained=True)
    assert {"elfnet_psm.photo", "elfnet_lite.synthetic", "psmnet.kitti2015", "elfnet.reference_seed0"} <= set(names)
    rows = {row["name"]: row for row in describe_weights()}
    assert rows["psmnet.kitti2015"]["kind"] == "download" and "sha256" in rows["psmnet.kitti2015"]["source"]
    assert rows["elfnet_lite.synthetic"]["kind"] == rows["elfnet_psm.photo"]["kind"] == "file"
    assert all(row["licence"] and row["trained_on"] and row["source"] for row in rows.values())
    assert {"elfnet", "elfnet_lite", "elfnet_psm", "elfnet_psm_sgbm", "psmnet", "pcwnet", "sttr", "sgbm"} <= set(
        list_models())


@pytest.mark.slow  # 15 s on the AMD kind: the lite model's demo
def test_the_lite_model_by_name_is_its_shipped_file_and_reproduces_its_demo_exactly():
    by_name = create_model("elfnet_lite.synthetic").eval()
    shipped, _ = load_model(DEFAULT_MODEL)
    _same_state(by_name, shipped)
    scale = demo.scale_for(by_name)
    assert scale == demo.scale_for(shipped) == 0.5  # the card by name, and the file's own (its configuration)
    sample = demo.demo_sample(scale, None)
    runs = [demo.evaluate_demo(m, sample, torch.device("cpu"), SGBM_MAX_DISPARITY * scale) for m in (by_name, shipped)]
    for name in ("pcwnet", "sttr", "fused", "sgbm"):
        assert runs[0].result.summary[name]["pooled"] == runs[1].result.summary[name]["pooled"], name


def test_reference_weights_by_name():
    _same_state(create_model("elfnet.reference_seed0"), build_elfnet(reference_seed=0))


def test_psmnet_by_name_is_the_pretrained_backbone_with_its_head_files_calibration(tmp_path):
    """One psmnet (issue 25 item 2): the zoo's weight set is the backbone's pretrained branch as a one-branch
    composition, its calibration the composition's declared one, and it survives a model file."""
    from evidential_fusion import EvidentialFusion, create_backbone
    from evidential_fusion.model_file import load_model_file, save_model
    from evidential_fusion_backbones.psmnet import load_head_calibration, psmnet_composition

    by_name = create_model("psmnet.kitti2015")
    assert isinstance(by_name, EvidentialFusion) and by_name.branch_names == ("psmnet",)
    _same_state(by_name.psmnet, create_backbone("psmnet", pretrained=True))
    _same_state(by_name, psmnet_composition())
    assert by_name.calibration is not None and "calibration.fused.knots" in by_name.state_dict()
    _same_state(by_name.calibration, load_head_calibration()[0])
    assert not [key for key in vars(by_name.psmnet) if "calibration" in key]  # nothing hidden beside the branch
    torch.manual_seed(0)
    fresh = create_model("psmnet", max_disp=32)
    torch.manual_seed(0)
    _same_state(fresh, create_backbone("psmnet", max_disp=32))  # one builder for both names

    again, _ = load_model_file(save_model(by_name, tmp_path / "psmnet.pt", dtype=torch.float32))
    assert again.branch_names == ("psmnet",) and again.calibration is not None
    _same_state(again, by_name)


def test_the_models_command_lists_every_weight_set_with_source_and_licence(capsys):
    import json

    from evidential_fusion.tool import main as tool

    assert tool(["models"]) == 0
    text = capsys.readouterr().out
    assert "elfnet_psm.photo  (default)" in text and "psmnet.kitti2015\n" in text
    assert "without weight sets" in text and "pcwnet" in text.rsplit("without weight sets", 1)[1]
    assert tool(["models", "psmnet*", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [row["name"] for row in rows] == ["psmnet.kitti2015"]
    assert rows[0] == next(r for r in describe_weights() if r["name"] == "psmnet.kitti2015")
