"""``calibrate``: fit the post-hoc calibration of a model on held-out scenes (the model frozen) and
write the model with it as a model file (:mod:`evidential_fusion.model_file`). The scenes, the
normalisation and the scored pixels are the model's input contract's (``calibration_scenes``: the
scenes its card names, else :data:`~evidential_fusion.contract.DEFAULT_CALIBRATION_SCENES`); each
scene option given replaces that part of them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

from ..calibration import CALIBRATION_PREFIX
from ..contract import contract_of, model_name
from ..engine.calibrate import (
    add_synthetic_calibration_arguments,
    fit_on_synthetic_scenes,
    scenes_from_arguments,
)
from ..engine.prediction_inputs import check_output_dir, destination_problems
from ..model_file import model_file_destination_problem, save_model
from . import models
from .arguments import UsageError, add_model_options, describe_options
from .models import ToolProfile
from .predict import MODEL_HELP

#: Help texts of the calibration options that engine.calibrate adds without one.
CALIBRATION_HELP = {
    "num_scenes": "number of held-out synthetic scenes to fit on",
    "size": "size of the scenes in pixels",
    "disparity": "range of the scenes' disparities in pixels",
    "pixels_per_image": "pixels drawn from each scene for the fit",
    "device": "where the model runs: cpu, cuda, cuda:N",
}

def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``calibrate`` sub-command and its options."""
    command = commands.add_parser("calibrate", help="fit the post-hoc calibration of a model on held-out "
                                  "scenes and write it with the model as a model file")
    command.add_argument("-o", "--output", required=True, help="model file to write (.pt)")
    add_synthetic_calibration_arguments(command, None)
    card = " (default: the scenes the model's card names, calibration_scenes)"
    describe_options(command, {key: text + (card if key in ("num_scenes", "size", "disparity") else "")
                               for key, text in CALIBRATION_HELP.items()})
    add_model_options(command, MODEL_HELP, inference=False, device=False)


def _lossless_dtype(model: torch.nn.Module) -> torch.dtype:
    """float16 when every floating weight survives it exactly (weights read from a float16 file), else
    float32: the written weights are the model's, unchanged."""
    weights = [value for key, value in model.state_dict().items()
               if value.is_floating_point() and not key.startswith(CALIBRATION_PREFIX)]
    lossless = all(torch.equal(value, value.half().to(value.dtype)) for value in weights)
    return torch.float16 if lossless else torch.float32


def _check_scene_options(args: argparse.Namespace) -> None:
    """Refuse, before the model loads, scene options that describe no scenes (a size or a disparity
    range the generator cannot make)."""
    from ..engine.calibrate import SyntheticScenes

    if args.size is None and args.disparity is None:
        return
    size = tuple(args.size) if args.size is not None else (64, 64)
    disparity = tuple(args.disparity) if args.disparity is not None else (1.0, 2.0)
    try:
        SyntheticScenes(1, 0, size, disparity).dataset()
    except ValueError as err:
        raise UsageError(str(err)) from None


def run(args: argparse.Namespace, profile: ToolProfile) -> int:
    """Fit on the scenes the options describe and write ``--output`` (the weights unchanged)."""
    output = Path(args.output)
    check_output_dir(output.parent)
    problems = destination_problems([output])
    problem = problems[0] if problems else model_file_destination_problem(output)
    if problem is not None:
        raise UsageError(problem)
    _check_scene_options(args)  # before the model loads
    torch.set_num_threads(args.threads)
    model = models.load_model(profile, args.model, args.checkpoint)
    try:
        scenes = scenes_from_arguments(args, contract_of(model).calibration_scenes)
        scenes.dataset()  # checks the size and the disparity range before the fit
    except ValueError as err:
        raise UsageError(str(err)) from None
    if model_name(model) is None:
        raise UsageError("this model has no zoo name to rebuild it from, so it cannot be written as a model file; "
                         "register it (register_model) or give --model package.module:function")
    command = f"{profile.prog} calibrate " + " ".join(sys.argv[2:])
    model.calibration, record = fit_on_synthetic_scenes(model, scenes, family=args.family, device=args.device,
                                                        pixels_per_image=args.pixels_per_image, command=command)
    problem = model_file_destination_problem(output)  # again: the fit took a while, the folder may have changed
    if problem is not None:
        raise UsageError(problem)
    save_model(model, output, metadata={"calibrated_from": args.model or profile.model_spec(None),
                                        "calibration": record}, dtype=_lossless_dtype(model))
    print(f"written to {output}")
    return 0
