"""A composition under ``torch.compile`` and ``torch.export`` (issue 25): its outputs are pytrees of their
tensors, it traces into one graph whose input and output checks become run-time assertions, and an exported
program gives the eager outputs and saves where its outputs carry no calibration module.

Dynamo runs here with its ``eager`` backend (no C++ compiler needed); inductor on the default model is
``tests/backbones/test_compile_default.py``.
"""

from __future__ import annotations

import io

import pytest
import torch
import torch.utils._pytree as pytree
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion, FusionOutput, NIGHead
from evidential_fusion.calibration import OutputCalibration, fit_quantile_recalibration


class Branch(nn.Module):
    """A NIG from the concatenated pair by a 1×1 head, with one tensor extra."""

    def __init__(self) -> None:
        super().__init__()
        self.head = NIGHead(6, num_layers=0)

    def forward(self, left: torch.Tensor, right: torch.Tensor, **kwargs) -> BranchOutput:
        return BranchOutput(self.head(torch.cat([left, right], 1)), {"mean": left.mean((1, 2, 3))})


def composition(calibrated: bool = False) -> EvidentialFusion:
    torch.manual_seed(0)
    calibration = OutputCalibration(fused=fit_quantile_recalibration(torch.rand(500) ** 2)) if calibrated else None
    return EvidentialFusion({"a": Branch(), "b": Branch()}, calibration=calibration).eval()


def pair() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    return torch.randn(1, 3, 8, 12, generator=generator), torch.randn(1, 3, 8, 12, generator=generator)


def assert_same_outputs(actual: FusionOutput, expected: FusionOutput) -> None:
    """Equal type, structure and tensors (to float rounding: a traced graph may reorder a sum)."""
    assert isinstance(actual, FusionOutput) and actual.calibration is expected.calibration
    assert pytree.tree_structure(actual) == pytree.tree_structure(expected)
    for got, want in zip(pytree.tree_leaves(actual), pytree.tree_leaves(expected)):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_outputs_flatten_to_their_tensors_and_rebuild():
    model = composition(calibrated=True)
    with torch.no_grad():
        out = model(*pair())
    leaves, spec = pytree.tree_flatten(out)
    # fused δ γ α β, then each branch's four fields and its extra
    assert len(leaves) == 4 + 2 * 5 and all(isinstance(leaf, torch.Tensor) for leaf in leaves)
    assert leaves[0] is out.disparity and leaves[4] is out["a"].nig.delta and leaves[8] is out["a"].extras["mean"]
    doubled = pytree.tree_unflatten([2 * leaf for leaf in leaves], spec)
    assert isinstance(doubled.fused, NIG) and doubled.calibration is model.calibration
    assert torch.equal(doubled.disparity, 2 * out.disparity) and torch.equal(doubled["b"].extras["mean"],
                                                                            2 * out["b"].extras["mean"])
    assert doubled.fused._validate_args == out.fused._validate_args
    paths = [pytree.keystr(path) for path, _ in pytree.tree_flatten_with_path(out)[0]]
    assert paths[:2] == [".fused.delta", ".fused.gamma"] and paths[8] == ".branches['a'].extras['mean']"


def test_a_composition_compiles_into_one_graph_that_still_checks_its_inputs_and_outputs():
    model = composition()
    left, right = pair()
    compiled = torch.compile(model, backend="eager", fullgraph=True)  # fullgraph: a graph break fails here
    with torch.no_grad():
        assert_same_outputs(compiled(left, right), model(left, right))
        nan_left = left.clone()
        nan_left[0, 0, 0, 0] = float("nan")
        with pytest.raises(RuntimeError, match="NaN/Inf"):
            compiled(nan_left, right)
        model.branch("b").head.out.weight[1] = float("inf")
        with pytest.raises(RuntimeError, match="branch 'b' produced non-finite values"):
            compiled(left, right)


def test_an_exported_composition_gives_the_eager_outputs_and_saves_without_a_calibration():
    left, right = pair()
    for calibrated in (True, False):
        model = composition(calibrated)
        with torch.no_grad():
            program = torch.export.export(model, (left, right))
            assert_same_outputs(program.module()(left, right), model(left, right))
        buffer = io.BytesIO()
        if calibrated:
            with pytest.raises(TypeError, match=r"model\.calibration = None"):
                torch.export.save(program, buffer)
            continue
        torch.export.save(program, buffer)
        buffer.seek(0)
        loaded = torch.export.load(buffer)
        with torch.no_grad():
            assert_same_outputs(loaded.module()(left, right), model(left, right))
