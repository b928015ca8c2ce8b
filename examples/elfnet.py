"""ELFNet from the command line: ``python examples/elfnet.py {demo,predict,evaluate,train} ...``.

A thin wrapper around :func:`backbones.elfnet.cli.main` (installed as the ``elfnet`` console script);
``python examples/elfnet.py --help`` lists the commands and ``... <command> --help`` their options.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from backbones.elfnet.cli import main
except ModuleNotFoundError:  # run from a source checkout that is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from backbones.elfnet.cli import main

if __name__ == "__main__":
    sys.exit(main())
