"""ELFNet's model files and the default model shipped in the repository.

An ELFNet model file is a model file of the core (:mod:`evidential_fusion.model_file`, read back with
``weights_only=True``) whose model is ``elfnet`` or ``elfnet_lite`` and whose configuration is the
branch configuration ``{"pcwnet": {...}, "sttr": {...}}``; floating weights are stored in float16. A
model with a post-hoc calibration (``model.calibration``, :mod:`evidential_fusion.calibration`) keeps
its ``calibration.*`` tensors at their own precision (float64), and loading attaches it again, so the
commands apply it (``metadata["calibration"]`` records how it was fitted).

:func:`export_model` writes one from a model or a state dict, :func:`load_model` builds the ELFNet it
describes and loads it in float32. :data:`DEFAULT_MODEL` is the ELFNet-lite trained by this project
on synthetic scenes (see ``default/MODEL_CARD.md`` beside this file).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from evidential_fusion.checkpoint import CheckpointError, load_safely
from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.model_file import (
    check_model_file_payload,
    model_from_payload,
    write_model_file,
)

ELFNET_MODELS = ("elfnet", "elfnet_lite")
DEFAULT_DIR = Path(__file__).with_name("default")
DEFAULT_MODEL = DEFAULT_DIR / "elfnet_lite_synthetic.pt"


def _json_safe(value: Any) -> Any:
    """Round-trip through JSON: tuples become lists and anything exotic is refused early."""
    return json.loads(json.dumps(value))


def zoo_name(config: Mapping[str, Mapping[str, Any]]) -> str:
    """``elfnet_lite`` for the ELFNet-lite configuration, else ``elfnet`` (whose builder takes any)."""
    from .lite import LITE_CONFIG

    return "elfnet_lite" if _json_safe(dict(config)) == _json_safe(LITE_CONFIG) else "elfnet"


def export_model(
    source: EvidentialFusion | Mapping[str, Tensor],
    config: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike,
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype = torch.float16,
) -> Path:
    """Write an ELFNet model file (atomically): floating tensors stored as ``dtype``, the rest (and the
    ``calibration.*`` tensors of a post-hoc calibration) unchanged.

    Args:
        source: the model, or its state dict.
        config: the branch configuration it was built with (``{"pcwnet": ..., "sttr": ...}``).
        path: the file to write.
        metadata: JSON-serialisable facts kept with the weights (recipe, command, seed, time, machine).
    """
    state = source.state_dict() if isinstance(source, torch.nn.Module) else dict(source)
    return write_model_file(path, zoo_name(config), config, state, metadata, dtype)


def read_model_file(path: str | os.PathLike) -> dict[str, Any]:
    """The checked payload of an ELFNet model file (see the module docstring)."""
    return _checked_model_payload(load_safely(path), path)


def _checked_model_payload(payload: Any, path: str | os.PathLike) -> dict[str, Any]:
    """The checked payload of a model file of the core whose model is ELFNet's."""
    payload = check_model_file_payload(payload, path)
    if payload["model"] not in ELFNET_MODELS:
        raise CheckpointError(f"{str(path)!r} is a model file of {payload['model']!r}, not of ELFNet; run it with "
                              "--model FILE")
    return payload


def is_model_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an ELFNet model file (never raises)."""
    try:
        read_model_file(path)
    except CheckpointError:
        return False
    return True


def load_model(path: str | os.PathLike = DEFAULT_MODEL) -> tuple[EvidentialFusion, dict[str, Any]]:
    """Build and load the ELFNet of a model file (float32, eval mode). Returns (model, metadata)."""
    if not Path(path).is_file():
        raise CheckpointError(f"model file not found: {path}")
    return _model_from_payload(read_model_file(path), path)


def _model_from_payload(payload: dict[str, Any], path: str | os.PathLike) -> tuple[EvidentialFusion, dict[str, Any]]:
    return model_from_payload(payload, path), dict(payload.get("metadata", {}))


def model_state_of_training_checkpoint(path: str | os.PathLike) -> dict[str, Tensor]:
    """The model state dict inside an ``elfnet train`` checkpoint."""
    from evidential_fusion.engine.state import load_training_state

    return dict(load_training_state(path)["model"])
