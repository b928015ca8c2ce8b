"""The fused CPU kernels as registered operators: torch.library.opcheck (schema, fake kernel, autograd
registration, AOT dispatch) on small float32 inputs, and torch.compile(fullgraph=True) through the
Python entry points."""

import pytest
import torch
from torch._dynamo.testing import CompileCounterWithBackend

from evidential_fusion.heads import linear_resize_indices
from evidential_fusion_backbones.common import native
from evidential_fusion_backbones.common.native import build

needs_kernels = pytest.mark.skipif(not native.available(),
                                   reason=f"the kernels are not in use here ({build.unavailable_reason()})")


def _attention_inputs(width: int = 9, heads: int = 2, dim: int = 16) -> tuple[torch.Tensor, ...]:
    """q, k, v (heads, rows=3, W, d) and the tables (2W−1, heads, d)."""
    generator = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(heads, 3, width, dim, generator=generator) for _ in range(3))
    q_table, k_table = (torch.randn(2 * width - 1, heads, dim, generator=generator) for _ in range(2))
    return q, k, v, q_table, k_table


def _volume_inputs(pixels: int = 40) -> tuple[torch.Tensor, ...]:
    """A volume (B=2, 4, D=12, P) and its resize to 48 disparities (i0, i1, λ), each (48)."""
    volume = torch.randn(2, 4, 12, pixels, generator=torch.Generator().manual_seed(4))
    return (volume, *linear_resize_indices(12, 48, volume.device))


def test_the_operators_are_registered_whether_or_not_the_kernels_are_built() -> None:
    for name in ("mish_", "row_attention", "disparity_regression"):
        assert hasattr(torch.ops.evidential_fusion, name)
    x = torch.empty(2, 3, 5, device="meta")
    torch.ops.evidential_fusion.mish_(x)  # the fake kernel: nothing computed, nothing needed
    q = torch.empty(2, 3, 7, 16, device="meta")
    assert torch.ops.evidential_fusion.row_attention(q, q, q, None, None, False).shape == (3, 7, 2, 16)
    volume = torch.empty(2, 4, 12, 40, device="meta")
    index = torch.empty(48, dtype=torch.int64, device="meta")
    delta, logit = torch.ops.evidential_fusion.disparity_regression(volume, index, index, index.float())
    assert (delta.shape, logit.shape) == ((2, 40), (2, 3, 40))


@needs_kernels
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "empty"])
def test_opcheck_mish(layout: str) -> None:
    x = torch.randn(0 if layout == "empty" else 2, 3, 4, 5) * 10
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    torch.library.opcheck(torch.ops.evidential_fusion.mish_.default, (x,))


@needs_kernels
@pytest.mark.parametrize(("with_tables", "causal"), [(False, False), (True, False), (True, True)])
def test_opcheck_row_attention(with_tables: bool, causal: bool) -> None:
    q, k, v, q_table, k_table = _attention_inputs()
    tables = (q_table, k_table) if with_tables else (None, None)
    torch.library.opcheck(torch.ops.evidential_fusion.row_attention.default, (q, k, v, *tables, causal))


@needs_kernels
def test_opcheck_disparity_regression() -> None:
    torch.library.opcheck(torch.ops.evidential_fusion.disparity_regression.default, _volume_inputs())


class _Calls(torch.nn.Module):
    """Each entry point once, around ordinary operations (so a graph break would split the graph)."""

    def forward(self, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_table: torch.Tensor,
                k_table: torch.Tensor, volume: torch.Tensor, i0: torch.Tensor, i1: torch.Tensor,
                lam: torch.Tensor) -> tuple[torch.Tensor, ...]:
        y = x * 2
        assert native.mish_(y)
        attended = native.row_attention(q + 0, k, v, (q_table, k_table), True)
        regressed = native.disparity_regression(volume * 1, (i0, i1, lam))
        assert attended is not None and regressed is not None
        return y + 1, attended.sum(-1), *regressed


@needs_kernels
@pytest.mark.parametrize("backend", ["eager", "aot_eager"])
def test_torch_compile_traces_the_entry_points_in_one_graph(backend: str) -> None:
    inputs = (torch.randn(2, 3, 4, 5), *_attention_inputs(), *_volume_inputs())
    module = _Calls()
    torch._dynamo.reset()
    counter = CompileCounterWithBackend(backend)  # the backend, recording each graph it is given
    with torch.no_grad():
        eager = module(*inputs)
        compiled = torch.compile(module, backend=counter, fullgraph=True)(*inputs)
    (graph,) = counter.graphs  # one graph, holding the three operators (not run outside it as Python)
    code = graph.code
    assert all(f"evidential_fusion.{name}" in code for name in ("mish_", "row_attention", "disparity_regression"))
    assert len(eager) == len(compiled)
    for want, got in zip(eager, compiled, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


@needs_kernels
def test_torch_export_keeps_the_operators() -> None:
    class Mish(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = x.clone()
            assert native.mish_(y)
            return y

    x = torch.randn(3, 8)
    with torch.no_grad():
        exported = torch.export.export(Mish(), (x,))
        assert "evidential_fusion.mish_" in str(exported.graph)
        torch.testing.assert_close(exported.module()(x), torch.nn.functional.mish(x), rtol=1e-6, atol=1e-30)
