"""Any composition through the tool: a module outside the package registers two tiny branches and a
function that composes them; ``evidential-fusion ... --model that_module:build`` trains, resumes,
evaluates, predicts and calibrates, and the trained composition saves and reloads through the one
model-file format."""

from __future__ import annotations

import json
import sys
import textwrap

import numpy as np
import pytest
import torch

from evidential_fusion.data.image_io import write_rgb
from evidential_fusion.model_file import load_model_file, resolve_model, save_model
from evidential_fusion.tool import main as tool

OUTSIDE_MODULE = '''
    import torch
    from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead, register_backbone, unregister_backbone
    from evidential_fusion.registry import list_backbones


    class Tiny(torch.nn.Module):
        """A 3x3 evidential head on the stacked pair (for wiring, not accuracy)."""

        def __init__(self, width: int = 8, scale: float = 1.0):
            super().__init__()
            self.head = NIGHead(6, hidden_channels=width, num_layers=1)
            self.scale = scale

        def forward(self, left, right, **unused):
            nig = self.head(torch.cat([left, right], 1))
            return BranchOutput(nig.map(lambda f: f))


    for name in ("outside_tiny_a", "outside_tiny_b"):
        if name not in list_backbones():
            register_backbone(name, Tiny)


    def build(width: int = 8) -> EvidentialFusion:
        return EvidentialFusion({"a": "outside_tiny_a", "b": {"backbone": "outside_tiny_b", "width": width}})
'''


@pytest.fixture
def outside(tmp_path, monkeypatch):
    (tmp_path / "outside_pkg.py").write_text(textwrap.dedent(OUTSIDE_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    from evidential_fusion.registry import list_backbones, unregister_backbone

    for name in ("outside_tiny_a", "outside_tiny_b"):
        if name in list_backbones():
            unregister_backbone(name)
    monkeypatch.delitem(sys.modules, "outside_pkg", raising=False)


def test_any_composition_trains_resumes_evaluates_predicts_and_round_trips(outside, capsys):
    common = ["--model", "outside_pkg:build", "--dataset", "synthetic", "--num-samples", "3", "--synthetic-size",
              "48x64", "--output-dir", "run", "--checkpoint-every", "1", "--log-every", "1", "--device", "cpu"]
    assert tool(["train", *common, "--max-steps", "2"]) == 0
    assert tool(["train", *common, "--max-steps", "3", "--resume", "latest"]) == 0
    records = [json.loads(line) for line in (outside / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]
    assert {"loss", "loss/a", "loss/b", "loss/fused", "epe"} <= set(records[-1])  # the generic objective
    checkpoint = sorted((outside / "run" / "checkpoints").glob("step_*.pt"))[-1]

    assert tool(["evaluate", "--model", "outside_pkg:build", "--checkpoint", str(checkpoint), "--dataset",
                     "synthetic", "--num-samples", "2", "--synthetic-size", "48x64", "-o", "eval", "--no-plots",
                     "--device", "cpu"]) == 0
    report = json.loads((outside / "eval" / "metrics.json").read_text())
    assert list(report["outputs"]) == ["a", "b", "fused"] and report["outputs"]["fused"]["pooled"]["num_images"] == 2

    rng = np.random.default_rng(0)
    for name in ("left.png", "right.png"):
        write_rgb(outside / name, rng.integers(0, 256, (40, 56, 3), dtype=np.uint8))
    trained = resolve_model("outside_pkg:build")
    trained.load_state_dict(torch.load(checkpoint, weights_only=True)["model"])
    path = save_model(trained.eval(), outside / "tiny_model.pt", metadata={"trained_on": "3 synthetic scenes"},
                      dtype=torch.float32)
    again, metadata = load_model_file(path, trust_builder="outside_pkg:build")  # not an entry point: named
    assert metadata["trained_on"] == "3 synthetic scenes"
    for key, value in trained.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key
    capsys.readouterr()
    trust = ["--trust-builder", "outside_pkg:build"]
    assert tool(["predict", "left.png", "right.png", "-o", "pred", "--model", str(path), "--device", "cpu",
                 *trust]) == 0
    assert (outside / "pred" / "left_disp.pfm").is_file()
    from evidential_fusion.contract import contract_of
    from evidential_fusion.data.image_io import read_rgb
    from evidential_fusion.data.pfm import read_pfm

    images = [contract_of(trained).preprocess(read_rgb(outside / n)[None]) for n in ("left.png", "right.png")]
    with torch.inference_mode():
        expected = trained(*images).fused.delta[0].numpy()
    np.testing.assert_allclose(read_pfm(outside / "pred" / "left_disp.pfm")[0], expected, rtol=1e-6, atol=1e-5)

    assert tool(["calibrate", "--model", str(path), "-o", "calibrated.pt", "--num-scenes", "2", "--size", "48x64",
                 "--disparity", "1", "8", "--device", "cpu", *trust]) == 0
    calibrated, metadata = load_model_file(outside / "calibrated.pt", trust_builder="outside_pkg:build")
    assert calibrated.calibration is not None and calibrated.calibration.outputs == ("a", "b", "fused")
    assert metadata["calibration"]["data"]["num_scenes"] == 2
    with torch.inference_mode():  # the calibration leaves the disparity as it is
        assert torch.equal(calibrated(*images).fused.delta[0], torch.from_numpy(expected))


def test_bad_model_specs_are_one_line_errors(outside, capsys):
    rng = np.random.default_rng(1)
    for name in ("left.png", "right.png"):
        write_rgb(outside / name, rng.integers(0, 256, (40, 56, 3), dtype=np.uint8))
    (outside / "weights.pt").write_bytes(b"")
    cases = (("no_such_pkg:build", "cannot import 'no_such_pkg:build'"), ("nonexistent_model", "unknown model"),
             ("psmnet.nope", "has no weight set 'nope'"), ("weights.pt", "not a PyTorch checkpoint"))
    for spec, fragment in cases:
        assert tool(["predict", "left.png", "right.png", "-o", "out", "--model", spec]) == 2, spec
        errors = capsys.readouterr().err.splitlines()
        assert len(errors) == 1 and fragment in errors[0], (spec, errors)
    assert not (outside / "out").exists()
