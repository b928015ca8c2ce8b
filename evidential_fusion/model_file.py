"""One saved-model format for any model of the zoo: its name, configuration and weights in one file.

A model file is a ``torch.save`` of plain data, read back with ``weights_only=True``::

    {"format": "evidential_fusion.model", "version": 1,
     "model": name in the zoo or "package.module:function", "config": its keyword configuration,
     "as_branch": None, or the branch name when the weights are those of the model's one-branch fusion,
     "contract": its input contract as JSON data (optional: older files have none),
     "state_dict": {key: tensor}, "metadata": {...}}

A training checkpoint of :mod:`evidential_fusion.engine` records the same ``model``, ``config``,
``as_branch`` and ``contract`` (its ``model_spec`` entry), so :func:`load_model_file` and
:func:`resolve_model` rebuild the model it trained from it too, with the same trust rule and the same
input contract (:attr:`model.model_contract <evidential_fusion.contract.ModelDeclarations.model_contract>`).

:func:`save_model` writes one atomically (floating tensors in ``dtype``, float16 by default: half the
size, and the rounding is the file's, the same for everyone who loads it); :func:`load_model_file`
rebuilds the model with :func:`~evidential_fusion.zoo.create_model` and loads the weights in float32.

Like ``weights_only`` for the tensors, a file runs only code the user already trusts: its ``model`` is
a name of the zoo or the ``module:function`` of an installed entry point. A file naming any other
import path is refused before anything is imported (:func:`check_builder_trusted`), unless the caller
names that builder: ``load_model_file(path, trust_builder="my_pkg:build")``, or ``--trust-builder
my_pkg:build`` on the command line. The ``config`` must fit the builder's signature before it runs.

Example:
    >>> import tempfile, torch
    >>> from evidential_fusion.zoo import register_model, unregister_model
    >>> _ = register_model("doc_conv", lambda channels=3: torch.nn.Conv2d(channels, 2, 1))
    >>> from evidential_fusion.zoo import create_model
    >>> model = create_model("doc_conv", channels=4)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = save_model(model, f"{folder}/conv.pt", metadata={"note": "example"}, dtype=torch.float32)
    ...     again, metadata = load_model_file(path)
    >>> again.in_channels, metadata["note"], torch.equal(again.weight, model.weight)
    (4, 'example', True)
    >>> unregister_model("doc_conv")
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .checkpoint import (
    CheckpointError,
    load_safely,
    save_atomic,
)
from .compose import as_composition
from .contract import contract_of, model_branch, model_config, model_name
from .weights_file import (  # noqa: F401  (public names re-exported)
    MODEL_FILE_FORMAT,
    MODEL_FILE_VERSION,
    check_model_file_payload,
    check_model_spec,
    float_state,
    is_castable_weight,
    is_model_file_payload,
    is_training_state_payload,
    load_state_into,
    load_weights_file,
    model_spec_of,
    stored_contract,
)
from .zoo import ModelZooError, build_from_config, build_from_spec, is_callable_spec, is_trusted_spec

#: The name ending of a model file (what the tool writes and the shipped files have).
MODEL_FILE_SUFFIX = ".pt"


def _json_safe(value: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as err:
        raise ValueError(f"the {what} of a model file must be JSON data (numbers, strings, lists, dicts): "
                         f"{err}") from err


def save_model(model: nn.Module, path: str | os.PathLike, *, name: str | None = None,
               config: Mapping[str, Any] | None = None, metadata: Mapping[str, Any] | None = None,
               dtype: torch.dtype = torch.float16) -> Path:
    """Write ``model`` as a model file. ``name``/``config`` default to what
    :func:`~evidential_fusion.zoo.create_model` recorded on the model (``model_name``, ``model_config``);
    its resolved input contract is recorded too (:func:`~evidential_fusion.contract.contract_of`)."""
    name = name or model_name(model)
    if name is None:
        raise ValueError("save_model needs the zoo name of the model: build it with create_model or pass name=")
    config = model_config(model) if config is None else dict(config)
    return write_model_file(path, name, config, model.state_dict(), metadata, dtype,
                            as_branch=model_branch(model), contract=contract_of(model).to_json())


def write_model_file(path: str | os.PathLike, name: str, config: Mapping[str, Any], state: Mapping[str, Tensor],
                     metadata: Mapping[str, Any] | None = None, dtype: torch.dtype = torch.float16, *,
                     as_branch: str | None = None, contract: Mapping[str, Any] | None = None) -> Path:
    """Write a model file from its parts (atomically): the zoo ``name`` (or ``package.module:function``)
    and keyword ``config`` that rebuild the model, its ``state`` dict (floating weights in ``dtype``) and
    JSON ``metadata``; ``as_branch``: ``state`` is that of the model's one-branch fusion, the model
    being the branch of that name; ``contract``: its input contract as JSON data
    (:meth:`~evidential_fusion.contract.InputContract.to_json`; None: none recorded, the zoo's card
    applies on loading). An existing file at ``path`` is replaced only when it is a model file.

    Raises:
        CheckpointError: ``path`` is a folder, or a file that is not a model file (nothing written).
    """
    problem = _replacement_problem(Path(path))
    if problem is not None:
        raise CheckpointError(problem)
    stored = {key: value.detach().to("cpu", dtype) if is_castable_weight(key, value) else value.detach().cpu()
              for key, value in state.items()}
    payload = {"format": MODEL_FILE_FORMAT, "version": MODEL_FILE_VERSION, "model": name,
               "config": _json_safe(dict(config), "configuration"), "state_dict": stored,
               "metadata": _json_safe(dict(metadata or {}), "metadata")}
    if as_branch is not None:
        payload["as_branch"] = as_branch
    if contract is not None:
        payload["contract"] = _json_safe(stored_contract(contract, "the contract given").to_json(), "contract")
    return save_atomic(payload, path)


def model_file_destination_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` may not receive a model file, in one line, or ``None`` when it may: its name must
    end in :data:`MODEL_FILE_SUFFIX`, and a file already there is replaced only when it is a model
    file itself (read with ``weights_only=True``), so an image, a checkpoint or notes are never lost.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     fresh = model_file_destination_problem(f"{folder}/model.pt")
        ...     _ = Path(folder, "left.pt").write_bytes(b"not a model file")
        ...     taken = model_file_destination_problem(f"{folder}/left.pt")
        >>> fresh is None, "is not a model file" in taken, model_file_destination_problem("left.png")[:39]
        (True, True, "cannot write a model file to 'left.png'")
    """
    path = Path(path)
    if path.suffix != MODEL_FILE_SUFFIX:
        return f"cannot write a model file to {str(path)!r}: a model file's name ends in {MODEL_FILE_SUFFIX}; " \
               f"choose a name like {path.stem or 'model'}{MODEL_FILE_SUFFIX}"
    return _replacement_problem(path)


def _replacement_problem(path: Path) -> str | None:
    """Why the file at ``path`` may not be replaced by a model file (a folder, or an existing file
    that is not a model file), or ``None``."""
    where = f"cannot write a model file to {str(path)!r}"
    if path.is_dir():
        return f"{where}: a folder of that name exists; choose another name"
    if not path.exists():
        return None
    try:
        payload = load_safely(path)
    except CheckpointError:
        payload = None
    if not is_model_file_payload(payload):
        return f"{where}: that file exists and is not a model file, so it is not replaced; choose another name " \
               "or move the file"
    return None


class UntrustedBuilderError(CheckpointError):
    """A model file names an import path the user has not trusted; nothing of it was imported."""


def check_builder_trusted(spec: str, path: str | os.PathLike, trust_builder: str | None = None, *,
                          what: str = "model file") -> None:
    """Refuse, before anything is imported, a model file whose ``model`` entry is an import path other
    than an installed entry point, unless ``trust_builder`` is that same ``package.module:function``
    (the user naming the code to run, as ``weights_only`` refuses code in the tensors). ``what``: the
    kind of file, in the message (a model file, a training checkpoint).

    Raises:
        UntrustedBuilderError: one line saying how to load the file deliberately.
        ValueError: ``trust_builder`` is not of the form ``package.module:function``.

    Example:
        >>> check_builder_trusted("mynet", "mynet.pt")  # a name of the zoo: trusted (the zoo checks it)
        >>> check_builder_trusted("my_pkg:build", "mine.pt", trust_builder="my_pkg:build")
        >>> check_builder_trusted("subprocess:run", "evil.pt")
        Traceback (most recent call last):
        ...
        evidential_fusion.model_file.UntrustedBuilderError: model file 'evil.pt' names the builder 'subprocess:run', ...
    """
    if trust_builder is not None and not is_callable_spec(trust_builder):
        raise ValueError(f"trust_builder must be package.module:function, got {trust_builder!r}")
    if is_trusted_spec(spec) or spec == trust_builder:
        return
    where = f"{what} {str(path)!r} names the builder {spec!r}"
    if trust_builder is not None:
        raise UntrustedBuilderError(f"{where}, not the trusted {trust_builder!r}; nothing was imported. Trust the "
                                    f"builder this file names (--trust-builder {spec}) only if you know that code")
    raise UntrustedBuilderError(
        f"{where}, an import path that is neither a model of the zoo nor an installed entry point, so nothing was "
        f"imported; if you trust that code, load the file deliberately: --trust-builder {spec} on the command line, "
        f"or load_model_file(path, trust_builder={spec!r})")


def load_model_file(path: str | os.PathLike, payload: Any = None, *,
                    trust_builder: str | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model a model file, or a training checkpoint of the engine, describes (eval mode,
    float32). Returns (model, metadata); a training checkpoint's metadata is its step and epoch.

    ``payload``: the file's content when the caller has read it already (files are read once).
    ``trust_builder``: the ``package.module:function`` the file names, when that is not a zoo name or
    an installed entry point: the caller's statement that this code may run (see
    :func:`check_builder_trusted`). The file's configuration must fit the builder's signature."""
    payload = load_safely(path) if payload is None else payload
    if is_training_state_payload(payload):
        return _model_from_training_state(payload, path, trust_builder)
    payload = check_model_file_payload(payload, path)
    return model_from_payload(payload, path, trust_builder), dict(payload.get("metadata", {}))


def model_from_payload(payload: Mapping[str, Any], path: str | os.PathLike,
                       trust_builder: str | None = None) -> nn.Module:
    """The model of a checked model-file payload (see :func:`check_model_file_payload`), eval mode:
    its builder checked as trusted before any import, its configuration against the builder's
    signature before the builder runs."""
    spec = {"model": payload["model"], "config": payload["config"], "as_branch": payload.get("as_branch"),
            "contract": stored_contract(payload.get("contract"), f"model file {str(path)!r}")}
    return _rebuilt(spec, payload["state_dict"], path, "model file", trust_builder)


def _rebuilt(spec: Mapping[str, Any], state: Mapping[str, Tensor], path: str | os.PathLike, what: str,
             trust_builder: str | None) -> nn.Module:
    """The model ``spec`` (see :func:`~evidential_fusion.weights_file.model_spec_of`) records, built
    once its builder is trusted, wrapped as its one-branch fusion when ``as_branch`` says so, with
    ``state`` loaded strictly (eval mode) and the input contract the file recorded (an
    :class:`~evidential_fusion.contract.InputContract`, or None: the zoo's and the module's) attached."""
    check_builder_trusted(spec["model"], path, trust_builder, what=what)
    try:
        model = build_from_config(spec["model"], spec["config"])
    except ModelZooError as err:
        raise CheckpointError(f"{what} {str(path)!r}: {err}") from None
    if spec.get("contract") is not None:
        model.model_contract = spec["contract"]
    if spec.get("as_branch") is not None:
        model = as_composition(model, spec["as_branch"])
    load_state_into(model, state, f"{what} {path}")
    return model.eval()


def _model_from_training_state(payload: Any, path: str | os.PathLike,
                               trust_builder: str | None) -> tuple[nn.Module, dict[str, Any]]:
    """The model a training checkpoint trained, rebuilt from its ``model_spec`` with its weights."""
    from .engine.state import check_training_state

    payload = check_training_state(payload, path)
    spec = payload.get("model_spec")
    if spec is None:
        raise CheckpointError(f"training checkpoint {str(path)!r} records no model to rebuild (the model it trained "
                              "had no zoo name or builder); give the model as well: --model NAME --checkpoint "
                              f"{path}")
    spec = check_model_spec(spec, f"training checkpoint {str(path)!r}")
    model = _rebuilt(spec, payload["model"], path, "training checkpoint", trust_builder)
    progress = payload["progress"]
    return model, {"training_step": progress["step"], "training_epoch": progress["epoch"]}


def resolve_model(spec: str, *, trust_builder: str | None = None, **config: Any) -> nn.Module:
    """The model a command-line ``--model`` names: ``NAME`` or ``NAME.TAG`` of the zoo (a tag loads
    its weights), a model file (this module's format) or a training checkpoint of ``train`` (the model
    it records, with the trained weights), or ``package.module:function`` (typed by the user, so
    trusted). A file naming any other import path than an installed entry point loads only when
    ``trust_builder`` names that same builder.

    Raises:
        ModelZooError: an unknown name or tag, a file that is not a model file, an import that fails.
        CheckpointError: a model file that cannot be read, names an untrusted builder or does not fit.
    """
    if Path(spec).is_file():
        payload = load_safely(spec)
        if not (is_model_file_payload(payload) or is_training_state_payload(payload)):
            raise ModelZooError(f"{spec} is not a model file or training checkpoint of evidential-fusion; pass "
                                "--model NAME and the file as --checkpoint (a model's own checkpoint formats), or "
                                "save one with save_model")
        return load_model_file(spec, payload, trust_builder=trust_builder)[0]
    return build_from_spec(spec, **config)
