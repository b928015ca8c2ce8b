"""Weights into a built model: a model file's (its format check), a plain state dict's, a training
checkpoint's. The layer below both the zoo (``create_model(..., checkpoint_path=...)``) and
:mod:`evidential_fusion.model_file` (which builds the model a file names, through the zoo): it builds
nothing itself.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from typing import Any

from torch import Tensor, nn

from .calibration import CALIBRATION_PREFIX, calibration_from_state_dict
from .checkpoint import CheckpointError, check_state_dict, extract_state_dict, load_matching_state_dict, load_safely
from .contract import InputContract, contract_of, model_branch, model_config, model_name

MODEL_FILE_FORMAT = "evidential_fusion.model"
MODEL_FILE_VERSION = 1
#: The format of a training checkpoint (:mod:`evidential_fusion.engine.state` writes and checks them).
TRAINING_STATE_FORMAT = "evidential_fusion.training_state"


def is_model_file_payload(payload: Any) -> bool:
    """Whether a loaded payload is a model file of this format (any version)."""
    return isinstance(payload, Mapping) and _equals(payload.get("format"), MODEL_FILE_FORMAT)


def is_training_state_payload(payload: Any) -> bool:
    """Whether a loaded payload is a training checkpoint of the engine (any version).

    Example:
        >>> is_training_state_payload({"format": TRAINING_STATE_FORMAT}), is_training_state_payload({"w": 0})
        (True, False)
    """
    return isinstance(payload, Mapping) and _equals(payload.get("format"), TRAINING_STATE_FORMAT)


def _equals(value: Any, expected: str | int) -> bool:
    """``value == expected`` for a value of the same type only (a tensor or list read from a corrupt
    file compares as not equal instead of raising)."""
    return type(value) is type(expected) and value == expected


def check_model_file_payload(payload: Any, path: str | os.PathLike) -> dict[str, Any]:
    """The payload, checked (format, version, entries), or :class:`CheckpointError` naming the problem."""
    if not is_model_file_payload(payload):
        raise CheckpointError(f"{str(path)!r} is not a model file ({MODEL_FILE_FORMAT})")
    if not _equals(payload.get("version"), MODEL_FILE_VERSION):
        raise CheckpointError(f"{str(path)!r} is model-file version {_shown(payload.get('version'))}; this version "
                              f"of evidential-fusion reads version {MODEL_FILE_VERSION}")
    for key, kind in (("model", str), ("config", dict), ("state_dict", dict)):
        if not isinstance(payload.get(key), kind):
            raise CheckpointError(f"model file {str(path)!r} has no valid {key!r} entry; the file is incomplete "
                                  "or not of this format")
    if not all(isinstance(key, str) for key in payload["config"]):
        raise CheckpointError(f"model file {str(path)!r} has a 'config' whose keys are not all names; the file is "
                              "corrupt or not of this format")
    check_model_spec({"model": payload["model"], "config": payload["config"], "as_branch": payload.get("as_branch"),
                      "contract": payload.get("contract")}, f"model file {str(path)!r}")
    if not isinstance(payload.get("metadata", {}), Mapping):
        raise CheckpointError(f"model file {str(path)!r} has a 'metadata' entry that is not a dict; the file is "
                              "corrupt or not of this format")
    check_state_dict(payload["state_dict"], f"model file {str(path)!r}")
    return dict(payload)


def model_spec_of(model: nn.Module) -> dict[str, Any] | None:
    """What rebuilds ``model``, as the model file and the training checkpoint record it:
    ``{"model": zoo name or "package.module:function", "config": keyword configuration,
    "as_branch": the branch name when the weights are those of its one-branch fusion, else None,
    "contract": its resolved input contract as JSON data}``, from the attributes
    :func:`~evidential_fusion.zoo.create_model` and :func:`~evidential_fusion.compose.as_composition`
    set. ``None`` for a model without a name, or whose configuration is not JSON data (numbers,
    strings, lists, dicts): nothing could rebuild it.

    Example:
        >>> from torch import nn
        >>> model = nn.Linear(2, 1)
        >>> model.model_name, model.model_config = "torch.nn:Linear", {"in_features": 2, "out_features": 1}
        >>> spec = model_spec_of(model)
        >>> spec["model"], spec["config"], spec["as_branch"], spec["contract"]["ground_truth_inputs"]
        ('torch.nn:Linear', {'in_features': 2, 'out_features': 1}, None, {})
        >>> model_spec_of(nn.Linear(2, 1)) is None
        True
    """
    name = model_name(model)
    if not isinstance(name, str):
        return None
    try:
        config = json.loads(json.dumps(model_config(model)))
    except (TypeError, ValueError):
        return None
    return {"model": name, "config": config, "as_branch": model_branch(model),
            "contract": contract_of(model).to_json()}


def check_model_spec(spec: Any, what: str) -> dict[str, Any]:
    """``spec`` (a file's record of :func:`model_spec_of`) if it has that form, else one
    :class:`CheckpointError` saying that ``what`` (the file, in words) is corrupt. Its ``contract``
    (optional: files written before contracts have none) comes back as an
    :class:`~evidential_fusion.contract.InputContract` or None.

    Example:
        >>> check_model_spec({"model": "mynet", "config": {}, "as_branch": "mynet"}, "f.pt")["as_branch"]
        'mynet'
        >>> check_model_spec({"model": "mynet", "config": [], "as_branch": None}, "f.pt")
        Traceback (most recent call last):
        ...
        evidential_fusion.checkpoint.CheckpointError: f.pt has a model record ... not of this format
    """
    if not (isinstance(spec, Mapping) and isinstance(spec.get("model"), str) and isinstance(spec.get("config"), dict)
            and all(isinstance(key, str) for key in spec["config"])
            and (spec.get("as_branch") is None or (isinstance(spec["as_branch"], str)
                                                   and spec["as_branch"].isidentifier()))):
        raise CheckpointError(f"{what} has a model record that is not a name, a configuration of names and an "
                              "optional branch name; the file is corrupt or not of this format")
    return {"model": spec["model"], "config": dict(spec["config"]), "as_branch": spec.get("as_branch"),
            "contract": stored_contract(spec.get("contract"), what)}


def stored_contract(data: Any, what: str) -> InputContract | None:
    """The input contract a file recorded (JSON data), None where it recorded none, or one
    :class:`CheckpointError` saying that ``what`` holds a corrupt one.

    Example:
        >>> stored_contract({"max_disparity": 64.0}, "f.pt").max_disparity, stored_contract(None, "f.pt")
        (64.0, None)
        >>> stored_contract({"max_disparity": "far"}, "f.pt")
        Traceback (most recent call last):
        ...
        evidential_fusion.checkpoint.CheckpointError: f.pt has an input contract that is corrupt ... format ...
    """
    if data is None:
        return None
    try:
        return InputContract.from_json(data)
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"{what} has an input contract that is corrupt or not of this format "
                              f"({' '.join(str(err).split())[:160]})") from None


def _shown(value: Any) -> str:
    """A value read from a file, shortened for a one-line message."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 40 else text[:39] + "…"


def is_castable_weight(key: str, value: Tensor) -> bool:
    """Floating weights change precision in a file; a post-hoc calibration's maps keep theirs (float64:
    their tail knots would merge in lower precision)."""
    return value.is_floating_point() and not key.startswith(CALIBRATION_PREFIX)


def float_state(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The state dict with its floating weights in float32 (calibration maps as stored)."""
    return {key: value.float() if is_castable_weight(key, value) else value for key, value in state.items()}


def load_state_into(model: nn.Module, state: Mapping[str, Tensor], what: str) -> None:
    """Strict load, with the post-hoc calibration the state carries attached to the model first."""
    state = check_state_dict(state, what)
    try:
        calibration = calibration_from_state_dict(state)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError, AttributeError) as err:
        raise CheckpointError(f"{what}: its calibration tensors are corrupt or not of this format "
                              f"({' '.join(str(err).split())[:160]})") from None
    if calibration is not None:
        model.calibration = calibration
    load_matching_state_dict(model, float_state(state), what=what)


def load_weights_file(model: nn.Module, path: str | os.PathLike, *, branch: str | None = None,
                      checkpoint_filter: Callable[[dict[str, Tensor], nn.Module], dict[str, Tensor]] | None = None
                      ) -> nn.Module:
    """Load a model file's weights, or a plain state dict (``{"state_dict": ...}``, a training
    checkpoint's ``"model"`` or the tensors themselves, ``module.`` prefixes removed), into ``model``
    strictly. ``branch``: ``model`` is that branch of a one-branch composition too, so a state whose
    every key starts with ``branch.`` (what training it as such writes) loads with that prefix removed.
    ``checkpoint_filter(state, model) -> state``: maps a plain state dict of a foreign layout (an
    official release's) onto ``model``'s keys first; it may raise :class:`CheckpointError` saying why
    the state is not of this model, which is reported with the file's name."""
    payload = load_safely(path)
    if is_model_file_payload(payload):
        state = check_model_file_payload(payload, path)["state_dict"]
    elif is_training_state_payload(payload):
        state = check_state_dict(payload.get("model"), f"training checkpoint {str(path)!r}")
    else:
        state = extract_state_dict(payload)
        if checkpoint_filter is not None:
            try:
                state = checkpoint_filter(dict(state), model)
            except CheckpointError as err:
                raise CheckpointError(f"checkpoint {str(path)!r}: {err}") from None
        state = {key.removeprefix("module."): value for key, value in state.items()}
    if branch is not None:
        state = _without_branch_prefix(state, model, f"{branch}.")
    load_state_into(model, state, f"checkpoint {path}")
    return model


def _without_branch_prefix(state: Mapping[str, Tensor], model: nn.Module, prefix: str) -> Mapping[str, Tensor]:
    """``state`` with ``prefix`` removed when every key has it and none of the model's does."""
    own = model.state_dict()
    if state and all(key.startswith(prefix) for key in state) and not any(key.startswith(prefix) for key in own):
        return {key.removeprefix(prefix): value for key, value in state.items()}
    return state
