"""``evaluate``: the metrics table (JSON, Markdown) and plots of a model on a dataset, its images
normalised and its pixels chosen as the model's input contract says."""

from __future__ import annotations

import argparse
from typing import Any

from ..baselines import sgbm_disparity
from ..contract import SGBM_MAX_DISPARITY, contract_of, ground_truth_inputs
from ..engine.evaluate import EvaluationConfig, evaluate
from ..engine.predict import resolve_device
from ..engine.prediction_inputs import check_output_dir
from . import models
from .arguments import UsageError, add_dataset_options, add_model_options, parse_size, positive_float, positive_int
from .datasets import PreparedDataset, dataset_name, open_dataset
from .models import ToolProfile, output_labels
from .predict import MODEL_HELP

SGBM_LABEL = "OpenCV SGBM"


def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``evaluate`` sub-command and its options."""
    command = commands.add_parser("evaluate", help="metrics table, JSON, Markdown and plots on a dataset")
    add_dataset_options(command, default="motorcycle")
    command.add_argument("-o", "--output", default=f"{profile.prog}_eval", help="output folder")
    command.add_argument("--limit", type=positive_int, default=None, help="only the first N samples (default: all)")
    command.add_argument("--scale", type=positive_float, default=1.0, help="resize every sample by this factor")
    command.add_argument("--crop", type=parse_size, default=None, metavar="HxW",
                         help="centre crop after scaling (default: none)")
    command.add_argument("--batch-size", type=positive_int, default=1, help="samples of one size per forward pass")
    command.add_argument("--max-disp", type=positive_float, default=None,
                         help="score only d < this (default: the model's card, evaluation_max_disparity)")
    command.add_argument("--exclude-occluded", action="store_true", help="do not score occluded pixels")
    command.add_argument("--ground-truth-to-model", action="store_true",
                         help="pass the ground truth to the model, as some official evaluations do")
    command.add_argument("--no-pooled-sparsification", action="store_true",
                         help="skip pooled AUSE/AURG (they keep every pixel in memory)")
    command.add_argument("--sgbm", action="store_true", help="also score OpenCV SGBM as a reference")
    command.add_argument("--no-plots", action="store_true", help="write the table, JSON and Markdown only")
    command.add_argument("--plot-backend", choices=("auto", "matplotlib", "opencv"), default="auto",
                         help="what draws the plots: auto is matplotlib when installed, else OpenCV")
    add_model_options(command, MODEL_HELP)


def run(args: argparse.Namespace, profile: ToolProfile) -> int:
    """Score the model (and SGBM with ``--sgbm``) and write the table, JSON, Markdown and plots."""
    try:
        device = resolve_device(args.device)
    except ValueError as err:
        raise UsageError(str(err)) from None
    check_output_dir(args.output)
    dataset = PreparedDataset(open_dataset(args), args.scale, args.crop, args.limit)
    if len(dataset) == 0:
        raise UsageError(f"dataset {args.dataset} holds no sample")
    model = models.load_model(profile, args.model, args.checkpoint, raw_uncertainty=args.raw_uncertainty)
    if args.ground_truth_to_model and not ground_truth_inputs(model):
        raise UsageError("--ground-truth-to-model: this model declares no ground truth its forward takes (its input "
                         "contract's ground_truth_inputs is empty)")
    scale = args.scale
    references = {"sgbm": lambda s: sgbm_disparity(s.left, s.right, SGBM_MAX_DISPARITY * scale)} if args.sgbm else None
    max_disparity = args.max_disp or contract_of(model).evaluation_max_disparity
    config = EvaluationConfig(max_disparity=max_disparity, exclude_occluded=args.exclude_occluded,
                              pooled_sparsification=not args.no_pooled_sparsification,
                              ground_truth_to_model=args.ground_truth_to_model, batch_size=args.batch_size)
    result = evaluate(model, dataset, config, device=device, labels=output_labels(model, sgbm=SGBM_LABEL),
                      dataset_name=dataset_name(args), extra_outputs=references,
                      memory_check=not args.no_memory_check)
    files = result.write(args.output, plots=not args.no_plots, backend=args.plot_backend)
    print(result.table())
    print("wrote " + ", ".join(str(p) for p in files.values()))
    return 0
