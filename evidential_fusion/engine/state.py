"""The exact-resume training state: what it holds, how it is written and how it is read back.

A training checkpoint is a dict of tensors and plain values only, so it loads with
``torch.load(..., weights_only=True)``::

    format         "evidential_fusion.training_state"
    version        1
    model          the model's state dict (without any DDP ``module.`` prefix)
    optimizer      optimizer.state_dict() (group names included)
    scheduler      scheduler.state_dict()
    progress       {"step", "epoch", "step_in_epoch"}: optimiser steps done, the current epoch and the
                   steps done inside it (the data position, see :mod:`.sampling`)
    rng            one entry per process: Python, NumPy, PyTorch CPU (and CUDA) RNG states as tensors
    world_size     number of processes that wrote it
    config         TrainConfig.to_dict() of the run
    model_spec     what rebuilds the model, as a model file records it: {"model": zoo name or
                   "package.module:function", "config": its keyword configuration, "as_branch": the
                   branch name of a one-branch fusion or None} (model_spec_of); None when the model has
                   no name. With it the checkpoint is a model too: ``--model run/checkpoints/step_N.pt``.

Files are written with :func:`evidential_fusion.checkpoint.save_atomic` (temporary file + rename), so
an interrupted save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from evidential_fusion.checkpoint import (
    CheckpointError,
    check_state_dict,
    load_matching_state_dict,
    load_safely,
    save_atomic,
)
from evidential_fusion.weights_file import TRAINING_STATE_FORMAT, check_model_spec, model_spec_of

STATE_FORMAT = TRAINING_STATE_FORMAT
STATE_VERSION = 1
_REQUIRED = ("model", "optimizer", "scheduler", "progress", "rng")
#: What an optimiser's or scheduler's ``load_state_dict`` raises on a state of another shape or type.
_STATE_ERRORS = (ValueError, KeyError, RuntimeError, TypeError, AttributeError, IndexError, OverflowError)


@dataclass
class Progress:
    """Where training stands: optimiser steps done, current epoch, steps done within it."""

    step: int = 0
    epoch: int = 0
    step_in_epoch: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


# ----------------------------------------------------------------------------- RNG states
def capture_rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """The global Python, NumPy and PyTorch RNG states as tensors and plain values."""
    python_version, python_internal, python_gauss = random.getstate()
    numpy_kind, numpy_key, numpy_pos, numpy_has_gauss, numpy_gauss = np.random.get_state()
    state: dict[str, Any] = {
        "python": {
            "version": int(python_version),
            "internal": torch.tensor(python_internal, dtype=torch.int64),
            "gauss_next": python_gauss,
        },
        "numpy": {
            "kind": str(numpy_kind),
            "key": torch.from_numpy(np.asarray(numpy_key, dtype=np.int64)),
            "pos": int(numpy_pos),
            "has_gauss": int(numpy_has_gauss),
            "cached_gaussian": float(numpy_gauss),
        },
        "torch": torch.get_rng_state(),
        "cuda": None,
    }
    if device is not None and device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng_state(state: dict[str, Any], device: torch.device | None = None) -> None:
    """Inverse of :func:`capture_rng_state`.

    Raises:
        CheckpointError: ``state`` holds values the RNGs refuse (a corrupt checkpoint's); the global
            RNGs are then left as they were.
    """
    saved = capture_rng_state(device)
    try:
        _set_rng_state(state, device)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError, AttributeError, OverflowError) as err:
        _set_rng_state(saved, device)
        raise CheckpointError(f"the RNG states of the checkpoint are corrupt: {type(err).__name__}: "
                              f"{' '.join(str(err).split())[:160]}") from None


def _set_rng_state(state: dict[str, Any], device: torch.device | None) -> None:
    """Set the global Python, NumPy and PyTorch RNGs from a :func:`capture_rng_state` dict."""
    python = state["python"]
    random.setstate((python["version"], tuple(int(v) for v in python["internal"].tolist()), python["gauss_next"]))
    numpy = state["numpy"]
    key = numpy["key"].numpy().astype(np.uint32)
    np.random.set_state((numpy["kind"], key, numpy["pos"], numpy["has_gauss"], numpy["cached_gaussian"]))
    torch.set_rng_state(state["torch"].cpu())
    if device is not None and device.type == "cuda" and state.get("cuda") is not None:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


# ----------------------------------------------------------------------------- write / read
def build_training_state(
    model: nn.Module,
    optimizer: Optimizer,
    scheduler: LRScheduler,
    progress: Progress,
    rng_states: list[dict[str, Any]],
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint payload (see the module docstring); ``model`` must be the unwrapped module."""
    return {
        "format": STATE_FORMAT,
        "version": STATE_VERSION,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "progress": progress.as_dict(),
        "rng": list(rng_states),
        "world_size": len(rng_states),
        "config": config or {},
        "model_spec": model_spec_of(model),
    }


def save_training_state(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` atomically (the previous file at ``path`` survives a failed write)."""
    return save_atomic(payload, path)


def load_training_state(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a training checkpoint with ``weights_only=True`` and check that it is one.

    Raises:
        CheckpointError: unreadable/corrupt file, or a file that is not a training state of this engine
            (e.g. a bare model state dict: load that into the model instead of resuming from it).
    """
    return check_training_state(load_safely(path, map_location=map_location), path)


def check_training_state(payload: Any, path: str | os.PathLike) -> dict[str, Any]:
    """``payload`` (a loaded checkpoint of ``path``) if it is a complete training state of this engine;
    otherwise :class:`CheckpointError` as in :func:`load_training_state`."""
    if not isinstance(payload, dict) or not _equals(payload.get("format"), STATE_FORMAT):
        found = sorted(map(str, payload))[:8] if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"{str(path)!r} is not a training checkpoint of evidential_fusion.engine (found {found}); "
            "to start from model weights only, load them into the model before training instead of resuming"
        )
    if not _equals(payload.get("version"), STATE_VERSION):
        shown = " ".join(repr(payload.get("version")).split())[:40]
        raise CheckpointError(
            f"{str(path)!r} is training-state version {shown}; this engine reads version {STATE_VERSION}"
        )
    missing = [key for key in _REQUIRED if key not in payload]
    if missing:
        raise CheckpointError(f"training checkpoint {str(path)!r} lacks {missing}; the file is incomplete")
    problem = _structure_problem(payload)
    if problem is not None:
        raise CheckpointError(f"training checkpoint {str(path)!r} is corrupt or not of this format: {problem}")
    check_state_dict(payload["model"], f"training checkpoint {str(path)!r}")
    return payload


def _equals(value: Any, expected: str | int) -> bool:
    """``value == expected`` for a value of the same type only (no tensor comparison from a bad file)."""
    return type(value) is type(expected) and value == expected


def _structure_problem(payload: dict[str, Any]) -> str | None:
    """What in a training state's entries has the wrong type (see the module docstring), or ``None``."""
    progress = payload["progress"]
    if not isinstance(progress, dict) or not all(
            type(progress.get(key)) is int and progress[key] >= 0 for key in ("step", "epoch", "step_in_epoch")):
        return "its progress is not {'step', 'epoch', 'step_in_epoch'} of whole numbers"
    optimizer = payload["optimizer"]
    if not (isinstance(optimizer, dict) and isinstance(optimizer.get("state"), dict)
            and isinstance(optimizer.get("param_groups"), list)
            and all(isinstance(group, dict) for group in optimizer["param_groups"])):
        return "its optimizer entry is not an optimiser's state dict"
    if not isinstance(payload["scheduler"], dict):
        return "its scheduler entry is not a scheduler's state dict"
    rng = payload["rng"]
    if not isinstance(rng, list) or not rng or not all(_rng_state_ok(state) for state in rng):
        return "its rng entry is not a list of RNG states (Python, NumPy, PyTorch)"
    if not isinstance(payload.get("config", {}), dict):
        return "its config entry is not a dict"
    if payload.get("model_spec") is not None:
        try:
            check_model_spec(payload["model_spec"], "it")
        except CheckpointError:
            return "its model_spec entry is not a model name, a configuration and an optional branch name"
    return None


def _rng_state_ok(state: Any) -> bool:
    """Whether ``state`` has the entries and types :func:`capture_rng_state` writes."""
    if not isinstance(state, dict):
        return False
    python, numpy, generator = state.get("python"), state.get("numpy"), state.get("torch")
    cuda = state.get("cuda")
    return (isinstance(python, dict) and type(python.get("version")) is int
            and _integer_tensor(python.get("internal"), 625)
            and (python.get("gauss_next") is None or type(python.get("gauss_next")) is float)
            and isinstance(numpy, dict) and isinstance(numpy.get("kind"), str)
            and _integer_tensor(numpy.get("key"), 624) and type(numpy.get("pos")) is int
            and type(numpy.get("has_gauss")) is int and type(numpy.get("cached_gaussian")) is float
            and isinstance(generator, torch.Tensor) and generator.dtype == torch.uint8 and generator.dim() == 1
            and (cuda is None or (isinstance(cuda, torch.Tensor) and cuda.dtype == torch.uint8)))


def _integer_tensor(value: Any, length: int) -> bool:
    """A 1-D int64 tensor of ``length`` entries."""
    return isinstance(value, torch.Tensor) and value.dtype == torch.int64 and tuple(value.shape) == (length,)


def apply_training_state(
    payload: dict[str, Any], model: nn.Module, optimizer: Optimizer, scheduler: LRScheduler, path: str = "checkpoint"
) -> Progress:
    """Load model, optimiser and scheduler state from ``payload``; return its :class:`Progress`.

    Raises :class:`CheckpointError` naming what does not fit (model keys/shapes, optimiser groups).
    """
    load_matching_state_dict(model, payload["model"], what=f"training checkpoint {path!r}")
    saved_groups = [g.get("name") for g in payload["optimizer"]["param_groups"]]
    current_groups = [g.get("name") for g in optimizer.param_groups]
    if saved_groups != current_groups:
        raise CheckpointError(
            f"training checkpoint {path!r} has optimiser groups {saved_groups} but this run builds {current_groups}; "
            "resume with the same param_groups rules"
        )
    try:
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
    except _STATE_ERRORS as err:
        detail = " ".join(str(err).split())[:160]
        raise CheckpointError(f"training checkpoint {path!r} does not fit this optimiser/scheduler, or its state "
                              f"is corrupt: {type(err).__name__}: {detail}") from None
    progress = payload["progress"]
    return Progress(int(progress["step"]), int(progress["epoch"]), int(progress["step_in_epoch"]))
