"""Will a run fit? An estimate of its peak memory from the image sizes and the model, checked against
the memory this process may still take (or the GPU has free), before any full image is decoded.

The estimate has two parts:

* the model's: ``parameters + batch · h · w · (bytes_per_pixel + IMAGE_BYTES_PER_PIXEL)``, where h, w are
  the sizes the model really sees (raised to its ``min_input_size``) and ``bytes_per_pixel`` is what the
  model declares in ``inference_bytes_per_pixel`` (a composition adds up its branches'; the numbers come
  from ``benchmarks/memory_per_pixel.py``), or :data:`DEFAULT_BYTES_PER_PIXEL` for one that declares none;
* the host's, for inputs read from files (``predict``): one image decoded at its full size H × W
  (:data:`DECODE_BYTES_PER_PIXEL`) beside its file, the batch's maps (:data:`MAP_BYTES_PER_PIXEL`) and one
  pair's encoded outputs (:data:`ENCODE_BYTES_PER_PIXEL`) at the size they are written: H × W for outputs
  at the input's size, which do not shrink with ``--scale``, or the size the model runs at for outputs
  written there (``--output-size processed``). A scale is suggested only where one fits, with the option
  that writes the outputs at the processed size where only that makes one fit.

What may still be taken on the CPU is the least of the kernel's MemAvailable, the room under the
cgroup's memory limit (v2 ``memory.max`` or v1 ``memory.limit_in_bytes``) and the room under the address
space limit (``ulimit -v``, RLIMIT_AS).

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
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from evidential_fusion.contract import inference_bytes_per_pixel, min_input_size

DEFAULT_BYTES_PER_PIXEL = 16_384  # for a model that declares nothing: above every model measured here
IMAGE_BYTES_PER_PIXEL = 2 * (3 + 3 * 4)  # two decoded uint8 RGB images and their float32 copies
DECODE_BYTES_PER_PIXEL = 2 * 3  # one uint8 RGB image at full size and its RGB copy; bounds a reduced decode too
MAP_BYTES_PER_PIXEL = 5 * 4 * 2  # up to five float32 maps per pair at H x W, each beside its resize
ENCODE_BYTES_PER_PIXEL = 90  # one pair's files (3 PFM, 2 NPY, 4 PNG) and their float64/RGB intermediates

CGROUP_V2 = Path("/sys/fs/cgroup")
CGROUP_V1 = Path("/sys/fs/cgroup/memory")


class MemoryBudgetError(RuntimeError):
    """The estimated peak memory of a run exceeds what is available."""


def bytes_per_pixel(model: nn.Module) -> int:
    """The model's declared inference memory per input pixel (its input contract's
    ``inference_bytes_per_pixel``), else the sum over its direct sub-modules that declare one, else
    :data:`DEFAULT_BYTES_PER_PIXEL`.

    Example:
        >>> branch = torch.nn.Identity()
        >>> branch.inference_bytes_per_pixel = 100
        >>> bytes_per_pixel(torch.nn.Sequential(branch, torch.nn.Identity())), bytes_per_pixel(torch.nn.Identity())
        (100, 16384)
    """
    own = inference_bytes_per_pixel(model)
    if own is not None:
        return own
    declared = [value for m in model.children() if (value := inference_bytes_per_pixel(m)) is not None]
    return sum(declared) if declared else DEFAULT_BYTES_PER_PIXEL


def estimate_inference_bytes(model: nn.Module, height: int, width: int, batch: int = 1) -> int:
    """Estimated peak bytes of one forward of ``model`` on a batch of (height, width) pairs."""
    min_h, min_w = min_input_size(model)
    pixels = max(height, min_h) * max(width, min_w)
    parameters = sum(p.numel() * p.element_size() for p in model.parameters())
    return parameters + batch * pixels * (bytes_per_pixel(model) + IMAGE_BYTES_PER_PIXEL)


def estimate_host_bytes(input_size: tuple[int, int] | None, batch: int = 1, file_bytes: int = 0,
                        output_size: tuple[int, int] | None = None) -> int:
    """Host bytes of a run on image files: an image decoded at its full ``input_size`` (H, W) beside its
    file of ``file_bytes``, the batch's maps and one pair's encoded outputs at ``output_size`` (h, w), the
    size they are written at (default: the input's); 0 without an input size.

    Example:
        >>> estimate_host_bytes((1000, 1000)) // 10**6
        136
        >>> estimate_host_bytes((1000, 1000), output_size=(100, 100)) // 10**6
        7
        >>> estimate_host_bytes(None)
        0
    """
    if input_size is None:
        return 0
    out_h, out_w = output_size or input_size
    decoded = input_size[0] * input_size[1] * DECODE_BYTES_PER_PIXEL
    return file_bytes + decoded + out_h * out_w * (batch * MAP_BYTES_PER_PIXEL + ENCODE_BYTES_PER_PIXEL)


def _read_int(path: Path) -> int | None:
    """The integer in a one-line file such as a cgroup limit (None: missing, unreadable or ``max``)."""
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def cgroup_free_bytes(v2: Path = CGROUP_V2, v1: Path = CGROUP_V1) -> int | None:
    """Room left under this process's cgroup memory limit (v2 ``memory.max``, else v1
    ``memory.limit_in_bytes``), if it has one (a v1 limit near 2⁶³ means none).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as root:
        ...     _ = Path(root, "memory.max").write_text("1000\\n")
        ...     _ = Path(root, "memory.current").write_text("300\\n")
        ...     cgroup_free_bytes(Path(root), Path(root, "none"))
        700
    """
    for limit_name, usage_name, folder in (("memory.max", "memory.current", v2),
                                           ("memory.limit_in_bytes", "memory.usage_in_bytes", v1)):
        limit, usage = _read_int(folder / limit_name), _read_int(folder / usage_name)
        if limit is not None and limit < 2**60:
            return max(0, limit - (usage or 0))
    return None


def _proc_kib_field(path: str, field: str) -> int | None:
    """The ``field:  N kB`` line of a /proc file, in bytes; None where the file or the line is missing."""
    try:
        with open(path) as stream:
            for line in stream:
                if line.startswith(f"{field}:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _address_space_in_use() -> int | None:
    """This process's virtual size (VmSize of /proc/self/status), in bytes."""
    return _proc_kib_field("/proc/self/status", "VmSize")


def address_space_room(limit: Callable[[], int | None] | None = None,
                       in_use: Callable[[], int | None] | None = None) -> int | None:
    """Room left under the soft address-space limit (``ulimit -v``, RLIMIT_AS), None where unlimited.

    Example:
        >>> address_space_room(lambda: 4 * 2**30, lambda: 3 * 2**30) == 2**30
        True
    """
    soft = _rlimit_as() if limit is None else limit()
    if soft is None:
        return None
    used = (in_use or _address_space_in_use)()
    return max(0, soft - (used or 0))


def _rlimit_as() -> int | None:
    """The soft RLIMIT_AS in bytes, None where unlimited or unknown (no ``resource`` module)."""
    try:
        import resource
    except ImportError:
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    return None if soft == resource.RLIM_INFINITY or soft < 0 else int(soft)


def _mem_available() -> int | None:
    """The kernel's MemAvailable (else the free physical pages), in bytes."""
    available = _proc_kib_field("/proc/meminfo", "MemAvailable")
    if available is not None:
        return available
    if hasattr(os, "sysconf"):
        try:
            return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            return None
    return None


def available_bytes(device: torch.device | str = "cpu") -> int | None:
    """Free memory for a new allocation on ``device``: free GPU memory for CUDA; for the CPU the least of
    MemAvailable, the room under a cgroup limit and the room under RLIMIT_AS. None where it cannot be told."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    if device.type != "cpu":
        return None
    known = [value for value in (_mem_available(), cgroup_free_bytes(), address_space_room()) if value is not None]
    return min(known) if known else None


def _gb(value: float) -> str:
    return f"{value / 2**30:.1f} GB"


def _floor_2_digits(value: float) -> float:
    """``value`` rounded down to two significant digits (a suggestion must not round up past the fit)."""
    digits = 1 - math.floor(math.log10(value))
    return math.floor(value * 10**digits) / 10**digits


def _needs(model: nn.Module, size: tuple[int, int], batch: int, device: torch.device,
           input_size: tuple[int, int] | None, file_bytes: int,
           processed_outputs: bool = False) -> list[tuple[torch.device, int]]:
    """(device, bytes) the run needs at a model input of ``size`` (outputs written at ``size`` where
    ``processed_outputs``, else at ``input_size``): all on the CPU for a CPU run; the model's part on the
    device and the host's on the CPU otherwise."""
    model_part = estimate_inference_bytes(model, *size, batch)
    host_part = estimate_host_bytes(input_size, batch, file_bytes, size if processed_outputs else None)
    if device.type == "cpu":
        return [(device, model_part + host_part)]
    return [(device, model_part), (torch.device("cpu"), host_part)]


def _first_shortfall(needs: list[tuple[torch.device, int]],
                     free: Callable[[torch.device], int | None]) -> tuple[torch.device, int, int] | None:
    """(device, needed, free) of the first need that does not fit, None when all fit."""
    for where, needed in needs:
        room = free(where)
        if room is not None and needed > room:
            return where, needed, room
    return None


def fitting_scale(model: nn.Module, full_size: tuple[int, int], batch: int, device: torch.device | str,
                  input_size: tuple[int, int] | None = None, file_bytes: int = 0, start: float = 1.0,
                  free: Callable[[torch.device], int | None] | None = None,
                  processed_outputs: bool = False) -> float | None:
    """The largest two-digit scale below ``start`` at which the run passes the check (the same estimate,
    the same free memory), or None where no scale fits (the parts at the input's size alone are too much).
    ``processed_outputs``: the outputs are written at the size the model runs at, so they shrink with it.

    Example:
        >>> model = nn.Conv2d(3, 4, 1)
        >>> model.inference_bytes_per_pixel = 1000
        >>> room = lambda device: 10**8
        >>> scale = fitting_scale(model, (1000, 1000), 1, "cpu", start=1.0, free=room)
        >>> scale, fitting_scale(model, (1000, 1000), 1, "cpu", (1000, 1000), start=1.0, free=room)
        (0.31, None)
        >>> fitting_scale(model, (1000, 1000), 1, "cpu", (1000, 1000), start=1.0, free=room, processed_outputs=True)
        0.28
    """
    device = torch.device(device)
    free = free or available_bytes  # looked up now, so that a test's stand-in is the one used

    def fits(scale: float) -> bool:
        size = (max(1, round(full_size[0] * scale)), max(1, round(full_size[1] * scale)))
        needs = _needs(model, size, batch, device, input_size, file_bytes, processed_outputs)
        return _first_shortfall(needs, free) is None

    high, low = start, start / 2
    while not fits(low):  # halve until a scale fits (memory only grows with the scale)
        if low < 1e-9 or min(full_size) * low < 0.5:  # a 1x1 run does not fit either
            return None
        high, low = low, low / 2
    for _ in range(30):  # then narrow down the largest that fits
        middle = (low + high) / 2
        low, high = (middle, high) if fits(middle) else (low, middle)
    scale = _floor_2_digits(low)
    return scale if scale > 0 and fits(scale) else None


def _way_out(model: nn.Module, size: tuple[int, int], full: tuple[int, int], batch: int, device: torch.device,
             input_size: tuple[int, int] | None, file_bytes: int, current_scale: float, scale_option: str,
             processed_outputs: bool, processed_option: str | None) -> str:
    """The way out of a refusal at a model input of ``size``: a scale that passes the same check; else,
    where the outputs at the input's size are what does not fit, a scale that passes it with the outputs
    written at the processed size (``processed_option``); else why no scale fits."""
    scale = fitting_scale(model, full, batch, device, input_size, file_bytes, start=current_scale,
                          processed_outputs=processed_outputs)
    if scale is not None:
        return f"use {scale_option} {scale:g} or less, smaller images"
    at_input = _gb(estimate_host_bytes(input_size, batch, file_bytes))
    if processed_option is not None and not processed_outputs and input_size is not None:
        needs = _needs(model, size, batch, device, input_size, file_bytes, processed_outputs=True)
        scale = (current_scale if _first_shortfall(needs, available_bytes) is None else
                 fitting_scale(model, full, batch, device, input_size, file_bytes, start=current_scale,
                               processed_outputs=True))
        if scale is not None:
            return (f"no {scale_option} fits with the outputs at the input's size {full[0]}x{full[1]}, which alone "
                    f"need {at_input}; use {scale_option} {scale:g} {processed_option} (or a smaller scale) to "
                    "write them at the size the model runs at, crop or downscale the images first")
    if processed_outputs and input_size is not None:
        decode = _gb(file_bytes + input_size[0] * input_size[1] * DECODE_BYTES_PER_PIXEL)
        return (f"no {scale_option} fits, even with the outputs at the processed size (decoding the input at its "
                f"size {full[0]}x{full[1]} alone needs {decode}); crop or downscale the images first")
    return (f"no {scale_option} fits, as the outputs at the input's size {full[0]}x{full[1]} alone need {at_input}; "
            "crop or downscale the images first")


def check_inference_memory(model: nn.Module, height: int, width: int, *, batch: int = 1,
                           device: torch.device | str = "cpu", what: str = "the images",
                           override_flag: str = "--no-memory-check", scale_option: str = "--scale",
                           current_scale: float = 1.0, input_size: tuple[int, int] | None = None,
                           file_bytes: int = 0, processed_outputs: bool = False,
                           processed_option: str | None = None) -> int:
    """Raise :class:`MemoryBudgetError` when the estimated peak of a run exceeds the free memory.

    ``height`` × ``width`` is what the model sees (at ``current_scale``); ``input_size`` (H, W) and
    ``file_bytes`` add what a run on image files needs besides the model: the decode at the input's size
    and the outputs at the size they are written, the input's (no scale reduces them) or, with
    ``processed_outputs``, ``height`` × ``width``. Returns the estimate in bytes (all devices together).
    The message names the numbers and the ways out: a ``scale_option`` value that then passes this same
    check, or one that passes it together with ``processed_option`` (the option that writes the outputs
    at the processed size, e.g. ``--output-size processed``) where only that makes one fit (none where
    none does), smaller images, or ``override_flag`` to run anyway.

    Example:
        >>> model = nn.Conv2d(3, 4, 1)
        >>> model.inference_bytes_per_pixel = 1000
        >>> check_inference_memory(model, 10, 10) > 0
        True
    """
    device = torch.device(device)
    needs = _needs(model, (height, width), batch, device, input_size, file_bytes, processed_outputs)
    shortfall = _first_shortfall(needs, available_bytes)
    if shortfall is not None:
        where, needed, free = shortfall
        full = input_size or (max(1, round(height / current_scale)), max(1, round(width / current_scale)))
        way = _way_out(model, (height, width), full, batch, device, input_size, file_bytes, current_scale,
                       scale_option, processed_outputs, processed_option)
        raise MemoryBudgetError(
            f"{what} ({height}x{width}, batch {batch}) would need about {_gb(needed)} on {where} but "
            f"{_gb(free)} is free; {way}, or {override_flag} to try anyway")
    return sum(needed for _, needed in needs)
