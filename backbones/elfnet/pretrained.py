"""Model files that carry their own configuration, and the default model shipped in the repository.

A *model file* is a ``torch.save`` of plain data (read back with ``weights_only=True``)::

    {"format": MODEL_FORMAT, "config": {"pcwnet": {...}, "sttr": {...}},
     "state_dict": {name: tensor (fp16 for floating tensors)}, "metadata": {...}}

A model with a post-hoc calibration (``model.calibration``, :mod:`evidential_fusion.calibration`)
keeps its ``calibration.*`` tensors at their own precision (float64) in the state dict, and
:func:`load_model` attaches it again, so the commands apply it (``metadata["calibration"]`` records
how it was fitted).

:func:`export_model` writes one from a model or an ``elfnet train`` checkpoint, :func:`load_model`
builds the ELFNet it describes and loads it in float32. :data:`DEFAULT_MODEL` is the ELFNet-lite
trained by this project on synthetic scenes (see ``default/MODEL_CARD.md`` beside this file).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from evidential_fusion.calibration import CALIBRATION_PREFIX, calibration_from_state_dict
from evidential_fusion.checkpoint import (
    CheckpointError,
    compare_keys,
    load_matching_state_dict,
    load_safely,
    save_atomic,
)
from evidential_fusion.compose import EvidentialFusion

from .model import build_elfnet

MODEL_FORMAT = "evidential_fusion.elfnet_model"
MODEL_VERSION = 1
DEFAULT_DIR = Path(__file__).with_name("default")
DEFAULT_MODEL = DEFAULT_DIR / "elfnet_lite_synthetic.pt"


def _json_safe(value: Any) -> Any:
    """Round-trip through JSON: tuples become lists and anything exotic is refused early."""
    return json.loads(json.dumps(value))


def export_model(
    source: EvidentialFusion | Mapping[str, Tensor],
    config: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike,
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype = torch.float16,
) -> Path:
    """Write a model file (atomically): floating tensors stored as ``dtype``, the rest (and the
    ``calibration.*`` tensors of a post-hoc calibration) unchanged.

    Args:
        source: the model, or its state dict.
        config: the branch configuration it was built with (``{"pcwnet": ..., "sttr": ...}``).
        path: the file to write.
        metadata: JSON-serialisable facts kept with the weights (recipe, command, seed, time, machine).
    """
    state = source.state_dict() if isinstance(source, torch.nn.Module) else dict(source)
    stored = {
        key: value.detach().to("cpu", dtype)
        if value.is_floating_point() and not key.startswith(CALIBRATION_PREFIX) else value.detach().cpu()
        for key, value in state.items()
    }
    payload = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "config": _json_safe(dict(config)),
        "state_dict": stored,
        "metadata": _json_safe(dict(metadata or {})),
    }
    return save_atomic(payload, path)


def read_model_file(path: str | os.PathLike) -> dict[str, Any]:
    """The checked payload of a model file (see the module docstring)."""
    return _checked_model_payload(load_safely(path), path)


def _checked_model_payload(payload: Any, path: str | os.PathLike) -> dict[str, Any]:
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise CheckpointError(f"{str(path)!r} is not an ELFNet model file of this project ({MODEL_FORMAT})")
    if payload.get("version") != MODEL_VERSION:
        raise CheckpointError(f"{str(path)!r} is model-file version {payload.get('version')!r}; "
                              f"this version reads {MODEL_VERSION}")
    for key in ("config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"model file {str(path)!r} has no {key!r}; the file is incomplete")
    return payload


def is_model_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a model file (never raises)."""
    try:
        read_model_file(path)
    except CheckpointError:
        return False
    return True


def build_from_config(config: Mapping[str, Mapping[str, Any]]) -> EvidentialFusion:
    """ELFNet with the branch configuration ``config`` (random weights)."""
    unknown = set(config) - {"pcwnet", "sttr"}
    if unknown:
        raise CheckpointError(f"model configuration names unknown branches {sorted(unknown)}")
    return build_elfnet(pcwnet=dict(config.get("pcwnet", {})), sttr=dict(config.get("sttr", {})))


def load_model(path: str | os.PathLike = DEFAULT_MODEL) -> tuple[EvidentialFusion, dict[str, Any]]:
    """Build and load the ELFNet of a model file (float32, eval mode). Returns (model, metadata)."""
    if not Path(path).is_file():
        raise CheckpointError(f"model file not found: {path}")
    return _model_from_payload(read_model_file(path), path)


def _model_from_payload(payload: dict[str, Any], path: str | os.PathLike) -> tuple[EvidentialFusion, dict[str, Any]]:
    model = build_from_config(payload["config"])
    state = {k: v.float() if v.is_floating_point() and not k.startswith(CALIBRATION_PREFIX) else v
             for k, v in payload["state_dict"].items()}
    model.calibration = calibration_from_state_dict(state)
    load_matching_state_dict(model, state, what=f"model file {path}")
    return model.eval(), dict(payload.get("metadata", {}))


def model_state_of_training_checkpoint(path: str | os.PathLike) -> dict[str, Tensor]:
    """The model state dict inside an ``elfnet train`` checkpoint."""
    from evidential_fusion.engine.state import load_training_state

    return dict(load_training_state(path)["model"])


def model_of_training_state(state: Mapping[str, Tensor], path: str | os.PathLike) -> EvidentialFusion:
    """The ELFNet of a training checkpoint's model state, in whichever known configuration (the
    official one or ELFNet-lite) its tensor shapes fit."""
    from .lite import LITE_CONFIG

    for config in ({"pcwnet": {}, "sttr": {}}, LITE_CONFIG):
        model = build_from_config(config)
        report = compare_keys(state, model.state_dict())
        if not (report.missing or report.unexpected or report.mismatched):
            model.load_state_dict(state)
            return model.eval()
    raise CheckpointError(f"{path}: a training checkpoint of neither the official ELFNet nor the ELFNet-lite "
                          "configuration; export it with its configuration (pretrained.export_model) instead")


def load_any(path: str | os.PathLike) -> EvidentialFusion:
    """ELFNet from any file the commands accept, read once: a model file of this project, an ``elfnet
    train`` checkpoint, or an official ELFNet ``.tar``/``.pth`` (eval mode)."""
    from evidential_fusion.engine.state import STATE_FORMAT, check_training_state

    from .checkpoint import load_official_checkpoint

    payload = load_safely(path)
    if isinstance(payload, dict) and payload.get("format") == MODEL_FORMAT:
        return _model_from_payload(_checked_model_payload(payload, path), path)[0]
    if isinstance(payload, dict) and payload.get("format") == STATE_FORMAT:
        return model_of_training_state(check_training_state(payload, path)["model"], path)
    model = build_elfnet()
    load_official_checkpoint(model, payload, name=path)
    return model.eval()
