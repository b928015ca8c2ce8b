"""Give the C heap's freed memory back to the operating system before an inference forward.

glibc keeps freed blocks below its mmap threshold (32 MB at most) in its arenas for reuse. After a
forward, a quarter of a gigabyte of such memory (at 256×512) is free but still resident, and it would
sit under the next forward's peak. ``malloc_trim(0)`` returns it. Trimming inside a forward too (after
each stage) was measured: it cost up to 10 % of a 128×256 forward in page faults and did not lower the
peak reliably, so only the forward's start trims. Nothing happens with other C libraries, on CUDA, or
while autograd records.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import cache

import torch
from torch import Tensor


@cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        function = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc
        return None
    if function is not None:
        function.argtypes, function.restype = [ctypes.c_size_t], ctypes.c_int
    return function


def release_freed_heap(reference: Tensor) -> None:
    """Return the C heap's free memory to the system, when ``reference`` is a CPU tensor and no
    gradient is being recorded (in training the freed memory is about to be reused by the backward)."""
    if reference.device.type != "cpu" or torch.is_grad_enabled():
        return
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
