"""``models``: the zoo's models and weight sets, with where each set comes from, its licence and
what it was trained on (``list_models`` and ``describe_weights`` on the command line)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from ..zoo import describe_weights, list_models
from .arguments import UsageError
from .models import ToolProfile


def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``models`` sub-command and its options."""
    command = commands.add_parser("models", help="list the models of the zoo and their weight sets")
    command.add_argument("pattern", nargs="?", default="*",
                         help="shell-style filter on the names, e.g. 'my_net*' (default: *, all)")
    command.add_argument("--json", action="store_true", help="one JSON object per weight set instead of a table")


def run(args: argparse.Namespace, profile: ToolProfile) -> int:
    """Print every weight set (``NAME.TAG``) matching the pattern, then the models without one."""
    rows = describe_weights(args.pattern)
    if not rows and not list_models(args.pattern):
        raise UsageError(f"no model or weight set matches {args.pattern!r}; {profile.prog} models lists them all")
    if args.json:
        for row in rows:
            print(json.dumps(row, sort_keys=True))
        return 0
    default = profile.model_spec(None) if rows else None
    for row in rows:
        marker = "  (default)" if row["name"] == default else ""
        print(f"{row['name']}{marker}\n  kind: {row['kind']}\n  source: {row['source']}\n"
              f"  licence: {row['licence']}\n  trained on: {row['trained_on']}")
    tagged = {row["name"].partition(".")[0] for row in rows}
    untagged = [name for name in list_models(args.pattern) if name not in tagged]
    if untagged:
        print("without weight sets (fresh initialisation, or --checkpoint): " + ", ".join(untagged))
    return 0
