"""Fused float32 CPU kernels for inference: Mish, row attention with STTR's relative positions, and the
evidential readout of a cost volume.

In PyTorch each of these is a chain of operations that pass over memory one after another (Mish:
clamp, exp, multiply-add, reciprocal, add, divide; the attention: two positional products, their
skewed sum, the masked softmax and the value product). Here each is one pass in C
(``kernels.c``), compiled once per machine (see :mod:`.build`). They are used only where they apply:
float32 tensors on the CPU with no gradient needed. CUDA, half precision and autograd run the PyTorch
code, which computes the same function (the tests compare the two on the same inputs).

Each function returns ``None`` (or ``False``) when it does not apply, and the caller then runs its
PyTorch form. When it applies it calls the kernel's registered operator (``torch.ops.evidential_fusion``,
:mod:`.ops`), which runs the C kernel on the CPU and has a fake (meta) form, so ``torch.compile`` and
``torch.export`` trace a model through these calls without breaking the graph.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import Tensor

from . import ops
from .build import library, unavailable_reason
from .ops import dense_flat

__all__ = ["available", "dense_flat", "disparity_regression", "mish_", "ops", "row_attention", "switched_off",
           "unavailable_reason"]

_MAX_HEAD_DIM = 64
_switched_off = False


@torch.compiler.assume_constant_result
def _built() -> bool:
    """Whether the kernel library is loaded: fixed for the process, so ``torch.compile`` takes it as a
    constant instead of tracing into the build (the switch below stays a guarded global)."""
    return library() is not None


def available() -> bool:
    """Whether the kernel library is built and switched on (``EVIDENTIAL_FUSION_NATIVE``, and not
    inside :func:`switched_off`)."""
    return not _switched_off and _built()


@contextmanager
def switched_off() -> Iterator[None]:
    """Run the PyTorch forms inside this block (e.g. to count a forward's FLOPs: a FLOP counter sees
    only PyTorch operations, and the two forms do the same arithmetic)."""
    global _switched_off
    previous, _switched_off = _switched_off, True
    try:
        yield
    finally:
        _switched_off = previous


def _applies(*tensors: Tensor) -> bool:
    if not available():
        return False
    grad = torch.is_grad_enabled()
    return all(t.device.type == "cpu" and t.dtype == torch.float32 and not (grad and t.requires_grad) for t in tensors)


def mish_(x: Tensor) -> bool:
    """Mish in place on a dense float32 CPU tensor ``x`` (any shape and memory format) without autograd;
    returns False, leaving ``x`` untouched, when that does not apply.

    Example:
        >>> x = torch.linspace(-30, 30, 101)
        >>> expected = torch.nn.functional.mish(x)
        >>> mish_(x) == available()  # done in place whenever the kernels are built
        True
        >>> bool(torch.allclose(x, expected, rtol=1e-6, atol=1e-30)) or not available()
        True
    """
    if not _applies(x) or dense_flat(x) is None:
        return False
    ops.mish_(x)  # torch.ops.evidential_fusion.mish_: the ctypes kernel on the CPU, traceable by torch.compile
    return True


def row_attention(q: Tensor, k: Tensor, v: Tensor, tables: Sequence[Tensor] | None, causal: bool) -> Tensor | None:
    """Softmax attention of every (head, row) sequence, with STTR's relative positional logits.

    Args:
        q, k, v: (heads, rows, W, d) with unit stride in d; q already scaled.
        tables: ``(q_table, k_table)``, each (2W−1, heads, d) (q_table scaled): the pair (i, j) adds
            q_i·k_table[W−1−i+j] + k_j·q_table[W−1−i+j] to the logit; or None.
        causal: leave out keys j > i.
    Returns:
        (rows, W, heads, d): the attention output in the layout of the output projection's input, or
        None when the kernel does not apply (then nothing was computed).

    Example:
        >>> q, k, v = (torch.randn(2, 3, 10, 16) for _ in range(3))  # 2 heads, 3 rows, W = 10, d = 16
        >>> out = row_attention(q, k, v, None, causal=False)
        >>> reference = torch.softmax(q @ k.transpose(-1, -2), dim=-1) @ v  # (heads, rows, W, d)
        >>> out is None or bool(torch.allclose(out, reference.permute(1, 2, 0, 3), atol=1e-5))
        True
    """
    heads, _, width, dim = q.shape
    parts = [q, k, v] + ([] if tables is None else list(tables))
    if not _applies(*parts) or dim > _MAX_HEAD_DIM or any(t.stride(-1) != 1 for t in (q, k, v)):
        return None
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"q, k and v must have one shape, got {tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    q_table, k_table = (None, None) if tables is None else tables
    if q_table is not None and (q_table.shape != (2 * width - 1, heads, dim) or k_table.shape != q_table.shape):
        raise ValueError(f"positional tables must be (2W−1, heads, d) = {(2 * width - 1, heads, dim)}")
    return ops.row_attention(q, k, v, q_table, k_table, causal)


def disparity_regression(volume: Tensor, index: Sequence[Tensor]) -> tuple[Tensor, Tensor] | None:
    """The trustworthy-regression readout of a 4-channel cost volume, per pixel in one pass.

    With c = V_δ resized along disparity to K values by ``index`` (linear, (i0, i1, λ) of
    :func:`evidential_fusion.heads.linear_resize_indices`), p = softmax(c): δ = Σ_k k·p_k, and
    logit_i = Σ_d V_i[d]·q_d for i ∈ (γ, α, β), q = Rᵀp the probabilities projected back to the D
    coarse disparities (as :class:`evidential_fusion.heads.CostVolumeNIGHead` computes them).

    Args:
        volume: (B, 4, D, P) float32, P pixels of (V_δ, V_γ, V_α, V_β).
        index: (i0, i1, λ), each (K).
    Returns:
        δ (B, P) and the logits (B, 3, P), or None when the kernel does not apply (P < 16 or not
        float32 CPU inference; nothing was computed).

    Example:
        >>> from evidential_fusion.heads import linear_resize_indices
        >>> volume = torch.randn(1, 4, 12, 40)
        >>> index = linear_resize_indices(12, 48, volume.device)
        >>> out = disparity_regression(volume, index)
        >>> cost = torch.stack([volume[:, 0, i] * (1 - w) + volume[:, 0, j] * w for i, j, w in zip(*index)], 1)
        >>> delta = (torch.softmax(cost, 1) * torch.arange(48.0)[:, None]).sum(1)
        >>> out is None or bool(torch.allclose(out[0], delta, atol=1e-4))
        True
    """
    _, channels, _, pixels = volume.shape
    if channels != 4 or pixels < 16 or not _applies(volume):
        return None
    return ops.disparity_regression(volume, index[0], index[1], index[2])
