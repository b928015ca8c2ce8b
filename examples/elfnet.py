"""ELFNet from the command line: ``python examples/elfnet.py {demo,predict,train,evaluate} ...``.

At this stage of the project only ``--help`` is wired; the subcommands arrive with the issues that
deliver them (prediction/training/evaluation and the trained default model).
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="elfnet", description=__doc__.splitlines()[0])
    parser.add_subparsers(dest="command", metavar="{}")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    parser.parse_args(argv)
    parser.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
