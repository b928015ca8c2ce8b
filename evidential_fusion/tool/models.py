"""Which model a command runs: ``--model`` (a zoo name, a model file or ``package.module:function``),
``--checkpoint`` (weights for it), or the default model, always as an :class:`EvidentialFusion`.

A model file may name only a model of the zoo or an installed entry point; one that names another
``package.module:function`` loads only with ``--trust-builder`` naming it (:func:`trusting_builder`,
set by the tool for the command it runs).

A :class:`ToolProfile` is what a package that ships its own console script (an alias of this tool)
changes: the program name, the default model, short names for models, and how a ``--checkpoint``
given without ``--model`` is read.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Callable, Iterator, Mapping
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from ..calibration import set_calibration_enabled
from ..checkpoint import load_safely
from ..compose import EvidentialFusion, as_composition
from ..contract import branch_names, partial_fusions
from ..contract import output_labels as declared_output_labels
from ..engine.predict import Log
from ..model_file import is_model_file_payload, is_training_state_payload, load_model_file, resolve_model
from ..zoo import (
    ModelZooError,
    WeightsNotAvailableError,
    create_model,
    default_model,
    is_callable_spec,
    split_name,
    weight_set,
)
from .arguments import UsageError

#: ``add(subparsers)`` and ``run(args) -> exit status`` of a command a profile adds or replaces.
Command = tuple[Callable[[Any], None], Callable[[argparse.Namespace], int]]


@dataclass(frozen=True)
class ToolProfile:
    """What distinguishes one console script of the tool from another.

    Attributes:
        prog: program name, used in help and in every error line.
        description: one sentence for ``--help``.
        default_model: ``--model`` when none is given (``None``: the zoo's :func:`default_model`).
        train_model: ``train``'s default ``--model`` (``None``: ``train`` needs one).
        model_aliases: short names accepted by ``--model`` (e.g. ``{"lite": "mynet_lite.trunk"}``).
        load_checkpoint: reads a ``--checkpoint`` given without ``--model`` that is not a model file or
            training checkpoint (those record their model), e.g. an official release's file; ``None``:
            only model files and training checkpoints are accepted alone.
        commands: commands added, or replacing the tool's own, by name.
        examples: the examples of ``--help`` (``None``: the tool's, with ``prog``).
    """

    prog: str = "evidential-fusion"
    description: str = "Stereo matching with evidential uncertainty, for any model of the zoo."
    default_model: str | None = None
    train_model: str | None = None
    model_aliases: Mapping[str, str] = field(default_factory=dict)
    load_checkpoint: Callable[[str], nn.Module] | None = None
    commands: Mapping[str, Command] = field(default_factory=dict)
    examples: str | None = None

    def model_spec(self, spec: str | None) -> str:
        """``--model`` with the aliases resolved and the default filled in."""
        if spec is None:
            try:
                return self.default_model or default_model()
            except ModelZooError as err:
                raise UsageError(str(err)) from None
        return self.model_aliases.get(spec, spec)


#: The ``--trust-builder`` of the command being run (see :func:`trusting_builder`).
_TRUSTED_BUILDER: ContextVar[str | None] = ContextVar("trusted_builder", default=None)


@contextlib.contextmanager
def trusting_builder(spec: str | None) -> Iterator[None]:
    """Within the block, :func:`load_model` lets a model file built by ``spec`` (``package.module:function``,
    the user's ``--trust-builder``) load; ``None`` trusts nothing beyond the zoo and the entry points."""
    token = _TRUSTED_BUILDER.set(spec)
    try:
        yield
    finally:
        _TRUSTED_BUILDER.reset(token)


def load_model(profile: ToolProfile, spec: str | None, checkpoint: str | None, *, raw_uncertainty: bool = False,
               log: Log | None = print, trust_builder: str | None = None) -> EvidentialFusion:
    """The model a command runs (eval mode), its calibration off for ``raw_uncertainty``; logs one line
    saying which model and weights, and how long loading took. ``trust_builder``: the builder a model
    file may name beyond the zoo (default: the command's ``--trust-builder``, :func:`trusting_builder`)."""
    started = time.perf_counter()
    trust = trust_builder or _TRUSTED_BUILDER.get()
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise UsageError(f"checkpoint file not found: {checkpoint}")
    try:
        if spec is None and checkpoint is not None:
            model, note = _checkpoint_alone(profile, checkpoint, trust), f"weights: {checkpoint}"
        else:
            spec = profile.model_spec(spec)
            model, note = _model_from_spec(spec, checkpoint, trust), describe_model(spec, checkpoint)
    except (ModelZooError, WeightsNotAvailableError) as err:
        raise UsageError(str(err)) from None
    model = as_composition(model).eval()
    if log is not None:
        log(f"{note} (model ready in {time.perf_counter() - started:.1f} s)")
    if raw_uncertainty and set_calibration_enabled(model, False) and log is not None:
        log("calibration: off (--raw-uncertainty), the raw predictive intervals are reported")
    return model


def describe_model(spec: str, checkpoint: str | None) -> str:
    """One line: the model and where its weights come from (a weight set's record, or the file)."""
    if checkpoint is not None:
        return f"model: {spec}, weights: {checkpoint}"
    if Path(spec).is_file() or is_callable_spec(spec):
        return f"model: {spec}"
    base, tag = split_name(spec)
    if tag is None:
        return f"model: {base}, freshly initialised (no weights loaded; give NAME.TAG or --checkpoint for trained ones)"
    weights = weight_set(spec)
    return f"model: {spec}; weights: {weights.source}; trained on {weights.trained_on}"


def _checkpoint_alone(profile: ToolProfile, checkpoint: str, trust: str | None) -> nn.Module:
    """``--checkpoint FILE`` without ``--model``: a model file or training checkpoint rebuilds the model
    it records; any other file only through the profile's ``load_checkpoint``."""
    payload = load_safely(checkpoint)
    if is_model_file_payload(payload) or is_training_state_payload(payload):
        return load_model_file(checkpoint, payload, trust_builder=trust)[0]
    if profile.load_checkpoint is not None:
        return profile.load_checkpoint(checkpoint)
    raise UsageError(f"{checkpoint} is not a model file or training checkpoint; give --model NAME as well, the "
                     "model whose weights it holds")


def _model_from_spec(spec: str, checkpoint: str | None, trust: str | None) -> nn.Module:
    """``--model SPEC [--checkpoint FILE]`` → the model."""
    if checkpoint is None:
        return resolve_model(spec, trust_builder=trust)
    if Path(spec).is_file():
        raise UsageError("a model file carries its weights; give it as --model alone, without --checkpoint")
    if is_callable_spec(spec):
        from ..weights_file import load_weights_file

        return load_weights_file(resolve_model(spec), checkpoint)
    return create_model(spec, checkpoint_path=checkpoint)  # a tag's configuration applies, its weights do not


def output_labels(model: nn.Module, **extra: str) -> dict[str, str]:
    """Display names of the model's outputs (what it declares in ``output_labels``, else the names),
    plus ``extra`` ones (e.g. a classical baseline scored beside it).

    Example:
        >>> from evidential_fusion import EvidentialFusion
        >>> model = EvidentialFusion({"a": nn.Identity()})
        >>> model.output_labels = {"a": "branch A"}
        >>> output_labels(model, sgbm="OpenCV SGBM")
        {'a': 'branch A', 'fused': 'fused', 'sgbm': 'OpenCV SGBM'}
    """
    declared = declared_output_labels(model)
    names = [*branch_names(model), "fused"]
    partial = {name: label for name, (_, label) in partial_fusions(model).items()}
    return {**{name: declared.get(name, name) for name in names}, **partial, **extra}
