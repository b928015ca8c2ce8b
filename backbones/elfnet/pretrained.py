"""ELFNet's model files and the default model shipped in the repository.

An ELFNet model file is a model file of the core (:mod:`evidential_fusion.model_file`, read back with
``weights_only=True``) whose model is ``elfnet`` or ``elfnet_lite`` and whose configuration is the
branch configuration ``{"pcwnet": {...}, "sttr": {...}}``; floating weights are stored in float16. A
model with a post-hoc calibration (``model.calibration``, :mod:`evidential_fusion.calibration`) keeps
its ``calibration.*`` tensors at their own precision (float64), and loading attaches it again, so the
commands apply it (``metadata["calibration"]`` records how it was fitted). Files of the format this
project wrote before (``evidential_fusion.elfnet_model``) are still read.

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

from evidential_fusion.checkpoint import CheckpointError, compare_keys, load_safely
from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.model_file import (
    MODEL_FILE_FORMAT,
    MODEL_FILE_VERSION,
    check_model_file_payload,
    model_from_payload,
    write_model_file,
)

from .model import build_elfnet

LEGACY_FORMAT = "evidential_fusion.elfnet_model"  # the format of files written before the core's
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
    """The core payload of an ELFNet model file, a file of the earlier format converted to it."""
    if isinstance(payload, dict) and payload.get("format") == LEGACY_FORMAT:
        if payload.get("version") != 1:
            raise CheckpointError(f"{str(path)!r} is ELFNet model-file version {payload.get('version')!r}; "
                                  "this version reads 1")
        config = payload.get("config")
        if not isinstance(config, dict):
            raise CheckpointError(f"model file {str(path)!r} has no 'config'; the file is incomplete")
        payload = {**payload, "format": MODEL_FILE_FORMAT, "version": MODEL_FILE_VERSION, "model": zoo_name(config)}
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


def build_from_config(config: Mapping[str, Mapping[str, Any]]) -> EvidentialFusion:
    """ELFNet with the branch configuration ``config`` (random weights)."""
    unknown = set(config) - {"pcwnet", "sttr"}
    if unknown:
        raise CheckpointError(f"model configuration names unknown branches {sorted(unknown)}")
    from .lite import LITE_CONFIG

    recipe = "elfnet_lite" if _json_safe(dict(config)) == _json_safe(LITE_CONFIG) else "elfnet"
    return build_elfnet(pcwnet=dict(config.get("pcwnet", {})), sttr=dict(config.get("sttr", {})), recipe=recipe)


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


def load_any(path: str | os.PathLike, into: EvidentialFusion | None = None) -> EvidentialFusion:
    """ELFNet from any file the commands accept, read once: a model file of this project, an ``elfnet
    train`` checkpoint, or an official ELFNet ``.tar``/``.pth`` or plain ``{"state_dict": ...}`` (eval
    mode). ``into``: the model a plain state dict is loaded into (the configuration the user named;
    default: the official one); model files and training checkpoints carry their own configuration."""
    from evidential_fusion.engine.state import STATE_FORMAT, check_training_state

    payload = load_safely(path)
    if isinstance(payload, dict) and payload.get("format") in (LEGACY_FORMAT, MODEL_FILE_FORMAT):
        return _model_from_payload(_checked_model_payload(payload, path), path)[0]
    if isinstance(payload, dict) and payload.get("format") == STATE_FORMAT:
        return model_of_training_state(check_training_state(payload, path)["model"], path)
    model = build_elfnet() if into is None else into
    _load_plain_state(model, payload, path)
    return model.eval()


def _load_plain_state(model: EvidentialFusion, payload: Any, path: str | os.PathLike) -> None:
    """An official-layout or plain state dict into ``model``; when it does not fit but fits the other
    known configuration, the one line says which ``--model`` loads it."""
    from evidential_fusion.checkpoint import extract_state_dict

    from .checkpoint import load_official_checkpoint, official_state_to_model

    try:
        load_official_checkpoint(model, payload, name=path)
    except CheckpointError as err:
        fitting = _configuration_fitting(official_state_to_model(extract_state_dict(payload), model))
        if fitting is None:
            raise
        raise CheckpointError(f"checkpoint {str(path)!r} holds the weights of {fitting}, not of the configuration "
                              f"named: load it with --model {fitting} --checkpoint {path} (create_model({fitting!r}, "
                              f"checkpoint_path=...)); {err}") from None


def _configuration_fitting(state: Mapping[str, Tensor]) -> str | None:
    """The zoo name (``elfnet`` or ``elfnet_lite``) whose configuration ``state``'s keys and shapes fit."""
    from .lite import LITE_CONFIG

    for name, config in (("elfnet", {"pcwnet": {}, "sttr": {}}), ("elfnet_lite", LITE_CONFIG)):
        report = compare_keys(state, build_from_config(config).state_dict())
        if report.ok:
            return name
    return None
