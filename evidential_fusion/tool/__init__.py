"""The command-line tool, for any model of the zoo (``evidential-fusion``): ``predict``, ``evaluate``,
``demo``, ``train`` and ``calibrate``.

    evidential-fusion demo                                          # the default model on the bundled pair
    evidential-fusion predict left.png right.png -o out/ --model mynet.kitti
    evidential-fusion train --model my_pkg.nets:build --dataset synthetic --output-dir runs/mine
    evidential-fusion evaluate --model mine.pt --trust-builder my_pkg.nets:build --dataset synthetic -o eval/

Each command is a module with ``add_command(subparsers, profile)`` and ``run(args, profile)``; the
model is whatever ``--model`` names (:mod:`.models`), run as an :class:`EvidentialFusion`, with the
objective, recipe, ground-truth inputs and output names it declares. A package that wants its own
console script (an alias) calls :func:`main` with a :class:`ToolProfile`. Errors in what the user gave
print one line each, ``PROG COMMAND: error: ...``, and exit with 2; Ctrl-C exits with 130.

A model file runs only code the user trusts: one that names a ``package.module:function`` other than
an installed entry point is refused before anything is imported, unless ``--trust-builder`` names
that builder (the user typing ``--model my_pkg.nets:build`` trusts it already).
"""

from .app import build_parser, main
from .arguments import OneLineArgumentParser, UsageError
from .models import ToolProfile, as_composition, load_model, output_labels

__all__ = ["OneLineArgumentParser", "ToolProfile", "UsageError", "as_composition", "build_parser", "load_model",
           "main", "output_labels"]
