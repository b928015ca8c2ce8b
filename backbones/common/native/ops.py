"""The fused CPU kernels as PyTorch operators (``torch.ops.evidential_fusion.*``), registered with
:mod:`torch.library`.

Each operator has a CPU implementation, which runs the ctypes kernel of :mod:`.build` on the tensors'
memory, and a fake one, which only makes outputs of the right shape, dtype and strides, so that
``torch.compile`` and ``torch.export`` trace through a call instead of breaking the graph at it:

* ``evidential_fusion::mish_(Tensor(a!) x) -> ()``: Mish in place on a float32 tensor of any shape.
* ``evidential_fusion::row_attention(q, k, v, q_table?, k_table?, causal) -> Tensor``: q, k, v
  (heads, rows, W, d), tables (2W−1, heads, d) → (rows, W, heads, d), contiguous.
* ``evidential_fusion::disparity_regression(volume, i0, i1, lam) -> (Tensor, Tensor)``: volume
  (B, 4, D, P), the resize indices (K) → δ (B, P) and logits (B, 3, P), contiguous.

The operators run whatever they are given (within the kernels' limits: float32, head_dim ≤ 64, P ≥ 16);
whether a kernel applies (float32 CPU inference, the library built) is checked by the callers in
:mod:`evidential_fusion_backbones.common.native` before they call one, and they keep the PyTorch form
otherwise. None of them is differentiable: they are for inference, and autograd keeps PyTorch's forms.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch
import torch.nn.functional as F
from torch import Tensor

from .build import library

__all__ = ["dense_flat", "disparity_regression", "mish_", "row_attention"]

NAMESPACE = "evidential_fusion"
# Below this many elements (or items) a call runs on one thread: the hand-off would cost more.
_SERIAL_BELOW = 1 << 15
_pool: tuple[int, int, ThreadPoolExecutor] | None = None  # (process id, threads, pool)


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


def _loaded() -> ctypes.CDLL:
    lib = library()
    if lib is None:  # the callers check first; a direct call of an operator gets the reason
        from .build import unavailable_reason

        raise RuntimeError(f"the native kernels are not available: {unavailable_reason()}")
    return lib


def _strides(t: Tensor) -> ctypes.Array:
    return (ctypes.c_int64 * 3)(*t.stride()[:3])


@torch.library.custom_op(f"{NAMESPACE}::mish_", mutates_args=("x",), device_types="cpu")
def mish_(x: Tensor) -> None:
    """Mish in place on a float32 CPU tensor ``x`` (any shape; dense in any memory format, else through
    a contiguous copy written back)."""
    flat = dense_flat(x)
    if flat is None:  # a traced graph may hand over another layout than the caller checked
        dense = x.contiguous()
        mish_(dense)
        x.copy_(dense)
        return
    if flat.numel():
        lib, base = _loaded(), flat.data_ptr()
        _split(lambda _, start, stop: lib.ef_mish_f32(base + 4 * start, base + 4 * start, stop - start),
               flat.numel(), align=16)


@mish_.register_fake
def _(x: Tensor) -> None:
    return None


@torch.library.custom_op(f"{NAMESPACE}::row_attention", mutates_args=(), device_types="cpu")
def row_attention(
    q: Tensor, k: Tensor, v: Tensor, q_table: Tensor | None, k_table: Tensor | None, causal: bool
) -> Tensor:
    """Softmax attention of every (head, row) sequence of q, k, v (heads, rows, W, d), q scaled, with
    the relative positional logits of ``(q_table, k_table)`` (2W−1, heads, d) when given; returns
    (rows, W, heads, d). See :func:`evidential_fusion_backbones.common.native.row_attention`."""
    q, k, v = (t if t.stride(-1) == 1 else t.contiguous() for t in (q, k, v))  # the kernel walks d with unit stride
    heads, rows, width, dim = q.shape
    out = q.new_empty(rows, width, heads, dim)
    if out.numel() == 0:
        return out
    by_head = out.permute(2, 0, 1, 3)
    lib = _loaded()
    tables_ptr: list[int | None] = [None, None]
    if q_table is not None and k_table is not None:
        # (heads, d, columns): offsets contiguous, then the zero columns the kernel's last tile reads
        pad = lib.ef_row_attention_table_columns(width) - (2 * width - 1)
        k_table_t = F.pad(k_table.permute(1, 2, 0), (0, pad))
        q_table_t = F.pad(q_table.permute(1, 2, 0), (0, pad))
        tables_ptr = [k_table_t.data_ptr(), q_table_t.data_ptr()]
    strides = [_strides(t) for t in (q, k, v, by_head)]
    per_thread = -(-lib.ef_row_attention_scratch(width, dim) // 16) * 16  # whole 64-byte lines per thread
    scratch = torch.empty(_threads()[1], per_thread)

    def call(part: int, start: int, stop: int) -> None:
        lib.ef_row_attention_f32(
            q.data_ptr(), strides[0], k.data_ptr(), strides[1], v.data_ptr(), strides[2], by_head.data_ptr(),
            strides[3], *tables_ptr, rows, width, dim, int(causal), scratch[part].data_ptr(), start, stop,
        )

    _split(call, heads * rows, serial_below=2)  # each item is a whole sequence: always worth sharing
    return out


@row_attention.register_fake
def _(q: Tensor, k: Tensor, v: Tensor, q_table: Tensor | None, k_table: Tensor | None, causal: bool) -> Tensor:
    heads, rows, width, dim = q.shape
    return q.new_empty(rows, width, heads, dim)


@torch.library.custom_op(f"{NAMESPACE}::disparity_regression", mutates_args=(), device_types="cpu")
def disparity_regression(volume: Tensor, i0: Tensor, i1: Tensor, lam: Tensor) -> tuple[Tensor, Tensor]:
    """The readout of a cost volume (B, 4, D, P) with the disparity resize (i0, i1, λ), each (K):
    δ (B, P) and the (γ, α, β) logits (B, 3, P). See
    :func:`evidential_fusion_backbones.common.native.disparity_regression`."""
    batch, _, depth, pixels = volume.shape
    volume = volume.contiguous()
    i0, i1, lam = i0.to(torch.int64).contiguous(), i1.to(torch.int64).contiguous(), lam.to(torch.float32).contiguous()
    delta = volume.new_empty(batch, pixels)
    logit = volume.new_empty(batch, 3, pixels)
    lib = _loaded()
    scratch = torch.empty(_threads()[1], lib.ef_disparity_regression_scratch(depth, i0.numel()))
    blocks = -(-pixels // 16)

    def call(part: int, start: int, stop: int) -> None:
        lib.ef_disparity_regression_f32(
            volume.data_ptr(), depth, pixels, i0.numel(), i0.data_ptr(), i1.data_ptr(), lam.data_ptr(),
            delta.data_ptr(), logit.data_ptr(), scratch[part].data_ptr(), start, stop,
        )

    _split(call, batch * blocks, serial_below=2)
    return delta, logit


@disparity_regression.register_fake
def _(volume: Tensor, i0: Tensor, i1: Tensor, lam: Tensor) -> tuple[Tensor, Tensor]:
    batch, _, _, pixels = volume.shape
    return volume.new_empty(batch, pixels), volume.new_empty(batch, 3, pixels)
