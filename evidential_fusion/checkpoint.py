"""Safe checkpoint I/O: atomic writes, loads that never unpickle code, and key matching with one report.

Loading always uses ``torch.load(..., weights_only=True)`` (tensors, numbers, strings, containers);
a file that needs arbitrary Python objects is refused with an explanation.
"""

from __future__ import annotations

import os
import pickle
import re
import struct
import tempfile
import time
import warnings
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn


class CheckpointError(RuntimeError):
    """An unreadable, unsafe or mismatched checkpoint."""


#: torch's weights_only refusals of a pickle that names code: a global it does not allow, or one of a
#: module it blocks outright (``os``, ``subprocess``, ...; "... GLOBAL posix.system whose module posix is blocked").
_GLOBAL_NEEDED = re.compile(r"GLOBAL (\S+) (?:was not an allowed global|whose module \S+ is blocked)")
_ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*m")
#: What torch, zipfile and pickle raise on a corrupt, truncated or foreign file (measured by fuzzing:
#: legacy archives give struct.error, KeyError, AssertionError and TypeError, zip ones RuntimeError).
_CORRUPT_FILE_ERRORS = (RuntimeError, EOFError, OSError, zipfile.BadZipFile, struct.error, KeyError, ValueError,
                        TypeError, AttributeError, IndexError, OverflowError, AssertionError, NotImplementedError,
                        RecursionError)


#: The temporary files of an atomic write: ``.NAME.`` + tempfile's 8 random characters + ``.tmp``.
_TEMPORARY_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")
#: A temporary file untouched this long (seconds) is a killed write's, not a live writer's.
STALE_TEMPORARY_AGE_S = 600.0


def temporary_name_pattern() -> re.Pattern[str]:
    """The pattern of the hidden temporary files that atomic writes create beside their targets.

    Example:
        >>> bool(temporary_name_pattern().match(".step_00000004.pt.k3j_9x2a.tmp"))
        True
        >>> bool(temporary_name_pattern().match(".log.jsonl.tmp")), bool(temporary_name_pattern().match("a.tmp"))
        (False, False)
    """
    return _TEMPORARY_NAME


def remove_stale_temporaries(folder: str | os.PathLike, max_age_s: float = STALE_TEMPORARY_AGE_S,
                             pattern: re.Pattern[str] | None = None) -> list[Path]:
    """Delete the temporary files that killed atomic writes left in ``folder`` (the names of
    ``pattern``, by default :func:`temporary_name_pattern`; plain files, unmodified for ``max_age_s``,
    so a concurrent writer's file stays); returns them. Nothing else is touched, and a file that
    cannot be removed is left as it is.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     _ = Path(folder, ".model.pt.abcd1234.tmp").write_bytes(b"partial")
        ...     [p.name for p in remove_stale_temporaries(folder, max_age_s=0)]
        ['.model.pt.abcd1234.tmp']
    """
    removed = []
    now = time.time()
    try:
        candidates = [entry for entry in os.scandir(folder) if (pattern or _TEMPORARY_NAME).match(entry.name)]
    except OSError:
        return removed
    for entry in candidates:
        try:
            if entry.is_file(follow_symlinks=False) and now - entry.stat(follow_symlinks=False).st_mtime >= max_age_s:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file beside ``path``, fsync, then rename over ``path``.

    A crash leaves either the old file or the new one, never a partial file; the temporary files of
    writes killed earlier in that folder are removed first (:func:`remove_stale_temporaries`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    handle, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp_name, 0o666 & ~current_umask())  # mkstemp's 0600 → the usual permissions
        with os.fdopen(handle, "wb") as stream:
            torch.save(obj, stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def current_umask() -> int:
    """The process's file-creation mask, read without changing it (``os.umask`` only reads by setting):
    atomic writes give their temporaries ``0o666 & ~mask``, what ``open()`` would, not mkstemp's 0600."""
    mask = os.umask(0o022)  # meanwhile the common 022, not 0: a file another thread creates now is not world-writable
    os.umask(mask)
    return mask


def load_safely(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load`` with ``weights_only=True`` and errors that name the file and the fix: any file
    that is not a readable PyTorch checkpoint gives one :class:`CheckpointError`.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     _ = Path(folder, "bad.pt").write_bytes(b"\\x80\\x02garbage")
        ...     try:
        ...         load_safely(Path(folder, "bad.pt"))
        ...     except CheckpointError as err:
        ...         print(str(err).split(":")[0].startswith("cannot read checkpoint"))
        True
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist or is not a file")
    try:
        with warnings.catch_warnings():  # a corrupt header reads as an odd pickle protocol: said below instead
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        needed = _GLOBAL_NEEDED.search(str(err))
        if needed:
            raise CheckpointError(
                f"checkpoint {str(path)!r} contains code objects: it stores the Python object {needed.group(1)} "
                "(a class or function), which would run code to load, so it is refused for safety; this project "
                "loads only plain tensors and containers. Re-save its tensors with the trusted code that wrote it, "
                "e.g. torch.save({'state_dict': model.state_dict()}, path)"
            ) from None
        raise _corrupt(path, err) from None
    except _CORRUPT_FILE_ERRORS as err:
        raise _corrupt(path, err) from None


def _corrupt(path: Path, err: BaseException) -> CheckpointError:
    """The one-line error for a file torch cannot read, with what torch said (shortened; left out when
    it is torch's advice about ``weights_only``, which must stay on)."""
    detail = " ".join(_ANSI_ESCAPE.sub("", str(err)).split())[:160]
    said = "" if isinstance(err, pickle.UnpicklingError) or "weights_only" in detail else \
        f"; {type(err).__name__}: {detail}"
    return CheckpointError(f"cannot read checkpoint {str(path)!r}: it is corrupt, truncated or not a PyTorch "
                           f"checkpoint (re-download or re-save it){said}")


def check_state_dict(state: Any, what: str = "checkpoint") -> dict[str, Tensor]:
    """``state`` as a dict if it is a state dict (string keys, tensor values), else one
    :class:`CheckpointError` naming ``what`` and the first entry that is not.

    Example:
        >>> sorted(check_state_dict({"w": torch.zeros(1)}))
        ['w']
        >>> check_state_dict({"w": [0.0]}, "model file 'm.pt'")
        Traceback (most recent call last):
        ...
        evidential_fusion.checkpoint.CheckpointError: model file 'm.pt' is corrupt ... is a list, ...
    """
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{what} is corrupt or not of this format: its state dict is a {type(state).__name__}, "
                              "not a dict of tensors")
    for key, value in state.items():
        if not isinstance(key, str):
            raise CheckpointError(f"{what} is corrupt or not of this format: its state dict has the key {key!r}, "
                                  "not a name")
        if not isinstance(value, Tensor):
            raise CheckpointError(f"{what} is corrupt or not of this format: its state dict's entry {key!r} is a "
                                  f"{type(value).__name__}, not a tensor")
    return dict(state)


def extract_state_dict(payload: Any, keys: tuple[str, ...] = ("state_dict", "model", "model_state_dict")) -> dict:
    """The state dict inside a loaded checkpoint: the payload itself, or its first entry named in ``keys``."""
    if isinstance(payload, Mapping):
        for key in keys:
            if key in payload and isinstance(payload[key], Mapping):
                return check_state_dict(payload[key], "the checkpoint")
        if payload and all(isinstance(v, Tensor) for v in payload.values()):
            return check_state_dict(payload, "the checkpoint")
        raise CheckpointError(
            f"no state dict found: expected tensors or an entry named one of {list(keys)}, "
            f"found entries {sorted(map(str, payload))[:10]}"
        )
    raise CheckpointError(f"a checkpoint must hold a dict, found {type(payload).__name__}")


def strip_prefix(state: Mapping[str, Tensor], prefix: str = "module.") -> dict[str, Tensor]:
    """Remove ``prefix`` from every key that has it (DataParallel/DDP checkpoints)."""
    return {k.removeprefix(prefix): v for k, v in state.items()}


@dataclass
class KeyReport:
    """How a state dict's keys compare with a model's."""

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    matched: int = 0

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def describe(self, limit: int = 8) -> str:
        def listing(items: list) -> str:
            shown = ", ".join(map(str, items[:limit]))
            return shown + (f", … (+{len(items) - limit} more)" if len(items) > limit else "")

        parts = [f"{self.matched} keys match"]
        if self.missing:
            parts.append(f"{len(self.missing)} missing from the checkpoint: {listing(self.missing)}")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected: {listing(self.unexpected)}")
        if self.mismatched:
            rows = [f"{k} (checkpoint {tuple(a)} vs model {tuple(b)})" for k, a, b in self.mismatched]
            parts.append(f"{len(self.mismatched)} with other shapes: {listing(rows)}")
        return "; ".join(parts)


def compare_keys(state: Mapping[str, Tensor], expected: Mapping[str, Tensor]) -> KeyReport:
    """Compare a state dict with a model's ``state_dict()`` (names and shapes)."""
    report = KeyReport()
    for key, value in state.items():
        if key not in expected:
            report.unexpected.append(key)
        elif tuple(value.shape) != tuple(expected[key].shape):
            report.mismatched.append((key, tuple(value.shape), tuple(expected[key].shape)))
        else:
            report.matched += 1
    report.missing = [k for k in expected if k not in state]
    return report


def _dtype_kind(tensor: Tensor) -> str:
    """A tensor's kind of number: a weight loads from one of the same kind only (precision may differ)."""
    if tensor.is_complex():
        return "complex"
    if tensor.is_floating_point():
        return "floating"
    return "boolean" if tensor.dtype == torch.bool else "integer"


def load_matching_state_dict(model: nn.Module, state: Mapping[str, Tensor], what: str = "checkpoint") -> KeyReport:
    """Load ``state`` into ``model`` strictly, raising one :class:`CheckpointError` listing every problem."""
    state = check_state_dict(state, what)
    expected = model.state_dict()
    report = compare_keys(state, expected)
    if not report.ok:
        raise CheckpointError(f"{what} does not fit {type(model).__name__}: {report.describe()}")
    other_kinds = [f"{key} ({state[key].dtype} for {value.dtype})" for key, value in expected.items()
                   if _dtype_kind(state[key]) != _dtype_kind(value)]
    if other_kinds:
        raise CheckpointError(f"{what} does not fit {type(model).__name__}: {len(other_kinds)} tensors of another "
                              f"kind, e.g. {', '.join(other_kinds[:3])}; the file is corrupt or not of this model")
    try:
        model.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, ValueError) as err:  # e.g. a complex tensor for a real weight
        detail = " ".join(str(err).split())[:200]
        raise CheckpointError(f"{what} does not fit {type(model).__name__}: its tensors cannot be copied into the "
                              f"model's ({detail})") from None
    return report
