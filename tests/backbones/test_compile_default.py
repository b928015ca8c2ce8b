"""``torch.compile`` (inductor, the default backend) and ``torch.export`` of the default model,
``elfnet_psm.photo``, against its eager forward on a crop of the Motorcycle pair (issue 25).

The model traces into one graph (``fullgraph=True``: a graph break fails the compile), the fused C kernels
included as ``torch.ops.evidential_fusion`` operators where they are built.

How close is close (numbers measured on this crop, torch 2.13 on a 2-core x86 machine): in float64 the
compiled program is within 1e-5 px of eager (measured 2.5e-7 px), and its uncertainties within a relative
1e-6 (measured 3e-8). In float32, the model's own precision, no program can be held to 1e-5 px: eager
float32 itself is 1.0e-4 px (fused δ; PSMNet's 1.7e-4 px) from float64, and moves by 3e-5 px (PSMNet's
5e-5 px) when it runs on one thread instead of two. Inductor's reordered sums move δ by as much (measured
1.6e-4 px fused, 2.5e-4 px PSMNet's), so float32 is held to 1e-3 px, and the fused uncertainties to a
relative 1e-3 (measured 3e-5; eager float32 against float64: 2e-5). The branches' own uncertainties are
not compared in float32: where α−1 is 1e-6 (the attention branch's least) β/(α−1) turns an ulp of α into
a relative 0.1 (eager float32 is 8 % from float64 there). The exported program runs the operators that
eager runs, and is held to 1e-5 px and a relative 1e-6 (measured: equal).

Inductor compiles C++ for the CPU: without a C++ compiler the compile tests skip (saying so); the export
test needs none. A first compile takes minutes on a small machine (inductor's cache makes later ones
quicker), hence ``slow``.
"""

from __future__ import annotations

import copy

import pytest
import torch

from evidential_fusion import NIG, FusionOutput, create_model
from evidential_fusion.data import load_sample
from evidential_fusion_backbones.common import native

pytestmark = pytest.mark.slow  # minutes: inductor compiles the whole model (twice), then export traces it

#: Rows and columns of the crop (a textured part of the scene; any size the model takes would do).
ROWS, COLS = slice(100, 196), slice(400, 528)


def _cpp_compiler_missing() -> str | None:
    """Why inductor cannot compile for the CPU here, or None when it can."""
    from torch._inductor import cpp_builder, exc

    try:
        cpp_builder.get_cpp_compiler()
    except exc.InvalidCxxCompiler:
        return "no C++ compiler here: inductor, torch.compile's default backend, compiles C++ for the CPU"
    return None


needs_cpp = pytest.mark.skipif(_cpp_compiler_missing() is not None, reason=str(_cpp_compiler_missing()))


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return create_model("elfnet_psm.photo").eval()


@pytest.fixture(scope="module")
def pair() -> tuple[torch.Tensor, torch.Tensor]:
    view = load_sample("motorcycle").to_tensors()
    return tuple(view[side][None, :, ROWS, COLS].contiguous() for side in ("left", "right"))


@pytest.fixture(scope="module")
def eager(model, pair) -> FusionOutput:
    with torch.no_grad():
        return model(*pair)


def nigs(output: FusionOutput) -> dict[str, NIG]:
    return {"fused": output.fused, **{name: branch.nig for name, branch in output.branches.items()}}


def differences(actual: FusionOutput, expected: FusionOutput, names: tuple[str, ...]) -> dict[str, tuple[float, ...]]:
    """``{output: (max |Δδ| px, max relative Δ aleatoric, max relative Δ epistemic)}`` for ``names``."""
    found = {}
    for name in names:
        got, want = nigs(actual)[name], nigs(expected)[name]
        assert got.delta.shape == want.delta.shape and got.delta.dtype == want.delta.dtype
        found[name] = (float((got.delta - want.delta).abs().max()),
                       *(float(((getattr(got, u) - getattr(want, u)) / getattr(want, u)).abs().max())
                         for u in ("aleatoric", "epistemic")))
    return found


def assert_within(found: dict[str, tuple[float, ...]], pixels: float, relative: float | None) -> None:
    """Every δ within ``pixels`` and, unless ``relative`` is None, every uncertainty within ``relative``."""
    over = {name: values for name, values in found.items()
            if not values[0] <= pixels or (relative is not None and not max(values[1:]) <= relative)}
    assert not over, f"over {pixels} px / {relative} relative: {over}"


@needs_cpp
def test_the_compiled_default_matches_eager_in_float32(model, pair, eager):
    compiled = torch.compile(model, fullgraph=True)
    with torch.no_grad():
        output = compiled(*pair)
    assert isinstance(output, FusionOutput) and output.calibration is model.calibration
    assert_within(differences(output, eager, ("fused",)), pixels=1e-3, relative=1e-3)
    assert_within(differences(output, eager, tuple(eager.branches)), pixels=1e-3, relative=None)


@needs_cpp
def test_the_compiled_default_matches_eager_within_1e_5_px_in_float64(model, pair):
    double = copy.deepcopy(model).double()
    left, right = (image.double() for image in pair)
    with torch.no_grad():
        expected = double(left, right)
        output = torch.compile(double, fullgraph=True)(left, right)
    assert_within(differences(output, expected, tuple(nigs(expected))), pixels=1e-5, relative=1e-6)


def test_the_exported_default_matches_eager(model, pair, eager):
    with torch.no_grad():
        program = torch.export.export(model, pair, strict=False)
        output = program.module()(*pair)
    operators = {str(node.target) for node in program.graph.nodes if node.op == "call_function"}
    assert any(name.startswith("evidential_fusion.") for name in operators) == native.available(), operators
    assert isinstance(output, FusionOutput) and output.calibration is model.calibration
    assert {name: set(branch.extras) for name, branch in output.branches.items()} == {
        name: set(branch.extras) for name, branch in eager.branches.items()}
    assert_within(differences(output, eager, tuple(nigs(eager))), pixels=1e-5, relative=1e-6)
