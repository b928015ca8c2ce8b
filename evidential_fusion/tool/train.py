"""``train``: train any composition with the engine (one process, or each process of ``torchrun``),
with the objective, recipe, ground-truth inputs, normalisation and augmentation the model declares
(its input contract), or the generic ones."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..compose import CHECKPOINTING_CHOICES, set_gradient_checkpointing
from ..contract import calibration_of, contract_of, min_input_size, training_recipe
from ..engine.predict import resolve_device
from ..engine.prediction_inputs import check_output_dir
from ..engine.trainer import TrainingDivergedError, remove_run
from . import models
from .arguments import UsageError, add_dataset_options, add_model_options, non_negative_int, positive_int
from .datasets import dataset_name, training_augmentation_for, training_dataset
from .models import ToolProfile

#: The recipe's values that the command line may override, with their help texts.
_CONFIG_HELP = {
    "epochs": "passes over the dataset",
    "max_steps": "stop after this many optimiser steps in all; the epochs may end the run first",
    "batch_size": "samples per optimiser step and process (before --grad-accum-steps)",
    "grad_accum_steps": "micro-batches accumulated into one optimiser step",
    "checkpoint_every": "write a checkpoint every N steps; one is always written at the end",
    "log_every": "write a log.jsonl record every N steps",
}
_CONFIG_OPTIONS = tuple(_CONFIG_HELP)


def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``train`` sub-command and its options."""
    command = commands.add_parser("train", help="train a model (torchrun for several processes)")
    add_dataset_options(command, default=None)
    command.add_argument("--output-dir", required=True, help="log.jsonl and checkpoints/ go here")
    command.add_argument("--recipe", default=None, help="training recipe: a registered name or a .json file; "
                         "default: the model's own (training_recipe), else the engine's defaults")
    command.add_argument("--loss", default=None, help="a loss preset the model declares (objective_presets); "
                         "default: its default objective, or the generic evidential one")
    for option, text in _CONFIG_HELP.items():
        command.add_argument(f"--{option.replace('_', '-')}", type=positive_int,
                             help=f"{text} (default: the recipe's, see --recipe)")
    command.add_argument("--train-crop", type=positive_int, nargs=2, metavar=("H", "W"),
                         help="random crop of the augmentation (default: the model card's augmentation crop; KITTI "
                         "256 512; synthetic: none)")
    command.add_argument("--bf16", action="store_true", help="bf16 autocast")
    command.add_argument("--num-workers", type=non_negative_int, default=0,
                         help="data-loading worker processes (0: load in the training process)")
    command.add_argument("--resume", help="a training checkpoint, or 'latest' in --output-dir")
    command.add_argument("--overwrite", action="store_true", help="start afresh in an --output-dir that holds "
                         "a run: its log, checkpoints and TensorBoard events are removed first")
    command.add_argument("--gradient-checkpointing", choices=CHECKPOINTING_CHOICES, default="default",
                         help="recompute activations in backward: default (each part's own setting), all (lowest "
                         "memory, slower), none (fastest, most memory)")
    aliases = "".join(f"; {short}: {full}" for short, full in profile.model_aliases.items())
    add_model_options(command, f"the model to train: NAME (fresh weights drawn from --seed), NAME.TAG (start from "
                      f"those weights), a model file or package.module:function (default: "
                      f"{profile.train_model or 'none, required'}{aliases})", inference=False)


def _config(args: argparse.Namespace, model: nn.Module) -> Any:
    """The recipe (``--recipe``, else the model's own) with the command-line overrides."""
    from ..engine import TrainConfig, load_recipe

    overrides: dict[str, Any] = {"output_dir": args.output_dir, "seed": args.seed, "bf16": args.bf16,
                                 "num_workers": args.num_workers}
    try:
        overrides["device"] = None if args.device == "auto" else str(resolve_device(args.device))
        overrides |= {key: getattr(args, key) for key in _CONFIG_OPTIONS if getattr(args, key) is not None}
        recipe = args.recipe or training_recipe(model)
        return load_recipe(recipe, **overrides) if recipe else TrainConfig(**overrides)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _model(args: argparse.Namespace, profile: ToolProfile) -> nn.Module:
    """The model to train, its initialisation drawn from ``--seed``; a post-hoc calibration is dropped
    (training invalidates it)."""
    spec = args.model
    if spec is None and args.checkpoint is None:
        if profile.train_model is None:
            raise UsageError("train needs --model NAME[.TAG]|FILE|package.module:function, the model to train")
        spec = profile.train_model
    torch.manual_seed(args.seed)
    model = models.load_model(profile, spec, args.checkpoint, log=None).train()
    if calibration_of(model) is not None:
        model.calibration = None
    set_gradient_checkpointing(model, args.gradient_checkpointing)
    return model


def _check_destination(args: argparse.Namespace) -> None:
    """Refuse, before anything is built, a resume file that is missing and a folder that is a file or
    holds files without ``--resume`` or ``--overwrite`` (a new run would mix with, and prune, the old)."""
    if args.resume not in (None, "latest") and not Path(args.resume).is_file():
        raise UsageError(f"training checkpoint to resume from not found: {args.resume}")
    if args.overwrite and args.resume is not None:
        raise UsageError("--overwrite starts afresh and --resume continues: give one of them")
    output_dir = Path(args.output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise UsageError(f"--output-dir {output_dir} exists and is not a folder; name a folder (created if missing)")
    check_output_dir(output_dir)
    held = sorted(entry.name for entry in output_dir.iterdir()) if output_dir.is_dir() else []
    if held and args.resume is None and not args.overwrite:
        shown = ", ".join(held[:3]) + (f" and {len(held) - 3} more" if len(held) > 3 else "")
        raise UsageError(f"--output-dir {output_dir} is not empty (it holds {shown}); continue its run with --resume "
                         "latest, start afresh with --overwrite (removes its log and checkpoints), or name a new "
                         "folder")


def _diverged_hint(args: argparse.Namespace, err: TrainingDivergedError) -> str:
    """How to train again from the command line: a lower lr in a recipe file, the finite weights."""
    model = args.model or "NAME"
    start = f" --model {model} --checkpoint {err.checkpoint}" if err.checkpoint is not None else ""
    return (f"; e.g. copy the recipe to a .json file with a smaller \"lr\", then train --recipe FILE "
            f"--output-dir NEW_FOLDER{start}")


def _last_checkpoint_note(checkpoint: Path | None) -> str:
    """``last checkpoint: PATH`` when one exists, else what was written."""
    if checkpoint is None or not Path(checkpoint).is_file():
        return "no checkpoint written"
    return f"last checkpoint: {checkpoint}"


def run(args: argparse.Namespace, profile: ToolProfile) -> int:
    """Build the model, its recipe and objective, then train (resuming with ``--resume``)."""
    from ..engine import train
    from ..engine.objective import objective_for

    _check_destination(args)
    if int(os.environ.get("RANK", "0")) == 0:
        print(_plan_line(args, profile), flush=True)  # before the data and the model, which take a while
    dataset = training_dataset(args)
    model = _model(args, profile)
    augmentation = training_augmentation_for(args, contract_of(model))
    config = _config(args, model)
    try:
        objective = objective_for(model, preset=args.loss)
    except ValueError as err:
        raise UsageError(str(err)) from None
    transform = _pad_small_samples(args, model, augmentation)
    if args.overwrite and int(os.environ.get("RANK", "0")) == 0:  # only now: every input has been checked
        removed = remove_run(args.output_dir)
        if removed:
            print(f"--overwrite: removed {', '.join(removed)} of the earlier run in {args.output_dir}")
    try:
        result = train(model, objective, dataset, config, resume=args.resume, transform=transform,
                       overwrite=args.overwrite)  # the other processes of a torchrun job wait for the removal
    except TrainingDivergedError as err:
        raise UsageError(f"{err}{_diverged_hint(args, err)}") from None
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained to step {result.step} (epoch {result.epoch}); {_last_checkpoint_note(result.checkpoint)}; "
              f"log: {Path(args.output_dir) / 'log.jsonl'}")
    return 0


def _plan_line(args: argparse.Namespace, profile: ToolProfile) -> str:
    """What the run trains, on what and where, said before anything slow (the trainer then says the
    steps, and where it resumes)."""
    model = args.model or profile.train_model or args.checkpoint
    model = profile.model_aliases.get(model, model)
    data = dataset_name(args)
    if args.dataset == "synthetic":
        (height, width), (low, high) = args.synthetic_size, args.synthetic_disparity
        data += f" ({args.num_samples} scenes of {height}x{width}, disparities {low:g}-{high:g} px, seed {args.seed})"
    elif args.root:
        data += f" from {args.root}"
    start = f" from {args.checkpoint}" if args.checkpoint and args.model else ""
    device = "auto (CUDA when available)" if args.device == "auto" else args.device
    return (f"{profile.prog} train: model {model}{start}; data: {data}; device: {device}; log and checkpoints "
            f"in {args.output_dir}" + ("; resuming: " + args.resume if args.resume else ""))


def _pad_small_samples(args: argparse.Namespace, model: nn.Module, augmentation: Callable | None) -> Callable:
    """The augmentation followed by padding to the model's minimum input (padding is invalid ground
    truth, so the loss ignores it); says so when the configured scenes or crops are that small."""
    from ..data.transforms import Compose, PadTo

    min_h, min_w = min_input_size(model)
    sizes = [tuple(args.train_crop)] if args.train_crop else []
    if args.dataset == "synthetic":
        sizes.append(tuple(args.synthetic_size))
    small = [size for size in sizes if size[0] < min_h or size[1] < min_w]
    if small and int(os.environ.get("RANK", "0")) == 0:
        print(f"note: training samples of {small[0][0]}x{small[0][1]} are smaller than the model's minimum input "
              f"{min_h}x{min_w}; they are padded and the padding is left out of the loss")
    return Compose([*([augmentation] if augmentation is not None else []), PadTo(min_h, min_w)])
