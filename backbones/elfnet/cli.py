"""The ``elfnet`` command: predict, evaluate, demo and train ELFNet.

    elfnet predict LEFT RIGHT -o OUT          # two files, two folders or two quoted glob patterns
    elfnet evaluate --dataset motorcycle -o eval/
    elfnet demo                               # the bundled Motorcycle pair, one picture and a table
    elfnet train --dataset synthetic --output-dir runs/try --max-steps 10

Without ``--checkpoint`` the commands run the project's default model (ELFNet-lite trained on
synthetic scenes, ``backbones/elfnet/default/``); ``--reference-seed 0`` gives the deterministic,
untrained reference weights; ``--checkpoint`` takes an official ELFNet checkpoint
(``elfnet_pretrain.tar``), a model file of this project or one written by ``elfnet train``.

Errors in what the user gave (missing or unreadable files, mismatched pairs, folders that cannot be
written, bad options, runs that would not fit in memory, models that produce NaN) print one line each,
prefixed ``elfnet <command>: error:``, and exit with 2; Ctrl-C exits with 130 after one line.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from evidential_fusion.baselines import sgbm_disparity
from evidential_fusion.calibration import set_calibration_enabled
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.compose import (
    CHECKPOINTING_CHOICES,
    EvidentialFusion,
    NonFiniteOutputError,
    set_gradient_checkpointing,
)
from evidential_fusion.data.errors import DataFormatError
from evidential_fusion.data.optional import MissingOptionalDependencyError
from evidential_fusion.data.resize import centre_crop, rescale_sample
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.engine.evaluate import (
    FUSED,
    TABLE_COLUMNS,
    EvaluationConfig,
    Evaluator,
    NoGroundTruthError,
    Prediction,
    evaluate,
    predictions_from_output,
)
from evidential_fusion.engine.memory import MemoryBudgetError, check_inference_memory
from evidential_fusion.engine.predict import (
    UNCERTAINTY_KINDS,
    Log,
    PredictionInputError,
    check_output_dir,
    destination_problems,
    encode_png,
    predict_files,
    resolve_device,
    small_input_note,
    write_files_atomically,
)
from evidential_fusion.registry import BackboneRegistryError
from evidential_fusion.validation import StereoInputError
from evidential_fusion.zoo import is_callable_spec

from .preprocess import normalize_images

MAX_DISPARITY = 192
DEMO_SCALE = 0.5  # Motorcycle's disparities (7-60 px at 500x741) then fit the default model's 48-px range
LABELS = {"pcwnet": "local (pcwnet)", "sttr": "global (sttr)", FUSED: "fused (ELFNet)", "sgbm": "OpenCV SGBM"}
DEMO_KEYS = ("epe", "bad_1", "d1", "aleatoric/ause", "epistemic/ause", "aleatoric/aurg", "epistemic/aurg",
             "aleatoric/pearson", "epistemic/pearson")
DEMO_COLUMNS = tuple(column for column in TABLE_COLUMNS if column.key in DEMO_KEYS)
DATASETS = ("motorcycle", "synthetic", "sceneflow", "kitti2012", "kitti2015", "middlebury", "eth3d")
DEFAULT_MODEL_NOTICE = (
    "weights: the project's default ELFNet-lite, trained on {trained_on} (backbones/elfnet/default/MODEL_CARD.md); "
    "a reduced model trained on a CPU, not the paper's. Use --checkpoint elfnet_pretrain.tar for the official one."
)
REFERENCE_WEIGHTS_NOTICE = (
    "weights: deterministic reference weights (seed {seed}), NOT trained. They reproduce the official code "
    "numerically, so the numbers below check the pipeline, not ELFNet's accuracy; pass --checkpoint "
    "elfnet_pretrain.tar (the official Scene Flow model) or a checkpoint of `elfnet train` for real results."
)


class UsageError(ValueError):
    """A problem with what the user asked for; printed as one line, exit status 2."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (problem, then where to read more), exit 2."""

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


# ----------------------------------------------------------------------------- model and preprocessing
def elfnet_preprocess(images: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB → ELFNet input (the official normalisation, bit for bit)."""
    return normalize_images(np.ascontiguousarray(images))


def _register_branches() -> None:
    """Import the two branch packages so that their backbones are registered (without relying on the
    installed entry points)."""
    for module in ("backbones.pcwnet", "backbones.sttr"):
        importlib.import_module(module)


def build_model(checkpoint: str | None, reference_seed: int | None = None, log: Log | None = print,
                model: str | None = None, raw_uncertainty: bool = False) -> nn.Module:
    """The model to run (see :func:`_build_model`), with its calibration switched off for
    ``raw_uncertainty``."""
    built = _build_model(checkpoint, reference_seed, log, model)
    if raw_uncertainty and set_calibration_enabled(built, False) and log is not None:
        log("calibration: off (--raw-uncertainty), the raw predictive intervals are reported")
    return built


def _build_model(checkpoint: str | None, reference_seed: int | None, log: Log | None,
                 model: str | None) -> nn.Module:
    """The model to run. ``model`` (``--model``): a zoo name (``NAME`` or ``NAME.TAG``), a model file or
    ``package.module:function``, with ``checkpoint`` loaded into it when given. Without ``model``, an
    ELFNet: ``checkpoint`` (an official ``.tar``/``.pth``, a model file of this project or an ``elfnet
    train`` checkpoint), else the reference weights of ``reference_seed`` when given, else the shipped
    default model (:data:`~.pretrained.DEFAULT_MODEL`)."""
    from .model import build_elfnet
    from .pretrained import DEFAULT_MODEL, load_any, load_model

    _register_branches()
    started = time.perf_counter()
    if checkpoint is not None and reference_seed is not None:
        raise UsageError("give either --checkpoint or --reference-seed, not both")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise UsageError(f"checkpoint file not found: {checkpoint}")
    if model is not None:
        if reference_seed is not None:
            raise UsageError("--reference-seed is for ELFNet; with --model use the tag elfnet.reference_seed0")
        built = _model_from_spec(model, checkpoint)
        if log is not None:
            log(f"model: {model}" + (f", weights: {checkpoint}" if checkpoint else "")
                + f" (ready in {time.perf_counter() - started:.1f} s)")
        return built
    if checkpoint is not None:
        model = load_any(checkpoint)
        note = f"weights: {checkpoint}"
    elif reference_seed is not None:
        model = build_elfnet(reference_seed=reference_seed)
        note = REFERENCE_WEIGHTS_NOTICE.format(seed=reference_seed)
    else:
        model, metadata = load_model(DEFAULT_MODEL)
        note = DEFAULT_MODEL_NOTICE.format(trained_on=metadata.get("trained_on", "synthetic scenes"))
    if log is not None:
        log(f"{note} (model ready in {time.perf_counter() - started:.1f} s)")
    return model


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` → (H, W)."""
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW (e.g. 256x512), got {text!r}") from None
    if height < 1 or width < 1:
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return height, width


class PreparedDataset:
    """A dataset view with the CLI's ``--scale``/``--crop``/``--limit`` applied to each item."""

    def __init__(self, dataset: Any, scale: float = 1.0, crop: tuple[int, int] | None = None,
                 limit: int | None = None) -> None:
        self.dataset, self.scale, self.crop = dataset, scale, crop
        self.length = len(dataset) if limit is None else min(limit, len(dataset))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> StereoSample:
        if not 0 <= index < self.length:
            raise IndexError(index)
        sample = rescale_sample(self.dataset[index], self.scale)
        return sample if self.crop is None else centre_crop(sample, self.crop)


def _model_from_spec(spec: str, checkpoint: str | None) -> nn.Module:
    """``--model SPEC [--checkpoint FILE]`` → the model (eval mode)."""
    from evidential_fusion.zoo import ModelZooError, resolve_model, split_name
    from evidential_fusion.zoo import create_model as zoo_create

    try:
        if checkpoint is None:
            model = resolve_model(spec)
        elif Path(spec).is_file():
            raise UsageError("a model file carries its weights; give it as --model alone, without --checkpoint")
        elif is_callable_spec(spec):
            from evidential_fusion.model_file import load_weights_file

            model = load_weights_file(resolve_model(spec), checkpoint)
        else:
            model = zoo_create(split_name(spec)[0], checkpoint_path=checkpoint)
    except ModelZooError as err:
        raise UsageError(str(err)) from None
    if not isinstance(model, EvidentialFusion):  # a single branch: the tool runs it as a one-branch fusion
        name = getattr(model, "model_name", "branch")
        name = name if name.isidentifier() else "branch"
        model = EvidentialFusion({name: model}, calibration=getattr(model, "composition_calibration", None))
    return model.eval()


# ----------------------------------------------------------------------------- datasets
def open_dataset(args: argparse.Namespace) -> Any:
    """The dataset ``--dataset`` names (with ``--root``, ``--split``...), before ``--scale``/``--crop``."""
    try:
        return _open_dataset(args)
    except ValueError as err:  # a bad split, resolution or size
        raise UsageError(str(err)) from None


def _open_dataset(args: argparse.Namespace) -> Any:
    name = args.dataset
    if name == "motorcycle":
        from evidential_fusion.data import load_sample

        return [load_sample("motorcycle")]
    if name == "synthetic":
        from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset

        height, width = args.synthetic_size
        low, high = args.synthetic_disparity
        try:
            config = SyntheticSceneConfig(height=height, width=width, disparity_range=(low, high))
        except ValueError as err:
            raise UsageError(str(err)) from None
        return SyntheticStereoDataset(args.num_samples, config, seed=args.seed)
    if args.root is None:
        raise UsageError(f"--dataset {name} needs --root, the folder the dataset was unpacked into")
    from evidential_fusion import data

    if name == "sceneflow":
        return data.SceneFlowDataset(args.root, pass_name=args.sceneflow_pass, split=args.split or "test")
    if name in ("kitti2012", "kitti2015"):
        return data.KittiDataset(args.root, year=int(name[-4:]), split=args.split or "train")
    if name == "middlebury":
        return data.Middlebury2014Dataset(args.root, split=args.split or "training", resolution=args.resolution)
    return data.Eth3dDataset(args.root, split=args.split or "train")


def _dataset_name(args: argparse.Namespace) -> str:
    parts = [args.dataset]
    if getattr(args, "scale", 1.0) != 1.0:
        parts.append(f"scale {args.scale:g}")
    if getattr(args, "crop", None):
        parts.append(f"centre crop {args.crop[0]}x{args.crop[1]}")
    return parts[0] if len(parts) == 1 else f"{parts[0]} ({', '.join(parts[1:])})"


# ----------------------------------------------------------------------------- commands
def _device(spec: str) -> torch.device:
    try:
        return resolve_device(spec)
    except ValueError as err:
        raise UsageError(str(err)) from None


def run_predict(args: argparse.Namespace) -> int:
    predict_files(lambda: build_model(args.checkpoint, args.reference_seed, model=args.model,
                                      raw_uncertainty=args.raw_uncertainty), args.left,
                  args.right, args.output,
                  batch_size=args.batch_size, device=args.device, preprocess=elfnet_preprocess,
                  max_uncertainty=args.max_uncertainty, uncertainty_kind=args.uncertainty,
                  max_disparity=args.max_disparity_color, scale=args.scale, interval=args.interval,
                  memory_check=not args.no_memory_check)
    return 0


def _evaluation_config(args: argparse.Namespace) -> EvaluationConfig:
    return EvaluationConfig(max_disparity=args.max_disp, exclude_occluded=args.exclude_occluded,
                            pooled_sparsification=not args.no_pooled_sparsification,
                            ground_truth_to_model=args.ground_truth_to_model, batch_size=args.batch_size)


def run_evaluate(args: argparse.Namespace) -> int:
    device = _device(args.device)
    check_output_dir(args.output)
    dataset = PreparedDataset(open_dataset(args), args.scale, args.crop, args.limit)
    if len(dataset) == 0:
        raise UsageError(f"dataset {args.dataset} holds no sample")
    model = build_model(args.checkpoint, args.reference_seed, model=args.model,
                                      raw_uncertainty=args.raw_uncertainty)
    scale = args.scale
    references = {"sgbm": lambda s: sgbm_disparity(s.left, s.right, MAX_DISPARITY * scale)} if args.sgbm else None
    result = evaluate(model, dataset, _evaluation_config(args), preprocess=elfnet_preprocess, device=device,
                      labels=LABELS, dataset_name=_dataset_name(args), extra_outputs=references,
                      memory_check=not args.no_memory_check)
    files = result.write(args.output, plots=not args.no_plots, backend=args.plot_backend)
    print(result.table())
    print("wrote " + ", ".join(str(p) for p in files.values()))
    return 0


def demo_sample(scale: float, crop: tuple[int, int] | None) -> StereoSample:
    from evidential_fusion.data import load_sample

    sample = rescale_sample(load_sample("motorcycle"), scale)
    return sample if crop is None else centre_crop(sample, crop)


def demo_picture(sample: StereoSample, output: Any, min_tile_width: int = 360) -> np.ndarray:
    """Left image, fused disparity, ground truth, error, aleatoric and epistemic maps in one panel
    (small samples are shown enlarged, so that the titles stay readable)."""
    from evidential_fusion.viz import uncertainty_panel

    fused = output.fused.float()
    zoom = max(1, math.ceil(min_tile_width / sample.width))
    left = cv2.resize(sample.left, (sample.width * zoom, sample.height * zoom), interpolation=cv2.INTER_NEAREST)
    return uncertainty_panel(left, fused.delta[0].cpu(), target=sample.disparity, valid=sample.valid,
                             aleatoric=fused.aleatoric[0].cpu(), epistemic=fused.epistemic[0].cpu(), columns=3)


def run_demo(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    device = _device(args.device)
    picture_path = Path(args.output)
    if picture_path.suffix.lower() != ".png":
        raise UsageError(f"the demo writes a PNG picture; --output must end in .png, got {args.output}")
    check_output_dir(picture_path.parent)
    problems = destination_problems([picture_path])
    if problems:
        raise UsageError(problems[0])
    height, width = max(1, round(500 * args.scale)), max(1, round(741 * args.scale))
    model = build_model(args.checkpoint, args.reference_seed, model=args.model,
                                      raw_uncertainty=args.raw_uncertainty).to(device).eval()
    if not args.no_memory_check:
        check_inference_memory(model, height, width, device=device, what=f"the demo pair at --scale {args.scale:g}",
                               current_scale=args.scale)
    sample = demo_sample(args.scale, args.crop)
    resized = f" (--scale {args.scale:g}" + (f", --crop {args.crop[0]}x{args.crop[1]}" if args.crop else "") + ")" \
        if args.scale != 1.0 or args.crop else ""
    print(f"ELFNet demo on Middlebury 2014 Motorcycle (500x741, bundled with scikit-image), run at "
          f"{sample.height}x{sample.width}{resized}")
    note = small_input_note(model, sample.height, sample.width)
    if note:
        print(note)
    run = evaluate_demo(model, sample, device, sgbm_max_disparity=MAX_DISPARITY * args.scale)
    write_files_atomically({picture_path: encode_png(demo_picture(sample, run.output))})
    print(run.result.table(DEMO_COLUMNS))
    print(f"ELFNet forward {run.model_seconds:.1f} s, SGBM {run.sgbm_seconds:.2f} s on {device}; picture: "
          f"{picture_path}; total {time.perf_counter() - started:.1f} s")
    return 0


@dataclass
class DemoRun:
    """What the demo computed: the metrics (``result.summary[name]["pooled"]``), the model output."""

    result: Any
    output: Any
    model_seconds: float
    sgbm_seconds: float


def evaluate_demo(model: EvidentialFusion, sample: StereoSample, device: torch.device,
                  sgbm_max_disparity: float = MAX_DISPARITY) -> DemoRun:
    """Run ``model`` and OpenCV SGBM on ``sample`` and score both branches, the fusion and SGBM."""
    evaluator = Evaluator(EvaluationConfig(max_disparity=MAX_DISPARITY), LABELS)
    truth = evaluator.ground_truth([sample], ["Motorcycle"])
    inputs = [elfnet_preprocess(image[None]).to(device) for image in (sample.left, sample.right)]
    model_started = time.perf_counter()
    with torch.inference_mode():
        output = model(*inputs)
    model_seconds = time.perf_counter() - model_started
    evaluator.update(truth, predictions_from_output(output), model_seconds)
    sgbm_started = time.perf_counter()
    sgbm = sgbm_disparity(sample.left, sample.right, sgbm_max_disparity)
    sgbm_seconds = time.perf_counter() - sgbm_started
    evaluator.update(truth, {"sgbm": Prediction(torch.from_numpy(sgbm)[None])})
    return DemoRun(evaluator.compute("Motorcycle"), output, model_seconds, sgbm_seconds)


def _train_dataset(args: argparse.Namespace) -> tuple[Any, Callable | None]:
    from evidential_fusion.data import kitti_training_augmentation, sceneflow_training_augmentation

    if args.dataset == "motorcycle":
        raise UsageError("--dataset motorcycle is a single evaluation pair; train on synthetic, sceneflow, kitti...")
    if args.dataset == "synthetic":
        args.split = None
    elif args.split is None:
        args.split = {"sceneflow": "train", "middlebury": "training"}.get(args.dataset, "train")
    dataset = open_dataset(args)
    crop = tuple(args.train_crop) if args.train_crop else None
    if args.dataset.startswith("kitti"):
        augmentation = kitti_training_augmentation(crop or (256, 512))
    else:  # the synthetic scenes keep their full frame unless --train-crop is given
        augmentation = sceneflow_training_augmentation(crop or (None if args.dataset == "synthetic" else (360, 640)))
    return dataset, augmentation


def build_objective(preset: str) -> Any:
    """The ELFNet loss ``preset`` in the trainer's ``(output, batch)`` form."""
    from evidential_fusion.engine import BatchObjective

    from .objective import ELFNetLoss

    return BatchObjective(ELFNetLoss.preset(preset))


def run_train(args: argparse.Namespace) -> int:
    from evidential_fusion.engine import TrainConfig, load_recipe, train
    from evidential_fusion.engine.objective import objective_for

    overrides: dict[str, Any] = {"output_dir": args.output_dir, "seed": args.seed, "bf16": args.bf16,
                                 "device": None if args.device == "auto" else str(_device(args.device)),
                                 "num_workers": args.num_workers}
    for key in ("epochs", "max_steps", "batch_size", "grad_accum_steps", "checkpoint_every", "log_every"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    recipe = args.recipe or {"elfnet": "elfnet", "lite": "elfnet_lite"}.get(args.model)
    try:
        config = load_recipe(recipe, **overrides) if recipe else TrainConfig(**overrides)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.resume not in (None, "latest") and not Path(args.resume).is_file():
        raise UsageError(f"training checkpoint to resume from not found: {args.resume}")
    output_dir = Path(args.output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise UsageError(f"--output-dir {output_dir} exists and is not a folder; name a folder (created if missing)")
    check_output_dir(output_dir)
    dataset, augmentation = _train_dataset(args)
    objective = None
    if args.model not in ("elfnet", "lite"):
        if args.from_reference:
            raise UsageError("--from-reference is for ELFNet; with --model give a tag with weights instead")
        model = build_model(args.checkpoint, model=args.model, log=None).train()
        objective = objective_for(model)
    elif args.model == "lite":
        if args.checkpoint or args.from_reference:
            raise UsageError("--model lite starts from PSMNet's trunk; --checkpoint/--from-reference are for "
                             "the full ELFNet (resume a lite run with --resume)")
        model = build_untrained_lite(args.seed, args.psmnet_trunk)
    elif args.checkpoint:
        model = build_model(args.checkpoint)
    elif args.from_reference:
        model = build_model(None, 0 if args.reference_seed is None else args.reference_seed)
    else:
        model = build_untrained_model(args.seed)
    if getattr(model, "calibration", None) is not None:  # training invalidates a post-hoc calibration
        model.calibration = None
    set_gradient_checkpointing(model, args.gradient_checkpointing)
    augmentation = _pad_small_training_samples(args, model, augmentation)
    objective = objective or build_objective(args.loss)
    result = train(model, objective, dataset, config, resume=args.resume, transform=augmentation)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained to step {result.step} (epoch {result.epoch}); last checkpoint: {result.checkpoint}; "
              f"log: {Path(args.output_dir) / 'log.jsonl'}")
    return 0


def _pad_small_training_samples(args: argparse.Namespace, model: nn.Module, augmentation: Callable | None) -> Callable:
    """The augmentation followed by padding to the model's minimum input (padding is invalid ground
    truth, so the loss ignores it); says so when the configured scenes or crops are that small."""
    from evidential_fusion.data.transforms import Compose, PadTo

    min_h, min_w = getattr(model, "min_input_size", (1, 1))
    sizes = [tuple(args.train_crop)] if args.train_crop else []
    if args.dataset == "synthetic":
        sizes.append(tuple(args.synthetic_size))
    small = [size for size in sizes if size[0] < min_h or size[1] < min_w]
    if small and int(os.environ.get("RANK", "0")) == 0:
        print(f"note: training samples of {small[0][0]}x{small[0][1]} are smaller than the model's minimum input "
              f"{min_h}x{min_w}; they are padded and the padding is left out of the loss")
    return Compose([*([augmentation] if augmentation is not None else []), PadTo(min_h, min_w)])


def build_untrained_model(seed: int) -> EvidentialFusion:
    """ELFNet with the branches' own initialisation, drawn from ``seed``."""
    from .model import build_elfnet

    _register_branches()
    torch.manual_seed(seed)
    return build_elfnet()


def build_untrained_lite(seed: int, psmnet_trunk: str | None) -> EvidentialFusion:
    """ELFNet-lite drawn from ``seed``, its PCWNet trunk loaded from PSMNet's KITTI 2015 weights
    (``psmnet_trunk``, or the verified copy the PSMNet fetch step keeps in its cache)."""
    from backbones.psmnet.weights import WeightsUnavailableError, fetch_kitti2015_weights

    from .lite import build_elfnet_lite, load_psmnet_trunk

    _register_branches()
    torch.manual_seed(seed)
    model = build_elfnet_lite()
    if psmnet_trunk is None:
        try:
            psmnet_trunk = str(fetch_kitti2015_weights())
        except WeightsUnavailableError as err:
            raise UsageError(f"{err} (or pass --psmnet-trunk pretrained_model_KITTI2015.tar)") from None
    elif not Path(psmnet_trunk).is_file():
        raise UsageError(f"PSMNet checkpoint not found: {psmnet_trunk}")
    load_psmnet_trunk(model, psmnet_trunk)
    return model


# ----------------------------------------------------------------------------- parser
def _add_model_options(parser: argparse.ArgumentParser, model_option: bool = True) -> None:
    group = parser.add_argument_group("model")
    if model_option:
        group.add_argument("--model", metavar="NAME[.TAG]|FILE|MODULE:FUNCTION", default=None,
                           help="any model instead of ELFNet: a zoo name (e.g. psmnet.kitti2015, "
                           "elfnet_lite.synthetic), a model file, or an importable function returning a composition")
    group.add_argument("--checkpoint", help="official ELFNet checkpoint (.tar/.pth) or one of `elfnet train`")
    group.add_argument("--reference-seed", type=int, default=None,
                       help="instead of the default model: the deterministic (untrained) reference weights "
                       "of this seed")
    group.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:N")
    if model_option:
        group.add_argument("--raw-uncertainty", action="store_true",
                           help="ignore the model's post-hoc calibration: report the raw predictive intervals, "
                           "coverage and NLL (disparities, variances and rankings are the same either way)")
    group.add_argument("--no-memory-check", action="store_true",
                       help="run even when the estimated peak memory exceeds the free memory")


def _add_dataset_options(parser: argparse.ArgumentParser, default: str | None) -> None:
    group = parser.add_argument_group("data")
    group.add_argument("--dataset", choices=DATASETS, default=default, required=default is None)
    group.add_argument("--root", help="dataset folder (all but motorcycle and synthetic)")
    group.add_argument("--split", help="dataset split (default: test for sceneflow, train/training otherwise)")
    group.add_argument("--sceneflow-pass", default="final", choices=("clean", "final"))
    group.add_argument("--resolution", default="Q", choices=("Q", "H", "F"), help="Middlebury 2014 resolution")
    group.add_argument("--num-samples", type=positive_int, default=8, help="synthetic: number of scenes")
    group.add_argument("--synthetic-size", type=parse_size, default=(256, 512), metavar="HxW")
    group.add_argument("--synthetic-disparity", type=float, nargs=2, default=(1.0, 64.0), metavar=("LOW", "HIGH"),
                       help="synthetic: range of the scenes' disparities in pixels")
    group.add_argument("--seed", type=int, default=0)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog="elfnet", description="ELFNet stereo matching with trustworthy "
                                     "uncertainty: predict, evaluate, demo and train.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="examples:\n" + "\n".join(__doc__.splitlines()[2:7]) + "\n\n"
                                     "Without --checkpoint the commands run the project's default model "
                                     "(ELFNet-lite trained on synthetic scenes); --reference-seed 0 gives the "
                                     "untrained reference weights.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="{predict,evaluate,demo,train,calibrate}")

    _add_predict_command(commands)
    _add_evaluate_command(commands)
    _add_demo_command(commands)
    _add_train_command(commands)
    _add_calibrate_command(commands)
    return parser


def _add_calibrate_command(commands: Any) -> None:
    """The ``calibrate`` sub-command: fit a model file's post-hoc calibration on held-out synthetic scenes."""
    from .calibrate import add_arguments

    add_arguments(commands.add_parser("calibrate", help="fit the post-hoc calibration of a model file on held-out "
                                      "synthetic scenes and store it in the file (weights unchanged)"))


def run_calibrate(args: argparse.Namespace) -> int:
    from .calibrate import run

    return run(args, command="elfnet calibrate " + " ".join(sys.argv[2:]))


def _add_predict_command(commands: Any) -> None:
    """The ``predict`` sub-command and its options."""
    predict = commands.add_parser("predict", help="disparity and uncertainty maps of stereo pairs")
    predict.add_argument("left", help="left image, folder of left images, or quoted glob pattern")
    predict.add_argument("right", help="right image, folder or pattern (folders pair files by name)")
    predict.add_argument("-o", "--output", required=True, help="output folder (created if missing)")
    predict.add_argument("--batch-size", type=positive_int, default=1, help="pairs of one size per forward pass")
    predict.add_argument("--scale", type=positive_float, default=1.0,
                         help="run the model on each pair resized by this factor (outputs at the input size)")
    predict.add_argument("--max-uncertainty", type=float, default=None, metavar="PX2",  # checked with the inputs
                         help="confidence filter: pixels whose uncertainty is above this are marked invalid")
    predict.add_argument("--uncertainty", choices=UNCERTAINTY_KINDS, default="variance",
                         help="uncertainty the filter uses (variance = aleatoric + epistemic)")
    predict.add_argument("--interval", type=float, default=None, metavar="LEVEL",  # checked with the inputs
                         help="also write the bounds of the central predictive interval of this probability "
                         "(e.g. 0.9), calibrated when the model carries a calibration")
    predict.add_argument("--max-disparity-color", type=float, default=None, metavar="PX",
                         help="top of the disparity colour scale (default: each map's maximum)")
    _add_model_options(predict)


def _add_evaluate_command(commands: Any) -> None:
    """The ``evaluate`` sub-command and its options."""
    evaluate_cmd = commands.add_parser("evaluate", help="metrics table, JSON, Markdown and plots on a dataset")
    _add_dataset_options(evaluate_cmd, default="motorcycle")
    evaluate_cmd.add_argument("-o", "--output", default="elfnet_eval", help="output folder")
    evaluate_cmd.add_argument("--limit", type=positive_int, default=None, help="only the first N samples")
    evaluate_cmd.add_argument("--scale", type=positive_float, default=1.0, help="resize every sample by this factor")
    evaluate_cmd.add_argument("--crop", type=parse_size, default=None, metavar="HxW", help="centre crop")
    evaluate_cmd.add_argument("--batch-size", type=positive_int, default=1)
    evaluate_cmd.add_argument("--max-disp", type=positive_float, default=MAX_DISPARITY, help="score only d < this")
    evaluate_cmd.add_argument("--exclude-occluded", action="store_true", help="do not score occluded pixels")
    evaluate_cmd.add_argument("--ground-truth-to-model", action="store_true",
                              help="pass the ground truth to the model, as the official evaluation does")
    evaluate_cmd.add_argument("--no-pooled-sparsification", action="store_true",
                              help="skip pooled AUSE/AURG (they keep every pixel in memory)")
    evaluate_cmd.add_argument("--sgbm", action="store_true", help="also score OpenCV SGBM as a reference")
    evaluate_cmd.add_argument("--no-plots", action="store_true")
    evaluate_cmd.add_argument("--plot-backend", choices=("auto", "matplotlib", "opencv"), default="auto")
    _add_model_options(evaluate_cmd)


def _add_demo_command(commands: Any) -> None:
    """The ``demo`` sub-command and its options."""
    demo = commands.add_parser("demo", help="run on the bundled Motorcycle pair: one picture and a table")
    demo.add_argument("-o", "--output", default="out/demo.png", help="picture to write (.png)")
    demo.add_argument("--scale", type=positive_float, default=DEMO_SCALE,
                      help=f"resize the 500x741 pair by this factor first (default {DEMO_SCALE}: 250x370, the "
                      "scale the default model was trained for)")
    demo.add_argument("--crop", type=parse_size, default=None, metavar="HxW", help="centre crop after scaling")
    _add_model_options(demo)


def _add_train_command(commands: Any) -> None:
    """The ``train`` sub-command and its options."""
    train_cmd = commands.add_parser("train", help="train ELFNet (the official recipe; torchrun for several processes)")
    _add_dataset_options(train_cmd, default=None)
    train_cmd.add_argument("--output-dir", required=True, help="log.jsonl and checkpoints/ go here")
    train_cmd.add_argument("--recipe", default=None,
                           help="training recipe: a registered name or a .json file; default: elfnet for ELFNet, "
                           "elfnet_lite for lite, the engine's defaults (one parameter group) for other models")
    train_cmd.add_argument("--loss", default="official_pretrain", choices=("official", "official_pretrain", "paper"),
                           help="loss preset (official_pretrain: the official terms with weight_reg 0.5)")
    train_cmd.add_argument("--epochs", type=positive_int)
    train_cmd.add_argument("--max-steps", type=positive_int)
    train_cmd.add_argument("--batch-size", type=positive_int)
    train_cmd.add_argument("--grad-accum-steps", type=positive_int)
    train_cmd.add_argument("--checkpoint-every", type=positive_int)
    train_cmd.add_argument("--log-every", type=positive_int)
    train_cmd.add_argument("--train-crop", type=positive_int, nargs=2, metavar=("H", "W"),
                           help="random crop of the augmentation (default 360 640; KITTI 256 512; synthetic: none)")
    train_cmd.add_argument("--bf16", action="store_true", help="bf16 autocast")
    train_cmd.add_argument("--num-workers", type=non_negative_int, default=0)
    train_cmd.add_argument("--resume", help="a training checkpoint, or 'latest' in --output-dir")
    train_cmd.add_argument("--from-reference", action="store_true",
                           help="start from the reference weights instead of the branches' initialisation")
    train_cmd.add_argument("--model", default="elfnet", metavar="elfnet|lite|NAME[.TAG]|FILE|MODULE:FUNCTION",
                           help="elfnet: the official configuration; lite: the reduced ELFNet-lite "
                           "(backbones/elfnet/lite.py), its PCWNet trunk from PSMNet's KITTI 2015 weights; "
                           "anything else: that model, trained with its declared objective or the generic "
                           "evidential one (EvidentialLoss on every branch and the fused output)")
    train_cmd.add_argument("--gradient-checkpointing", choices=CHECKPOINTING_CHOICES, default="default",
                           help="recompute activations in backward: default (STTR only, as the official "
                           "code), all (lowest memory, slower), none (fastest, most memory)")
    train_cmd.add_argument("--psmnet-trunk", metavar="TAR",
                           help="--model lite: PSMNet checkpoint for the trunk (default: the fetch step's cache)")
    _add_model_options(train_cmd, model_option=False)


_COMMANDS = {"predict": run_predict, "evaluate": run_evaluate, "demo": run_demo, "train": run_train,
             "calibrate": run_calibrate}
_USER_ERRORS = (UsageError, CheckpointError, FileNotFoundError, DataFormatError, MissingOptionalDependencyError,
                NotADirectoryError, PermissionError, MemoryBudgetError, NonFiniteOutputError, NoGroundTruthError,
                StereoInputError, BackboneRegistryError)


def _report(command: str, lines: Sequence[str]) -> None:
    for line in lines:
        print(f"elfnet {command}: error: {' '.join(str(line).split())}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``elfnet`` command; returns the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    try:
        return _COMMANDS[args.command](args)
    except PredictionInputError as err:
        _report(args.command, err.problems)
    except _USER_ERRORS as err:
        _report(args.command, [str(err)])
    except KeyboardInterrupt:
        print(f"elfnet {args.command}: interrupted{_interrupted_detail(args)}", file=sys.stderr)
        return 130
    return 2


def _interrupted_detail(args: argparse.Namespace) -> str:
    """What an interrupted command left: for ``train``, the checkpoint to resume from."""
    if args.command != "train":
        return "; files already written are complete, nothing else was written"
    from evidential_fusion.engine import latest_checkpoint

    last = latest_checkpoint(args.output_dir) if Path(args.output_dir).is_dir() else None
    if last is None:
        return "; no checkpoint was written yet"
    return f"; last checkpoint written: {last} (continue with --resume latest)"


if __name__ == "__main__":
    sys.exit(main())
