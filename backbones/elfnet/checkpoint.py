"""Official ELFNet checkpoints: load them into our composition and write ours in their layout.

The official ``main.py`` saves ``{"state_dict": DataParallel(model).state_dict(), ...}`` in a ``.tar``/
``.pth`` file: every key starts with ``module.``, and weight-normed convolutions (the old
``torch.nn.utils.weight_norm`` API) store ``weight_g``/``weight_v``. Our modules use the same names
(``pcwnet.*``, ``sttr.*``), so loading strips the prefix and, if a model uses the newer parametrised
weight norm, renames ``weight_g/weight_v`` ↔ ``parametrizations.weight.original0/1``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from torch import Tensor, nn

from evidential_fusion.checkpoint import (
    CheckpointError,
    KeyReport,
    compare_keys,
    extract_state_dict,
    load_matching_state_dict,
    load_safely,
    save_atomic,
    strip_prefix,
)

_OLD_WEIGHT_NORM = ("weight_g", "weight_v")
_NEW_WEIGHT_NORM = ("parametrizations.weight.original0", "parametrizations.weight.original1")
_MIN_SHARED_FRACTION = 0.5


def _rename_weight_norm(state: Mapping[str, Tensor], expected: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Rename weight-norm keys of either API to the one ``expected`` uses."""
    renamed: dict[str, Tensor] = {}
    for key, value in state.items():
        target = key
        if key not in expected:
            for old, new in zip(_OLD_WEIGHT_NORM, _NEW_WEIGHT_NORM):
                if key.endswith(old) and key.removesuffix(old) + new in expected:
                    target = key.removesuffix(old) + new
                elif key.endswith(new) and key.removesuffix(new) + old in expected:
                    target = key.removesuffix(new) + old
        renamed[target] = value
    return renamed


def official_state_to_model(state: Mapping[str, Tensor], model: nn.Module) -> dict[str, Tensor]:
    """Map an official(-layout) state dict onto ``model``'s key names (no loading)."""
    return _rename_weight_norm(strip_prefix(state, "module."), model.state_dict())


def checkpoint_filter_fn(state: Mapping[str, Tensor], model: nn.Module) -> dict[str, Tensor]:
    """An official ELFNet state dict mapped onto ``model``'s keys (``module.`` prefixes removed, weight-norm
    keys of either API renamed): the filter ``create_model("elfnet", checkpoint_path=...)`` applies to
    an official ``.tar``/``.pth`` (registered with the zoo's ``elfnet``), like timm's ``checkpoint_filter_fn``.

    Raises:
        CheckpointError: it shares fewer than half of ``model``'s keys, so it is no ELFNet checkpoint.

    Example:
        >>> import torch
        >>> model = torch.nn.Sequential(torch.nn.Linear(2, 1))
        >>> sorted(checkpoint_filter_fn({"module.0.weight": torch.ones(1, 2), "module.0.bias": torch.ones(1)}, model))
        ['0.bias', '0.weight']
    """
    return _official_state(state, model, "it")


def _official_state(state: Mapping[str, Tensor], model: nn.Module, what: str) -> dict[str, Tensor]:
    """:func:`checkpoint_filter_fn` with ``what`` (the file, in words) in its error."""
    mapped = official_state_to_model(state, model)
    expected = model.state_dict()
    report = compare_keys(mapped, expected)
    if report.matched < _MIN_SHARED_FRACTION * len(expected):
        sample = ", ".join(list(mapped)[:4])
        raise CheckpointError(
            f"{what} is not a checkpoint of this model ({type(model).__name__}): only {report.matched} of "
            f"{len(expected)} keys match (its keys look like: {sample}). Check that it is an ELFNet "
            "checkpoint for this configuration"
        )
    return mapped


def load_official_checkpoint(
    model: nn.Module, source: str | os.PathLike | Mapping[str, Tensor], name: str | os.PathLike | None = None
) -> KeyReport:
    """Load an official ELFNet checkpoint (path or already-loaded dict) into ``model``.

    ``name``: the file an already-loaded dict came from, for the error messages.

    Raises :class:`CheckpointError` with every missing, unexpected and mis-shaped key in one message,
    and a plain "not an ELFNet checkpoint" when it shares few keys with the model.
    """
    if isinstance(source, str | os.PathLike):
        name = source
    what = f"checkpoint {str(name)!r}" if name is not None else "state dict"
    payload = load_safely(source) if isinstance(source, str | os.PathLike) else source
    return load_matching_state_dict(model, _official_state(extract_state_dict(payload), model, what), what)


def official_state_dict(model: nn.Module, weight_norm: str = "old") -> dict[str, Tensor]:
    """``model``'s state dict in the official layout: ``module.`` prefixes, ``weight_g``/``weight_v``."""
    state = model.state_dict()
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        if weight_norm == "old":
            for old, new in zip(_OLD_WEIGHT_NORM, _NEW_WEIGHT_NORM):
                if key.endswith(new):
                    key = key.removesuffix(new) + old
        out[f"module.{key}"] = value.detach().clone()
    return out


def save_official_checkpoint(model: nn.Module, path: str | os.PathLike, **extra: int | float | str) -> Path:
    """Write ``{"state_dict": official_state_dict(model), **extra}`` atomically (e.g. epoch=…)."""
    return save_atomic({"state_dict": official_state_dict(model), **extra}, path)
