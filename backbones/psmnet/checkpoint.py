"""Map PSMNet's public checkpoints onto :class:`~.network.PSMNet`.

The public files (e.g. ``pretrained_model_KITTI2015.tar``) hold ``{"state_dict": {...}}`` saved from
``nn.DataParallel``: every key starts with ``module.``, and, being older than PyTorch 0.4.1, they
carry no BatchNorm ``num_batches_tracked`` counters. Mapping = strip the prefix, add the missing
counters (zero; they only matter for ``momentum=None`` BatchNorm, which PSMNet does not use), then a
strict load that reports every missing, unexpected or mis-shaped key at once.

``official_keys.json`` lists the KITTI 2015 checkpoint's keys and shapes in file order, so the mapping is
tested without the 21 MB file (:func:`manifest_state_dict`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

import torch
from torch import Tensor

from evidential_fusion.calibration import OutputCalibration
from evidential_fusion.checkpoint import (
    CheckpointError,
    KeyReport,
    check_state_dict,
    extract_state_dict,
    load_matching_state_dict,
    load_safely,
    save_atomic,
    strip_prefix,
)

from .network import PSMNet

MANIFEST_PATH = Path(__file__).with_name("official_keys.json")
OFFICIAL_PREFIX = "module."
_BN_COUNTER = "num_batches_tracked"


@lru_cache(maxsize=1)
def load_key_manifest() -> tuple[tuple[str, tuple[int, ...]], ...]:
    """(key, shape) of every tensor of the public KITTI 2015 checkpoint, in file order (429 entries)."""
    document = json.loads(MANIFEST_PATH.read_text())
    return tuple((key, tuple(shape)) for key, shape in document["keys"])


def manifest_state_dict(seed: int = 0) -> dict[str, Tensor]:
    """A stand-in for the public checkpoint's state dict: its keys and shapes, seeded random values.

    Running variances are positive (|N(0, 1)| + 0.5) so the state is usable in eval mode.
    """
    generator = torch.Generator().manual_seed(seed)
    state: dict[str, Tensor] = {}
    for key, shape in load_key_manifest():
        value = torch.randn(shape, generator=generator)
        state[key] = value.abs() + 0.5 if key.endswith("running_var") else value
    return state


def official_to_psmnet(state: Mapping[str, Tensor], reference: Mapping[str, Tensor] | None = None) -> dict[str, Tensor]:
    """A public PSMNet state dict (``module.``-prefixed or not) → the key set of :class:`PSMNet`.

    ``reference`` (a model's ``state_dict()``) gives the BatchNorm counters to add; without it they are
    added as int64 zeros for every BatchNorm found by its ``running_mean``.
    """
    mapped = strip_prefix(state, OFFICIAL_PREFIX)
    if reference is not None:
        counters = {k: torch.zeros_like(v) for k, v in reference.items() if k.endswith(_BN_COUNTER)}
    else:
        counters = {
            k.removesuffix("running_mean") + _BN_COUNTER: torch.zeros((), dtype=torch.long)
            for k in mapped
            if k.endswith("running_mean")
        }
    for key, value in counters.items():
        mapped.setdefault(key, value)
    return mapped


def load_official_weights(model: PSMNet, source: str | os.PathLike | Mapping[str, Tensor]) -> KeyReport:
    """Load a public PSMNet checkpoint (a path or an already loaded dict) into ``model``, strictly.

    The file is read with ``weights_only=True`` onto the CPU and then copied onto the model's device.
    Raises :class:`~evidential_fusion.checkpoint.CheckpointError` listing every key problem.
    """
    if isinstance(source, Mapping):
        payload, what = source, "PSMNet state dict"
    else:
        payload, what = load_safely(source, map_location="cpu"), f"PSMNet checkpoint {str(source)!r}"
    try:
        state = extract_state_dict(payload)
    except CheckpointError as err:
        raise CheckpointError(f"{what}: {err}") from err
    return load_matching_state_dict(model, official_to_psmnet(state, model.state_dict()), what=what)


def psmnet_to_official(model: PSMNet) -> dict[str, Tensor]:
    """The inverse mapping: ``model``'s tensors under the public key names (prefix, no counters)."""
    return {OFFICIAL_PREFIX + k: v for k, v in model.state_dict().items() if not k.endswith(_BN_COUNTER)}


# ----------------------------------------------------------------------------- evidence head files
HEAD_FORMAT = "evidential_fusion.psmnet.evidence_head/1"
BUNDLED_HEAD_PATH = Path(__file__).with_name("evidence_head_kitti2015.pt")
PSMNET_OUTPUT = "psmnet"


def save_evidence_head(head: torch.nn.Module, path: str | os.PathLike, recipe: Mapping | None = None,
                       calibration: OutputCalibration | None = None, calibration_record: Mapping | None = None) -> Path:
    """Save only the evidence head's tensors (and a JSON-able ``recipe``) atomically to ``path``.

    ``calibration`` (optional): the post-hoc calibration of the one-branch composition
    ``EvidentialFusion({"psmnet": branch})`` with this head (outputs ``psmnet`` and ``fused``), kept
    as ``"calibration"`` (its float64 state dict) with ``"calibration_json"`` (``calibration_record``,
    how it was fitted); :func:`load_head_calibration` reads it back.
    """
    payload = {
        "format": HEAD_FORMAT,
        "state_dict": {k: v.detach().cpu().clone() for k, v in head.state_dict().items()},
        "recipe_json": json.dumps(dict(recipe or {}), sort_keys=True),
    }
    if calibration is not None:
        payload["calibration"] = {k: v.detach().cpu().clone() for k, v in calibration.state_dict().items()}
        payload["calibration_json"] = json.dumps(dict(calibration_record or {}), sort_keys=True)
    return save_atomic(payload, path)


def load_head_calibration(path: str | os.PathLike = BUNDLED_HEAD_PATH) -> tuple[OutputCalibration | None, dict]:
    """The calibration stored in an evidence-head file (None when it has none) and its record.

    It calibrates ``EvidentialFusion({"psmnet": branch})``; in a larger fusion keep only the branch's
    map: ``calibration.subset(["psmnet"])``.
    """
    payload = _head_payload(path)
    if "calibration" not in payload:
        return None, {}
    what = f"evidence head {str(path)!r}"
    state = check_state_dict(payload["calibration"], what)
    try:
        calibration = OutputCalibration.from_state_dict(state)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError, AttributeError) as err:
        raise CheckpointError(f"{what}: its calibration is corrupt or not of this format "
                              f"({' '.join(str(err).split())[:160]})") from None
    return calibration, _json_entry(payload, "calibration_json", what)


def load_evidence_head(head: torch.nn.Module, path: str | os.PathLike = BUNDLED_HEAD_PATH) -> dict:
    """Load a file written by :func:`save_evidence_head` into ``head`` (strictly); return its recipe."""
    payload = _head_payload(path)
    what = f"evidence head {str(path)!r}"
    load_matching_state_dict(head, payload.get("state_dict"), what=what)
    return _json_entry(payload, "recipe_json", what)


def _head_payload(path: str | os.PathLike) -> Mapping:
    """The loaded content of an evidence-head file, or :class:`CheckpointError` when it is not one."""
    payload = load_safely(path, map_location="cpu")
    if not isinstance(payload, Mapping) or not isinstance(payload.get("format"), str) \
            or payload["format"] != HEAD_FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a PSMNet evidence-head file (format {HEAD_FORMAT!r})")
    return payload


def _json_entry(payload: Mapping, key: str, what: str) -> dict:
    """The JSON object stored as text under ``key`` (``{}`` when absent), or one :class:`CheckpointError`."""
    text = payload.get(key, "{}")
    try:
        value = json.loads(text) if isinstance(text, str) else None
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise CheckpointError(f"{what}: its {key!r} entry is not a JSON object; the file is corrupt or not of "
                              "this format")
    return value
