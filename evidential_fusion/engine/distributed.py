"""Multi-process training under ``torchrun``: detection, process group, DDP wrap and small collectives.

The same code runs with one process (``python train.py``) or N (``torchrun --nproc_per_node=N
train.py``): :func:`setup_distributed` reads the launcher's environment (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``), joins the process group with gloo on CPU or NCCL on
CUDA, and picks the device (``cuda:LOCAL_RANK``). With one process every helper here is a no-op.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class LaunchInfo:
    """What the launcher says about this process (all 0/1 when not launched by torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


@dataclass(frozen=True)
class DistributedContext:
    """This process's place in the job and the device it trains on."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None  # None: single process, no process group
    owns_process_group: bool  # True when setup_distributed created it (then teardown destroys it)

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that logs and writes checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def detect_launch(environ: Mapping[str, str] | None = None) -> LaunchInfo:
    """Read ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` as set by ``torchrun`` (defaults: one process)."""
    env = os.environ if environ is None else environ

    def read(key: str, default: int) -> int:
        raw = env.get(key)
        if raw is None or raw == "":
            return default
        try:
            return int(raw)
        except ValueError:
            raise ValueError(f"environment variable {key}={raw!r} is not an integer") from None

    info = LaunchInfo(rank=read("RANK", 0), world_size=read("WORLD_SIZE", 1), local_rank=read("LOCAL_RANK", 0))
    if info.world_size < 1 or not 0 <= info.rank < info.world_size:
        raise ValueError(f"inconsistent launch environment: RANK={info.rank}, WORLD_SIZE={info.world_size}")
    return info


def choose_device(preference: str | None, local_rank: int) -> torch.device:
    """``preference`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``…) or CUDA if available; ``"cuda"`` → ``cuda:LOCAL_RANK``."""
    if preference is None:
        preference = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(preference)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"device {preference!r} was asked for but CUDA is not available")
        if device.index is None:
            device = torch.device("cuda", local_rank)
    return device


def setup_distributed(device: str | None = None, timeout_s: float = 1800.0) -> DistributedContext:
    """Join the torchrun job (if any) and choose the device.

    Uses an already-initialised default process group if there is one; otherwise, when
    ``WORLD_SIZE > 1``, initialises it from the environment with NCCL for CUDA devices and gloo for CPU.
    """
    info = detect_launch()
    target = choose_device(device, info.local_rank)
    if target.type == "cuda":
        torch.cuda.set_device(target)
    if dist.is_available() and dist.is_initialized():
        return DistributedContext(dist.get_rank(), dist.get_world_size(), info.local_rank, target,
                                  dist.get_backend(), owns_process_group=False)
    if not info.distributed:
        return DistributedContext(0, 1, info.local_rank, target, None, owns_process_group=False)
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this PyTorch build has no torch.distributed")
    backend = "nccl" if target.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, timeout=timedelta(seconds=timeout_s))
    return DistributedContext(dist.get_rank(), dist.get_world_size(), info.local_rank, target, backend,
                              owns_process_group=True)


def teardown_distributed(context: DistributedContext) -> None:
    """Destroy the process group if :func:`setup_distributed` created it."""
    if context.owns_process_group and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: nn.Module, context: DistributedContext, find_unused_parameters: bool = False) -> nn.Module:
    """``DistributedDataParallel`` around ``model`` (already on ``context.device``) when distributed.

    DDP broadcasts rank 0's parameters and buffers to every rank, so all start identical.
    """
    if not context.distributed:
        return model
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=device_ids, find_unused_parameters=find_unused_parameters)


def unwrap_model(model: nn.Module) -> nn.Module:
    """The user's module inside a DDP (or DataParallel) wrapper."""
    return model.module if isinstance(model, DistributedDataParallel | nn.DataParallel) else model


def all_reduce_mean(values: Tensor, context: DistributedContext) -> Tensor:
    """Mean of ``values`` over all processes (a copy; the input is unchanged)."""
    if not context.distributed:
        return values.clone()
    reduced = values.detach().clone()
    dist.all_reduce(reduced, op=dist.ReduceOp.SUM)
    return reduced / context.world_size


def all_gather_objects(value: Any, context: DistributedContext) -> list[Any]:
    """``[value of rank 0, value of rank 1, ...]`` on every process (picklable values)."""
    if not context.distributed:
        return [value]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def barrier(context: DistributedContext) -> None:
    if context.distributed:
        dist.barrier()
