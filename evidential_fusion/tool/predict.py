"""``predict``: disparity and uncertainty maps of stereo pairs (files, folders or glob patterns)."""

from __future__ import annotations

import argparse
from typing import Any

from ..engine.predict import OUTPUT_SIZES, predict_files
from ..engine.prediction_outputs import UNCERTAINTY_KINDS
from . import models
from .arguments import add_model_options, non_empty_path, positive_float, positive_int
from .models import ToolProfile

MODEL_HELP = ("the model: a zoo name (NAME or NAME.TAG, see list_models), a model file, a training checkpoint of "
              "`train` (run/checkpoints/step_N.pt), or package.module:function")


def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``predict`` sub-command and its options."""
    predict = commands.add_parser("predict", help="disparity and uncertainty maps of stereo pairs")
    predict.add_argument("left", help="left image, folder of left images, or quoted glob pattern")
    predict.add_argument("right", help="right image, folder or pattern (folders pair files by name)")
    predict.add_argument("-o", "--output", required=True, type=non_empty_path,
                         help="output folder (created if missing)")
    predict.add_argument("--batch-size", type=positive_int, default=1, help="pairs of one size per forward pass")
    predict.add_argument("--scale", type=positive_float, default=1.0,
                         help="run the model on each pair resized by this factor (outputs at the input size "
                         "unless --output-size processed)")
    predict.add_argument("--output-size", choices=OUTPUT_SIZES, default="input",
                         help="size of the written maps: input = the input images' (resized back from the model's), "
                         "processed = the size the model ran at (disparities in its pixels; the legend records "
                         "that size and the scale)")
    predict.add_argument("--max-uncertainty", type=float, default=None, metavar="PX2",  # checked with the inputs
                         help="confidence filter: pixels whose uncertainty is above this are marked invalid")
    predict.add_argument("--uncertainty", choices=UNCERTAINTY_KINDS, default="variance",
                         help="uncertainty the filter uses (variance = aleatoric + epistemic)")
    predict.add_argument("--interval", type=float, default=None, metavar="LEVEL",  # checked with the inputs
                         help="also write the bounds of the central predictive interval of this probability "
                         "(e.g. 0.9), calibrated when the model carries a calibration")
    predict.add_argument("--max-disparity-color", type=positive_float, default=None, metavar="PX",
                         help="top of the disparity colour scale (default: each map's maximum)")
    add_model_options(predict, MODEL_HELP)


def run(args: argparse.Namespace, profile: ToolProfile) -> int:
    """Predict every pair (the images normalised as the model's input contract says); the model is
    loaded only once the inputs have been checked."""
    def model() -> Any:
        return models.load_model(profile, args.model, args.checkpoint, raw_uncertainty=args.raw_uncertainty)

    predict_files(model, args.left, args.right, args.output, batch_size=args.batch_size, device=args.device,
                  max_uncertainty=args.max_uncertainty,
                  uncertainty_kind=args.uncertainty, max_disparity=args.max_disparity_color, scale=args.scale,
                  interval=args.interval, memory_check=not args.no_memory_check, output_size=args.output_size)
    return 0
