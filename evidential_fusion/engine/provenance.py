"""Where a result was measured: the machine (CPU model, instruction sets, cores, versions) and the
commit, recorded beside every exported model and benchmark result so that numbers from two machine
kinds are never compared by accident.

Example:
    >>> from evidential_fusion.engine.provenance import machine_description
    >>> sorted(machine_description())
    ['cores', 'cpu', 'isa', 'python', 'system', 'torch', 'torch_threads']
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import torch

#: The CPU features that decide which kernels and thresholds are fast (reported where the CPU has them).
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def _cpuinfo_fields() -> tuple[str | None, list[str]]:
    """The first CPU's model name and flags from ``/proc/cpuinfo`` (None and [] where unreadable)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            lines = handle.read().splitlines()
    except OSError:
        return None, []
    fields: dict[str, str] = {}
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields.get("model name"), fields.get("flags", "").split()


def machine_description() -> dict[str, Any]:
    """CPU model, its instruction sets among :data:`ISA_FLAGS`, core count, torch threads, Python,
    PyTorch and the operating system."""
    model, flags = _cpuinfo_fields()
    return {"cpu": model or platform.processor() or platform.machine(),
            "isa": [flag for flag in ISA_FLAGS if flag in flags], "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "python": platform.python_version(), "system": platform.system()}


def git_commit(folder: str | os.PathLike | None = None) -> str | None:
    """The commit checked out in ``folder`` (default: this package's), or None outside a git clone."""
    where = Path(folder) if folder is not None else Path(__file__).resolve().parent
    try:
        found = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=where)
    except (OSError, subprocess.CalledProcessError):
        return None
    return found.stdout.strip() or None
