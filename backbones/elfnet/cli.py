"""``elfnet``: the tool of :mod:`evidential_fusion.tool` with ELFNet's defaults.

    elfnet demo                                        # = evidential-fusion demo --model elfnet_psm.photo
    elfnet predict LEFT RIGHT -o OUT --checkpoint elfnet_pretrain.tar   # an official checkpoint
    elfnet evaluate --model elfnet.reference_seed0     # the untrained parity weights
    elfnet train --dataset synthetic --output-dir runs/try --max-steps 10   # the official configuration
    elfnet train --model lite ...                      # ELFNet-lite, its trunk from PSMNet's KITTI 2015 weights

What differs from ``evidential-fusion``: the default model is the shipped ELFNet-PSM
(``elfnet_psm.photo``, the zoo's default too); ``train`` trains the official ELFNet by default and
takes ``--model lite`` for ``elfnet_lite.psmnet_trunk``; a ``--checkpoint`` given without ``--model`` may be
an official ``.tar``/``.pth`` (loaded into the official configuration), besides a model file or a
checkpoint of ``train`` (which record their model); ``calibrate`` re-fits an ELFNet model file in place of
its own calibration.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from evidential_fusion.tool import ToolProfile
from evidential_fusion.tool import main as tool_main

DEFAULT_MODEL = "elfnet_psm.photo"


def _load_checkpoint(path: str) -> Any:
    """A ``--checkpoint`` alone that is not a model file or training checkpoint (the tool loads those
    itself): an official ELFNet ``.tar``/``.pth`` or a plain state dict, in the official configuration
    (the zoo's ``elfnet`` and its checkpoint filter)."""
    from evidential_fusion.zoo import create_model

    return create_model("elfnet", checkpoint_path=path)


def _add_calibrate(commands: Any) -> None:
    from evidential_fusion.tool.arguments import describe_options
    from evidential_fusion.tool.calibrate import CALIBRATION_HELP

    from .calibrate import add_arguments

    command = commands.add_parser("calibrate", help="fit the post-hoc calibration of an ELFNet model file on "
                                  "held-out synthetic scenes and store it in the file (weights unchanged)")
    describe_options(add_arguments(command), CALIBRATION_HELP)


def _run_calibrate(args: argparse.Namespace) -> int:
    from .calibrate import run

    return run(args, command="elfnet calibrate " + " ".join(sys.argv[2:]))


PROFILE = ToolProfile(
    prog="elfnet",
    description="ELFNet stereo matching with trustworthy uncertainty: predict, evaluate, demo, train, calibrate.",
    default_model=DEFAULT_MODEL,
    train_model="elfnet",
    model_aliases={"lite": "elfnet_lite.psmnet_trunk"},
    load_checkpoint=_load_checkpoint,
    commands={"calibrate": (_add_calibrate, _run_calibrate)},
    examples="examples:\n" + "\n".join(__doc__.splitlines()[2:7]) + "\n\nWithout --model or --checkpoint the "
    "commands run the project's default model, elfnet_lite.synthetic (ELFNet-lite trained on synthetic scenes on a "
    "CPU, not the paper's model); --model elfnet.reference_seed0 gives the untrained reference weights.",
)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``elfnet`` command; returns the exit status (0 ok, 2 bad input, 130 interrupted)."""
    return tool_main(argv, PROFILE)


if __name__ == "__main__":
    sys.exit(main())
