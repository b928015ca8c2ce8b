"""Give the C heap's freed memory back to the operating system between the stages of an inference.

glibc keeps freed blocks below its mmap threshold (32 MB at most) in its arenas for reuse. After one
stage of a forward has run, that memory is free but still resident, and it adds to the peak of the
next stage, which allocates mostly larger, fresh blocks. ``malloc_trim(0)`` returns it. It does nothing
with other C libraries, on CUDA, or while autograd records, and costs a few milliseconds.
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
