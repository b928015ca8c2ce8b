"""The parser and the entry point: one command per module, every user error one line and exit 2."""

from __future__ import annotations

import argparse
import errno
import os
import sys
from collections.abc import Sequence
from pathlib import Path

# the command modules (each has add_command and run), named in full: `from . import` would take them
# from this package, whose __init__ imports this module
import evidential_fusion.tool.calibrate as calibrate
import evidential_fusion.tool.demo as demo
import evidential_fusion.tool.evaluate as evaluate
import evidential_fusion.tool.models_command as models_command
import evidential_fusion.tool.predict as predict
import evidential_fusion.tool.train as train

from ..checkpoint import CheckpointError
from ..compose import BranchOutputError, NonFiniteOutputError
from ..data.errors import DataFormatError
from ..data.optional import MissingOptionalDependencyError
from ..data.resize import CropSizeError
from ..engine.evaluate import NoGroundTruthError
from ..engine.memory import MemoryBudgetError
from ..engine.output_files import OutputWriteError
from ..engine.prediction_inputs import PredictionInputError
from ..registry import BackboneRegistryError
from ..validation import StereoInputError
from .arguments import OneLineArgumentParser, UsageError
from .models import Command, ToolProfile, trusting_builder

EXAMPLES = """examples:
  {prog} predict LEFT RIGHT -o OUT          # two files, two folders or two quoted glob patterns
  {prog} evaluate --dataset motorcycle -o eval/
  {prog} demo                               # the bundled Motorcycle pair, one picture and a table
  {prog} train --dataset synthetic --model NAME --output-dir runs/try --max-steps 10
  {prog} calibrate --model NAME.TAG --output calibrated.pt
  {prog} models                             # every model and weight set: source, licence, training data

Without --model the commands run the default model of the zoo ({default})."""

COMMANDS: dict[str, Command] = {
    "predict": (predict.add_command, predict.run),
    "evaluate": (evaluate.add_command, evaluate.run),
    "demo": (demo.add_command, demo.run),
    "train": (train.add_command, train.run),
    "calibrate": (calibrate.add_command, calibrate.run),
    "models": (models_command.add_command, models_command.run),
}
USER_ERRORS = (UsageError, CheckpointError, FileNotFoundError, DataFormatError, MissingOptionalDependencyError,
               NotADirectoryError, PermissionError, MemoryBudgetError, NonFiniteOutputError, NoGroundTruthError,
               StereoInputError, BackboneRegistryError, BranchOutputError, CropSizeError)


#: The tool's own profile (``evidential-fusion``).
DEFAULT_PROFILE = ToolProfile()


def _commands(profile: ToolProfile) -> dict[str, Command]:
    """The tool's commands, each ``(add, run)`` with the profile bound, the profile's own over them."""
    bound: dict[str, Command] = {
        name: (lambda sub, add=add: add(sub, profile), lambda args, run=run: run(args, profile))
        for name, (add, run) in COMMANDS.items()
    }
    return {**bound, **profile.commands}


def build_parser(profile: ToolProfile = DEFAULT_PROFILE) -> argparse.ArgumentParser:
    """The tool's argument parser for ``profile``."""
    default = profile.default_model or "see list_models(pretrained=True)"
    parser = OneLineArgumentParser(prog=profile.prog, description=profile.description,
                                   formatter_class=argparse.RawDescriptionHelpFormatter,
                                   epilog=profile.examples or EXAMPLES.format(prog=profile.prog, default=default))
    commands = _commands(profile)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(commands) + "}")
    for add, _ in commands.values():
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None, profile: ToolProfile = DEFAULT_PROFILE) -> int:
    """Run one command; returns the exit status (0 ok, 2 bad input, 130 interrupted)."""
    args = build_parser(profile).parse_args(None if argv is None else list(argv))
    try:
        with trusting_builder(getattr(args, "trust_builder", None)):  # --trust-builder, for every command
            status = _commands(profile)[args.command][1](args)
        sys.stdout.flush()  # a reader that went away (| head) shows here, not as a traceback at exit
        return status
    except BrokenPipeError:
        return _reader_gone()
    except PredictionInputError as err:
        _report(profile.prog, args.command, err.problems)
    except Exception as err:  # a user error or a failed write is one line; anything else is re-raised
        failure = write_failure(err, _output_of(args))
        if failure is not None:
            _report(profile.prog, args.command, [write_failure_line(failure, _output_of(args))])
        elif isinstance(err, USER_ERRORS):
            _report(profile.prog, args.command, [str(err)])
        else:
            raise
    except KeyboardInterrupt:
        print(f"{profile.prog} {args.command}: interrupted{_interrupted_detail(args)}", file=sys.stderr)
        return 130
    return 2


#: Why a write fails for want of room or of permission, as the one line says it.
WRITE_FAILURES = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is full",
    errno.EROFS: "the file system is read-only, so not writable",
    errno.EACCES: "the location is not writable (permission denied)",
}


def _output_of(args: argparse.Namespace) -> Path | None:
    """What the command writes: ``--output`` or ``--output-dir`` (None for a command that writes nothing)."""
    value = getattr(args, "output", None) or getattr(args, "output_dir", None)
    return None if value is None else Path(value)


def _under(path: str | os.PathLike, root: Path) -> bool:
    """Whether ``path`` is ``root`` or lies under it (both taken as absolute)."""
    path, root = Path(path).absolute(), root.absolute()
    return path == root or root in path.parents


def _on_output(filename: str | os.PathLike | None, output: Path | None) -> bool:
    """Whether a failed call on ``filename`` was a write of the command's ``output``: a path under it, the
    hidden temporary beside it of an atomic write (``.NAME.XXXXXXXX.tmp``), or no path at all (a write to
    an open file: inputs are opened by name, so a denied read names its file)."""
    if output is None:
        return False
    if filename is None:
        return True
    path = Path(filename)
    temporary = path.parent.absolute() == output.parent.absolute() and path.name.startswith(f".{output.name}.")
    return temporary or _under(path, output)


def write_failure(error: BaseException, output: Path | None) -> OSError | None:
    """The OSError of a failed write among ``error`` and the errors it was raised from or during
    (torch's writer wraps it in a RuntimeError), else None. A full disk, a full quota or a read-only file
    system is always a write; a denied permission only on an output (a denied input read is not).

    Example:
        >>> import errno
        >>> write_failure(RuntimeError("writer failed"), None) is None
        True
        >>> full = OSError(errno.ENOSPC, "No space left on device")
        >>> try:
        ...     raise RuntimeError("writer failed") from full
        ... except RuntimeError as wrapped:
        ...     write_failure(wrapped, None) is full
        True
    """
    seen: set[int] = set()
    current: BaseException | None = error
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in WRITE_FAILURES:
            on_output = isinstance(current, OutputWriteError) or _on_output(current.filename, output)
            if current.errno != errno.EACCES or on_output:
                return current
        current = current.__cause__ or current.__context__
    return None


def write_failure_line(failure: OSError, output: Path | None) -> str:
    """The one line for a failed write: which path, why, and that what was there is kept."""
    path = Path(failure.filename) if failure.filename is not None else output
    if path is not None and path.name.startswith(".") and path.suffix == ".tmp":
        path = path.parent  # a hidden temporary of an atomic write: name its folder
    where = f"cannot write {path}" if path is not None else "a write failed"
    return (f"{where}: {WRITE_FAILURES[failure.errno]} ({failure.strerror or failure}); free some space or choose "
            "another output; files written before are complete and nothing was half-written")


def _reader_gone() -> int:
    """The reader of stdout closed it (``... | head``): stop quietly, as tools killed by SIGPIPE do, with
    their status 141 (128 + SIGPIPE); stdout goes to /dev/null so that the exit's flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is no file (e.g. captured in a test): nothing is left to flush
        pass
    return 141


def _report(prog: str, command: str, lines: Sequence[str]) -> None:
    for line in lines:
        print(f"{prog} {command}: error: {' '.join(str(line).split())}", file=sys.stderr)


def _interrupted_detail(args: argparse.Namespace) -> str:
    """What an interrupted command left: for ``train``, the checkpoint to resume from."""
    if args.command != "train":
        return "; files already written are complete, nothing else was written"
    from ..engine import latest_checkpoint

    last = latest_checkpoint(args.output_dir) if Path(args.output_dir).is_dir() else None
    if last is None:
        return "; no checkpoint was written yet"
    return f"; last checkpoint written: {last} (continue with --resume latest)"
