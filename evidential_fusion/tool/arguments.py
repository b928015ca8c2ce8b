"""Argument parsing of the tool: one-line errors, checked numbers and the option groups that several
commands share (model, data)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

#: Datasets the tool opens by name (``--dataset``).
DATASETS = ("motorcycle", "synthetic", "sceneflow", "kitti2012", "kitti2015", "middlebury", "eth3d")


class UsageError(ValueError):
    """A problem with what the user asked for; printed as one line, exit status 2."""


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Help with every option's default: ``(default: X)`` is appended to a help text that does not
    already state it; no default (None) and off-by-default flags get nothing (there is none to state)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if default is None or default is False or default == argparse.SUPPRESS or _states_default(text):
            return text
        if isinstance(default, (tuple, list)):  # as typed: (256, 512) -> "256x512" for HxW, else "256 512"
            values = [f"{value:g}" if isinstance(value, float) else str(value) for value in default]
            shown = ("x" if action.metavar == "HxW" else " ").join(values)
        else:
            shown = f"{default:g}" if isinstance(default, float) else str(default)
        return f"{text} (default: {shown.replace('%', '%%')})"


def _states_default(text: str) -> bool:
    """Whether a help text already says what the default is ("default: ...", "(default X ...")."""
    return any(mark in text for mark in ("default:", "(default ", "%(default)"))


class OneLineArgumentParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (problem, then where to read more), exit 2, and
    whose help states each option's default (:class:`DefaultsHelpFormatter`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def _number(kind: type, low: float, inclusive: bool) -> Callable[[str], Any]:
    """An argparse type: a ``kind`` number ≥ ``low`` (or > ``low``), named in the error."""
    bound = f"{'>=' if inclusive else '>'} {low:g}"

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {'whole ' if kind is int else ''}number {bound}, "
                                             f"got {text!r}") from None
        if not (math.isfinite(value) and (value >= low if inclusive else value > low)):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text!r}")
        return value

    return parse


positive_int = _number(int, 1, True)
non_negative_int = _number(int, 0, True)
positive_float = _number(float, 0, False)


def non_empty_path(text: str) -> str:
    """An argparse type: a path that is not empty (``-o ''`` would otherwise mean the current folder).

    Example:
        >>> non_empty_path("out")
        'out'
    """
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a path, got an empty one")
    return text


def callable_spec(text: str) -> str:
    """An argparse type: ``package.module:function`` (checked for its form only, nothing imported)."""
    from ..zoo import is_callable_spec

    if not is_callable_spec(text):
        raise argparse.ArgumentTypeError(f"expected package.module:function, got {text!r}")
    return text


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` → (H, W)."""
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW (e.g. 256x512), got {text!r}") from None
    if height < 1 or width < 1:
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return height, width


def add_model_options(parser: argparse.ArgumentParser, model_help: str, inference: bool = True,
                      device: bool = True) -> None:
    """``--model``, ``--checkpoint``, ``--trust-builder``, ``--device`` (unless the command has its own),
    ``--no-memory-check`` (and, for the commands that run a model on images, ``--raw-uncertainty``)."""
    group = parser.add_argument_group("model")
    group.add_argument("--model", metavar="NAME[.TAG]|FILE|MODULE:FUNCTION", default=None, help=model_help)
    group.add_argument("--checkpoint", help="weights to load into --model (a model file, a training checkpoint "
                       "of `train`, or a format the model registers, e.g. an official release)")
    group.add_argument("--trust-builder", metavar="MODULE:FUNCTION", type=callable_spec, default=None,
                       help="let a model file built by this package.module:function load (a file may otherwise "
                       "name only a model of the zoo or an installed entry point: nothing else is imported)")
    if device:
        group.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:N")
    if inference:
        group.add_argument("--raw-uncertainty", action="store_true",
                           help="ignore the model's post-hoc calibration: report the raw predictive intervals, "
                           "coverage and NLL (disparities, variances and rankings are the same either way)")
    group.add_argument("--no-memory-check", action="store_true",
                       help="run even when the estimated peak memory exceeds the free memory")


def add_dataset_options(parser: argparse.ArgumentParser, default: str | None) -> None:
    """``--dataset`` and the options that locate or generate its samples."""
    group = parser.add_argument_group("data")
    group.add_argument("--dataset", choices=DATASETS, default=default, required=default is None,
                       help="dataset to read by name" + ("" if default else " (required)"))
    group.add_argument("--root", help="dataset folder (all but motorcycle and synthetic)")
    group.add_argument("--split", help="dataset split (default: test for sceneflow, train/training otherwise)")
    group.add_argument("--sceneflow-pass", default="final", choices=("clean", "final"), help="Scene Flow render pass")
    group.add_argument("--resolution", default="Q", choices=("Q", "H", "F"), help="Middlebury 2014 resolution")
    group.add_argument("--num-samples", type=positive_int, default=8, help="synthetic: number of scenes")
    group.add_argument("--synthetic-size", type=parse_size, default=(256, 512), metavar="HxW",
                       help="synthetic: scene size in pixels")
    group.add_argument("--synthetic-disparity", type=float, nargs=2, default=(1.0, 64.0), metavar=("LOW", "HIGH"),
                       help="synthetic: range of the scenes' disparities in pixels")
    group.add_argument("--seed", type=int, default=0, help="seed of the synthetic scenes (and, for train, of the "
                       "fresh weights and the data order)")


def describe_options(parser: argparse.ArgumentParser, texts: dict[str, str]) -> None:
    """Give the options named by ``texts`` (dest -> help) that have no help text yet that help (options
    that a shared helper adds without one)."""
    for action in parser._actions:
        if action.dest in texts and not action.help:
            action.help = texts[action.dest]
