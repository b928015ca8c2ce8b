"""Give the C heap's freed memory back to the operating system before an inference forward.

glibc keeps freed blocks below its mmap threshold (32 MB at most) in its arenas for reuse. After a
forward, a quarter of a gigabyte of such memory (at 256×512) is free but still resident, and it would
sit under the next forward's peak. ``malloc_trim(0)`` returns it. Inside a forward the same holds
between stages (what PCWNet's aggregation freed would sit under its refinement, and PCWNet's under
STTR's tokenizer), but the trim costs page faults when the heap is reused: there it runs only for
images of at least ``LARGE_IMAGE_PIXELS``, where the peak is large (at 128×256 it cost about 3 % of the
forward for 0.03 GB). Nothing happens with other C libraries, on CUDA, or while autograd records.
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


LARGE_IMAGE_PIXELS = 256 * 512


def release_freed_heap(reference: Tensor, min_pixels: int = 0) -> None:
    """Return the C heap's free memory to the system, when ``reference`` is a CPU tensor with at least
    ``min_pixels`` pixels (its last two dims) and no gradient is being recorded (in training the freed
    memory is about to be reused by the backward)."""
    if reference.device.type != "cpu" or torch.is_grad_enabled():
        return
    if reference.shape[-2:].numel() < min_pixels:
        return
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
