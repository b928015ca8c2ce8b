"""Fused float32 CPU kernels for inference: Mish, row attention with STTR's relative positions, and the
evidential readout of a cost volume.

In PyTorch each of these is a chain of operations that pass over memory one after another (Mish:
clamp, exp, multiply-add, reciprocal, add, divide; the attention: two positional products, their
skewed sum, the masked softmax and the value product). Here each is one pass in C
(``kernels.c``), compiled once per machine (see :mod:`.build`). They are used only where they apply:
float32 tensors on the CPU with no gradient needed. CUDA, half precision and autograd run the PyTorch
code, which computes the same function (the tests compare the two on the same inputs).

Each function returns ``None`` (or ``False``) when it does not apply, and the caller then runs its
PyTorch form.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor

from .build import library, unavailable_reason

__all__ = ["available", "dense_flat", "disparity_regression", "mish_", "row_attention", "switched_off",
           "unavailable_reason"]

# Below this many elements (or items) a call runs on one thread: the hand-off would cost more.
_SERIAL_BELOW = 1 << 15
_MAX_HEAD_DIM = 64
_pool: tuple[int, int, ThreadPoolExecutor] | None = None  # (process id, threads, pool)


_switched_off = False


def available() -> bool:
    """Whether the kernel library is built and switched on (``EVIDENTIAL_FUSION_NATIVE``, and not
    inside :func:`switched_off`)."""
    return not _switched_off and library() is not None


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


def _threads() -> tuple[ThreadPoolExecutor | None, int]:
    """A pool with torch's intra-op thread count and that count (no pool for one thread); rebuilt
    after a fork or a change of ``torch.set_num_threads``."""
    global _pool
    threads = torch.get_num_threads()
    if threads <= 1:
        return None, 1
    if _pool is None or _pool[:2] != (os.getpid(), threads):
        if _pool is not None and _pool[0] == os.getpid():
            _pool[2].shutdown(wait=False)  # a new thread count: the old pool's idle threads can go
        _pool = (os.getpid(), threads, ThreadPoolExecutor(threads, thread_name_prefix="evidential-native"))
    return _pool[2], threads


def _split(
    call: Callable[[int, int, int], None], items: int, align: int = 1, serial_below: int = _SERIAL_BELOW
) -> None:
    """Run ``call(part, start, stop)`` over [0, items) in one contiguous part per thread (part < the
    thread count; boundaries on multiples of ``align``), on one thread below ``serial_below`` items."""
    pool, threads = _threads()
    parts = 1 if pool is None or items < serial_below else min(threads, items)
    if pool is None or parts == 1:
        call(0, 0, items)
        return
    bounds = [min(items, (items * p // parts) // align * align) for p in range(parts)] + [items]
    futures = [pool.submit(call, p, bounds[p], bounds[p + 1]) for p in range(parts) if bounds[p] < bounds[p + 1]]
    for future in futures:
        future.result()


def dense_flat(x: Tensor) -> Tensor | None:
    """A 1-D view of all of ``x``'s elements in memory order if its layout is dense (any memory format),
    else None."""
    order = sorted(range(x.dim()), key=lambda dim: -x.stride(dim))
    permuted = x.permute(order)
    return permuted.view(-1) if permuted.is_contiguous() else None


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
    flat = dense_flat(x) if _applies(x) else None
    if flat is None:
        return False
    if flat.numel():
        lib, base = library(), flat.data_ptr()
        _split(lambda _, start, stop: lib.ef_mish_f32(base + 4 * start, base + 4 * start, stop - start),
               flat.numel(), align=16)
    return True


def _strides(t: Tensor) -> ctypes.Array:
    return (ctypes.c_int64 * 3)(*t.stride()[:3])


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
    heads, rows, width, dim = q.shape
    parts = [q, k, v] + ([] if tables is None else list(tables))
    if not _applies(*parts) or dim > _MAX_HEAD_DIM or any(t.stride(-1) != 1 for t in (q, k, v)):
        return None
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"q, k and v must have one shape, got {tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    out = q.new_empty(rows, width, heads, dim)
    if out.numel() == 0:
        return out
    by_head = out.permute(2, 0, 1, 3)
    lib = library()
    if tables is None:
        k_table_t = q_table_t = None
    else:
        q_table, k_table = tables
        if q_table.shape != (2 * width - 1, heads, dim) or k_table.shape != q_table.shape:
            raise ValueError(f"positional tables must be (2W−1, heads, d) = {(2 * width - 1, heads, dim)}")
        # (heads, d, columns): offsets contiguous, then the zero columns the kernel's last tile reads
        pad = lib.ef_row_attention_table_columns(width) - (2 * width - 1)
        k_table_t = F.pad(k_table.permute(1, 2, 0), (0, pad))
        q_table_t = F.pad(q_table.permute(1, 2, 0), (0, pad))
    strides = [_strides(t) for t in (q, k, v, by_head)]
    tables_ptr = [None, None] if tables is None else [k_table_t.data_ptr(), q_table_t.data_ptr()]
    per_thread = -(-lib.ef_row_attention_scratch(width, dim) // 16) * 16  # whole 64-byte lines per thread
    scratch = torch.empty(_threads()[1], per_thread)

    def call(part: int, start: int, stop: int) -> None:
        lib.ef_row_attention_f32(
            q.data_ptr(), strides[0], k.data_ptr(), strides[1], v.data_ptr(), strides[2], by_head.data_ptr(),
            strides[3], *tables_ptr, rows, width, dim, int(causal), scratch[part].data_ptr(), start, stop,
        )

    _split(call, heads * rows, serial_below=2)  # each item is a whole sequence: always worth sharing
    return out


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
    batch, channels, depth, pixels = volume.shape
    if channels != 4 or pixels < 16 or not _applies(volume):
        return None
    volume = volume.contiguous()
    i0, i1, lam = (index[0].to(torch.int64).contiguous(), index[1].to(torch.int64).contiguous(),
                   index[2].to(torch.float32).contiguous())
    delta = volume.new_empty(batch, pixels)
    logit = volume.new_empty(batch, 3, pixels)
    lib = library()
    scratch = torch.empty(_threads()[1], lib.ef_disparity_regression_scratch(depth, i0.numel()))
    blocks = -(-pixels // 16)

    def call(part: int, start: int, stop: int) -> None:
        lib.ef_disparity_regression_f32(
            volume.data_ptr(), depth, pixels, i0.numel(), i0.data_ptr(), i1.data_ptr(), lam.data_ptr(),
            delta.data_ptr(), logit.data_ptr(), scratch[part].data_ptr(), start, stop,
        )

    _split(call, batch * blocks, serial_below=2)
    return delta, logit
