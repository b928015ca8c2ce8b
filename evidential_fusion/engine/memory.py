"""Will a forward pass fit? An estimate of its peak memory from the image size and the model, checked
against the memory this machine (or GPU) has free, before any full image is decoded.

The estimate is ``parameters + batch · H · W · bytes_per_pixel + decoded images``, where H, W are the
sizes the model really sees (raised to its ``min_input_size``) and ``bytes_per_pixel`` is what the model
declares in ``inference_bytes_per_pixel`` (a composition adds up its branches'; the numbers come from
``benchmarks/memory_per_pixel.py``), or :data:`DEFAULT_BYTES_PER_PIXEL` for a model that declares none.

Example:
    >>> import torch
    >>> model = torch.nn.Conv2d(3, 4, 3)
    >>> model.inference_bytes_per_pixel = 1000
    >>> estimate_inference_bytes(model, 100, 200) // 1000 >= 100 * 200
    True
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn

DEFAULT_BYTES_PER_PIXEL = 16_384  # for a model that declares nothing: above every model measured here
IMAGE_BYTES_PER_PIXEL = 2 * (3 + 3 * 4)  # two decoded uint8 RGB images and their float32 copies


class MemoryBudgetError(RuntimeError):
    """The estimated peak memory of a run exceeds what is available."""


def bytes_per_pixel(model: nn.Module) -> int:
    """The model's declared inference memory per input pixel: its own ``inference_bytes_per_pixel``,
    else the sum over its direct sub-modules that declare one, else :data:`DEFAULT_BYTES_PER_PIXEL`."""
    own = getattr(model, "inference_bytes_per_pixel", None)
    if own is not None:
        return int(own)
    declared = [int(m.inference_bytes_per_pixel) for m in model.children()
                if getattr(m, "inference_bytes_per_pixel", None) is not None]
    return sum(declared) if declared else DEFAULT_BYTES_PER_PIXEL


def estimate_inference_bytes(model: nn.Module, height: int, width: int, batch: int = 1) -> int:
    """Estimated peak bytes of one forward of ``model`` on a batch of (height, width) pairs."""
    min_h, min_w = getattr(model, "min_input_size", (1, 1))
    pixels = max(height, min_h) * max(width, min_w)
    parameters = sum(p.numel() * p.element_size() for p in model.parameters())
    return parameters + batch * pixels * (bytes_per_pixel(model) + IMAGE_BYTES_PER_PIXEL)


def _cgroup_free_bytes() -> int | None:
    """Room left under this process's cgroup (v2) memory limit, if it has one."""
    limit_file, usage_file = Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory.current")
    try:
        limit = limit_file.read_text().strip()
        if limit == "max":
            return None
        return max(0, int(limit) - int(usage_file.read_text().strip()))
    except (OSError, ValueError):
        return None


def available_bytes(device: torch.device | str = "cpu") -> int | None:
    """Free memory for a new allocation on ``device``: free GPU memory for CUDA; for the CPU the smaller
    of the kernel's MemAvailable and the room under a cgroup limit. None where it cannot be told."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    if device.type != "cpu":
        return None
    available = None
    try:
        with open("/proc/meminfo") as stream:
            for line in stream:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if available is None and hasattr(os, "sysconf"):
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            available = None
    room = _cgroup_free_bytes()
    if room is not None:
        available = room if available is None else min(available, room)
    return available


def _gb(value: float) -> str:
    return f"{value / 2**30:.1f} GB"


def check_inference_memory(model: nn.Module, height: int, width: int, *, batch: int = 1,
                           device: torch.device | str = "cpu", what: str = "the images",
                           override_flag: str = "--no-memory-check", scale_option: str = "--scale",
                           current_scale: float = 1.0) -> int:
    """Raise :class:`MemoryBudgetError` when the estimated peak of a forward exceeds the free memory.

    Returns the estimate in bytes. The message names both numbers and the ways out: a ``scale_option``
    value that would fit (relative to ``current_scale``, the scale that gave height × width), smaller
    images, or ``override_flag`` to run anyway.
    """
    needed = estimate_inference_bytes(model, height, width, batch)
    free = available_bytes(device)
    if free is not None and needed > free:
        fits = current_scale * math.sqrt(free / needed) * 0.9
        raise MemoryBudgetError(
            f"{what} ({height}x{width}, batch {batch}) would need about {_gb(needed)} on {device} but "
            f"{_gb(free)} is free; use {scale_option} {fits:.2g} or less, smaller images, or {override_flag} "
            "to try anyway"
        )
    return needed
