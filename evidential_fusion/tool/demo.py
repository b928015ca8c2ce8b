"""``demo``: the model and OpenCV SGBM on the bundled Middlebury 2014 Motorcycle pair, one picture
(left image, disparity, ground truth, error, aleatoric and epistemic maps) and one table."""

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
from ..engine.predict import imagenet_preprocess, resolve_device, small_input_note
from ..engine.prediction_inputs import check_output_dir, destination_problems
from . import models
from .arguments import UsageError, add_model_options, parse_size, positive_float
from .evaluate import MAX_DISPARITY, SGBM_LABEL
from .models import ToolProfile, output_labels
from .predict import MODEL_HELP

#: The pair is 500x741 with disparities of 7-60 px; at half size they fit a 48-px model range.
DEMO_SCALE = 0.5
DEMO_KEYS = ("epe", "bad_1", "d1", "aleatoric/ause", "epistemic/ause", "aleatoric/aurg", "epistemic/aurg",
             "aleatoric/pearson", "epistemic/pearson")
DEMO_COLUMNS = tuple(column for column in TABLE_COLUMNS if column.key in DEMO_KEYS)
FULL_SIZE = (500, 741)


def add_command(commands: Any, profile: ToolProfile) -> None:
    """The ``demo`` sub-command and its options."""
    demo = commands.add_parser("demo", help="run on the bundled Motorcycle pair: one picture and a table")
    demo.add_argument("-o", "--output", default="out/demo.png", help="picture to write (.png)")
    demo.add_argument("--scale", type=positive_float, default=DEMO_SCALE,
                      help=f"resize the 500x741 pair by this factor first (default {DEMO_SCALE}: 250x370, the "
                      "scale the default model was trained for)")
    demo.add_argument("--crop", type=parse_size, default=None, metavar="HxW", help="centre crop after scaling")
    add_model_options(demo, MODEL_HELP)


def demo_sample(scale: float = DEMO_SCALE, crop: tuple[int, int] | None = None) -> StereoSample:
    """The bundled Motorcycle pair resized by ``scale``, then centre-cropped to ``crop`` (H, W)."""
    from ..data import load_sample

    sample = rescale_sample(load_sample("motorcycle"), scale)
    return sample if crop is None else centre_crop(sample, crop)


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
                  sgbm_max_disparity: float = MAX_DISPARITY, predictive_metrics: bool = True) -> DemoRun:
    """Run ``model`` and OpenCV SGBM on ``sample`` and score every branch, the fusion and SGBM;
    ``predictive_metrics=False`` leaves out NLL, coverage, interval widths and the Spearman
    correlations (the ``demo`` command's table shows none of them)."""
    config = EvaluationConfig(max_disparity=MAX_DISPARITY, predictive_metrics=predictive_metrics,
                              rank_correlations=predictive_metrics)
    evaluator = Evaluator(config, output_labels(model, sgbm=SGBM_LABEL))
    truth = evaluator.ground_truth([sample], ["Motorcycle"])
    inputs = [imagenet_preprocess(image[None]).to(device) for image in (sample.left, sample.right)]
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
    sample = demo_sample(args.scale, args.crop)  # before the model: a missing [sample] extra is said at once
    model = models.load_model(profile, args.model, args.checkpoint, raw_uncertainty=args.raw_uncertainty).to(device)
    if not args.no_memory_check:
        height, width = (max(1, round(side * args.scale)) for side in FULL_SIZE)
        check_inference_memory(model, height, width, device=device, what=f"the demo pair at --scale {args.scale:g}",
                               current_scale=args.scale)
    resized = f" (--scale {args.scale:g}" + (f", --crop {args.crop[0]}x{args.crop[1]}" if args.crop else "") + ")" \
        if args.scale != 1.0 or args.crop else ""
    name = ".".join(filter(None, (getattr(model, "model_name", None), getattr(model, "model_tag", None))))
    print(f"Demo of {name or 'the model'} on Middlebury 2014 Motorcycle (500x741, bundled with scikit-image), run at "
          f"{sample.height}x{sample.width}{resized}")
    note = small_input_note(model, sample.height, sample.width)
    if note:
        print(note)
    demo = evaluate_demo(model, sample, device, sgbm_max_disparity=MAX_DISPARITY * args.scale,
                         predictive_metrics=False)  # compute only what the table shows
    picture = demo_picture(sample, demo.output, model_name=name or type(model).__name__,
                           output_label=demo.result.labels["fused"],
                           epe=demo.result.metric("fused", "epe"))
    write_files_atomically({picture_path: encode_png(picture)})
    print(demo.result.table(DEMO_COLUMNS))
    print(f"model forward {demo.model_seconds:.1f} s, SGBM {demo.sgbm_seconds:.2f} s on {device}; picture: "
          f"{picture_path}; total {time.perf_counter() - started:.1f} s")
    return 0
