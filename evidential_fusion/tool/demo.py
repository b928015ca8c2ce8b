"""``demo``: the model and OpenCV SGBM on the bundled Middlebury 2014 Motorcycle pair, one picture
(left image, disparity, ground truth, error, aleatoric and epistemic maps) and one table.

The pair runs at the largest of :data:`DEMO_SCALES` at which its largest true disparity fits the range
the model's weights were trained for (its input contract's ``max_disparity``; :func:`demo_scale`),
unless ``--scale`` says otherwise; SGBM searches :data:`~evidential_fusion.contract.SGBM_MAX_DISPARITY`
times that scale."""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..baselines import sgbm_disparity
from ..compose import EvidentialFusion
from ..contract import DEFAULT_MAX_DISPARITY, SGBM_MAX_DISPARITY, InputContract, contract_of, model_name, model_tag
from ..data.resize import centre_crop, rescale_sample
from ..data.sample import StereoSample
from ..engine.evaluate import (
    EvaluationConfig,
    Evaluator,
    Prediction,
    partial_fusion_predictions,
    predictions_from_output,
)
from ..engine.evaluation_report import TABLE_COLUMNS
from ..engine.memory import check_inference_memory
from ..engine.output_files import encode_png, write_files_atomically
from ..engine.predict import resolve_device, small_input_note
from ..engine.prediction_inputs import check_output_dir, destination_problems
from . import models
from .arguments import UsageError, add_model_options, parse_size, positive_float
from .evaluate import SGBM_LABEL
from .models import ToolProfile, output_labels
from .predict import MODEL_HELP

#: The scales the demo chooses from, largest first: full size, half, quarter.
DEMO_SCALES = (1.0, 0.5, 0.25)
DEMO_KEYS = ("epe", "bad_1", "d1", "aleatoric/ause", "epistemic/ause", "aleatoric/aurg", "epistemic/aurg",
             "aleatoric/pearson", "epistemic/pearson")
DEMO_COLUMNS = tuple(column for column in TABLE_COLUMNS if column.key in DEMO_KEYS)
FULL_SIZE = (500, 741)


def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``demo`` sub-command and its options."""
    demo = commands.add_parser("demo", help="run on the bundled Motorcycle pair: one picture and a table")
    demo.add_argument("-o", "--output", default="out/demo.png", help="picture to write (.png)")
    demo.add_argument("--scale", type=positive_float, default=None,
                      help="resize the 500x741 pair by this factor first (default: the largest of 1, 0.5, 0.25 "
                      "at which its disparities, up to 60 px, fit the range the model was trained for, its "
                      "card's max_disparity)")
    demo.add_argument("--crop", type=parse_size, default=None, metavar="HxW", help="centre crop after scaling")
    add_model_options(demo, MODEL_HELP)


def demo_sample(scale: float = 1.0, crop: tuple[int, int] | None = None,
                full: StereoSample | None = None) -> StereoSample:
    """The bundled Motorcycle pair (or ``full``, the pair already loaded) resized by ``scale``, then
    centre-cropped to ``crop`` (H, W)."""
    from ..data import load_sample

    sample = rescale_sample(load_sample("motorcycle") if full is None else full, scale)
    return sample if crop is None else centre_crop(sample, crop)


def demo_scale(contract: InputContract, largest_disparity: float) -> float:
    """The largest of :data:`DEMO_SCALES` at which a pair whose largest true disparity is
    ``largest_disparity`` (px at full size) fits below the contract's ``max_disparity`` (the range its
    weights were trained for); the smallest scale when none does.

    Example:
        >>> [demo_scale(InputContract(max_disparity=d), 59.9) for d in (200, 40, 33, 10)]
        [1.0, 0.5, 0.5, 0.25]
    """
    trained = contract.max_disparity or DEFAULT_MAX_DISPARITY
    for scale in DEMO_SCALES:
        if scale * largest_disparity < trained:
            return scale
    return DEMO_SCALES[-1]


def scale_for(model: torch.nn.Module, full: StereoSample | None = None) -> float:
    """The scale the demo runs ``model`` at without ``--scale``: :func:`demo_scale` of its input contract
    and the largest true disparity of the pair (``full``: the pair at full size, default the bundled
    Motorcycle one)."""
    from ..data import load_sample

    return demo_scale(contract_of(model), largest_disparity(load_sample("motorcycle") if full is None else full))


def largest_disparity(sample: StereoSample) -> float:
    """The largest true disparity of ``sample`` (px), over its valid ground truth (0 without any).

    Example:
        >>> image = np.zeros((2, 2, 3), np.uint8)
        >>> truth = np.array([[1.0, 9.0], [3.0, 0.0]], np.float32)
        >>> largest_disparity(StereoSample(image, image, truth, truth < 5))
        3.0
    """
    if sample.disparity is None or not sample.valid.any():
        return 0.0
    return float(sample.disparity[sample.valid].max())


def demo_heading(model_name: str | None, output_label: str, epe: float | None, height: int, width: int) -> list[str]:
    """The demo picture's title (model, shown output, its EPE, the pair and size) and its note line.

    Example:
        >>> demo_heading("my_fusion.synthetic", "fused (MyFusion)", 2.3456, 250, 370)[0]
        'my_fusion.synthetic, fused (MyFusion) output: EPE 2.346 px on Middlebury 2014 Motorcycle at 250x370'
    """
    score = "" if epe is None or not math.isfinite(epe) else f": EPE {epe:.3f} px"
    title = f"{model_name or 'model'}, {output_label} output{score} on Middlebury 2014 Motorcycle at {height}x{width}"
    note = ("EPE over the pixels with ground truth (grey: none). Uncertainties: standard deviations in px "
            "(square roots of the variances).")
    return [title, note]


def demo_picture(sample: StereoSample, output: Any, min_tile_width: int = 360, *, model_name: str | None = None,
                 output_label: str = "fused", epe: float | None = None) -> np.ndarray:
    """Left image, fused disparity, ground truth, error, aleatoric and epistemic maps in one panel,
    each with its colour bar in px, under a title naming the model, the output and its ``epe`` (small
    samples are shown enlarged, so that the titles stay readable).

    Returns:
        uint8 RGB (see :func:`~evidential_fusion.viz.uncertainty_panel`).

    Example:
        >>> from types import SimpleNamespace
        >>> from evidential_fusion import NIG
        >>> image, truth = np.zeros((20, 30, 3), np.uint8), np.full((20, 30), 5.0, np.float32)
        >>> sample = StereoSample(image, image, truth, truth > 0)
        >>> ones = torch.ones(1, 20, 30)
        >>> output = SimpleNamespace(fused=NIG(5 * ones, ones, 2 * ones, ones))
        >>> demo_picture(sample, output, model_name="toy", epe=0.0).shape[1]  # 3 tiles zoomed to 360 wide
        1104
    """
    from ..viz import uncertainty_panel

    fused = output.fused.float()
    zoom = max(1, math.ceil(min_tile_width / sample.width))
    left = cv2.resize(sample.left, (sample.width * zoom, sample.height * zoom), interpolation=cv2.INTER_NEAREST)
    return uncertainty_panel(left, fused.delta[0].cpu(), target=sample.disparity, valid=sample.valid,
                             aleatoric=fused.aleatoric[0].cpu(), epistemic=fused.epistemic[0].cpu(), columns=3,
                             output_name=output_label,
                             heading=demo_heading(model_name, output_label, epe, sample.height, sample.width))


@dataclass
class DemoRun:
    """What the demo computed: the metrics (``result.summary[name]["pooled"]``), the model output."""

    result: Any
    output: Any
    model_seconds: float
    sgbm_seconds: float


def evaluate_demo(model: EvidentialFusion, sample: StereoSample, device: torch.device,
                  sgbm_max_disparity: float = SGBM_MAX_DISPARITY, predictive_metrics: bool = True) -> DemoRun:
    """Run ``model`` and OpenCV SGBM (searching ``sgbm_max_disparity`` px) on ``sample`` and score every
    branch, the fusion and SGBM on the pixels the model's input contract scores, its images normalised
    as the contract says; ``predictive_metrics=False`` leaves out NLL, coverage, interval widths and
    the Spearman correlations (the ``demo`` command's table shows none of them)."""
    contract = contract_of(model)
    config = EvaluationConfig(max_disparity=contract.evaluation_max_disparity, predictive_metrics=predictive_metrics,
                              rank_correlations=predictive_metrics)
    evaluator = Evaluator(config, output_labels(model, sgbm=SGBM_LABEL))
    truth = evaluator.ground_truth([sample], ["Motorcycle"])
    inputs = [contract.preprocess(image[None]).to(device) for image in (sample.left, sample.right)]
    model_started = time.perf_counter()
    with torch.inference_mode():
        output = model(*inputs)
    model_seconds = time.perf_counter() - model_started
    evaluator.update(truth, predictions_from_output(output) | partial_fusion_predictions(model, output), model_seconds)
    sgbm_started = time.perf_counter()
    sgbm = sgbm_disparity(sample.left, sample.right, sgbm_max_disparity)
    sgbm_seconds = time.perf_counter() - sgbm_started
    evaluator.update(truth, {"sgbm": Prediction(torch.from_numpy(sgbm)[None])})
    return DemoRun(evaluator.compute("Motorcycle"), output, model_seconds, sgbm_seconds)


def _picture_path(output: str) -> Path:
    """``--output``, checked before any work: a PNG whose folder can be written."""
    path = Path(output)
    if path.suffix.lower() != ".png":
        raise UsageError(f"the demo writes a PNG picture; --output must end in .png, got {output}")
    check_output_dir(path.parent)
    problems = destination_problems([path])
    if problems:
        raise UsageError(problems[0])
    return path


def run(args: argparse.Namespace, profile: ToolProfile) -> int:
    """Check the destination, load the model, check memory, run, write the picture, print the table."""
    started = time.perf_counter()
    try:
        device = resolve_device(args.device)
    except ValueError as err:
        raise UsageError(str(err)) from None
    picture_path = _picture_path(args.output)
    from ..data import load_sample

    full = load_sample("motorcycle")  # before the model: a missing [sample] extra is said at once
    model = models.load_model(profile, args.model, args.checkpoint, raw_uncertainty=args.raw_uncertainty).to(device)
    scale = args.scale if args.scale is not None else scale_for(model, full)
    if not args.no_memory_check:
        height, width = (max(1, round(side * scale)) for side in FULL_SIZE)
        check_inference_memory(model, height, width, device=device, what=f"the demo pair at --scale {scale:g}",
                               current_scale=scale)
    sample = demo_sample(scale, args.crop, full)
    resized = f" (--scale {scale:g}" + (f", --crop {args.crop[0]}x{args.crop[1]}" if args.crop else "") + ")" \
        if scale != 1.0 or args.crop else ""
    name = ".".join(filter(None, (model_name(model), model_tag(model))))
    print(f"Demo of {name or 'the model'} on Middlebury 2014 Motorcycle (500x741, bundled with scikit-image), run at "
          f"{sample.height}x{sample.width}{resized}")
    note = small_input_note(model, sample.height, sample.width)
    if note:
        print(note)
    demo = evaluate_demo(model, sample, device, sgbm_max_disparity=SGBM_MAX_DISPARITY * scale,
                         predictive_metrics=False)  # compute only what the table shows
    picture = demo_picture(sample, demo.output, model_name=name or type(model).__name__,
                           output_label=demo.result.labels["fused"],
                           epe=demo.result.metric("fused", "epe"))
    write_files_atomically({picture_path: encode_png(picture)})
    print(demo.result.table(DEMO_COLUMNS))
    print(f"model forward {demo.model_seconds:.1f} s, SGBM {demo.sgbm_seconds:.2f} s on {device}; picture: "
          f"{picture_path}; total {time.perf_counter() - started:.1f} s")
    return 0
