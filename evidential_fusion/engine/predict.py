"""Plain inference on stereo pairs: any evidential model, any image size, files written atomically.

    from evidential_fusion.engine.predict import predict_files
    report = predict_files(model, "left.png", "right.png", "out/")        # or two folders, or two globs

Inputs. ``left``/``right`` are two image files, two folders (pairs are the files with the same name in
both; other names are an error) or two glob patterns (pairs in sorted order; the counts must agree).
**Every** input is checked before anything is written: first from the image headers alone (each file
exists and is an image, both images of a pair have one size and one colour mode, the output folder is
or can be made a writable folder, no output name is taken by a folder) and, once the estimated memory
of the largest batch is known to fit, by decoding every image once. All problems are reported
together, one line each, in a :class:`PredictionInputError`.

Outputs, for a pair named ``NAME`` (the left file's stem), in the output folder:

==============================  ====================================================================
``NAME_disp.pfm``               fused disparity δ, float32 PFM; filtered pixels are NaN
``NAME_disp.png``               the same as a KITTI 16-bit PNG (value = round(256·d), 0 = invalid)
``NAME_disp_color.png``         colour picture of the disparity, 0 to ``max_disparity`` px (filtered pixels black)
``NAME_aleatoric.pfm``/``.npy`` aleatoric uncertainty β/(α−1), px², float32 (H, W), unfiltered
``NAME_epistemic.pfm``/``.npy`` epistemic uncertainty β/(γ(α−1)), px², float32 (H, W), unfiltered
``NAME_aleatoric_color.png``    colour pictures of the two uncertainties as standard deviations (px),
``NAME_epistemic_color.png``    each from 0 to its 99th percentile rounded up (values above clipped)
``NAME_legend.json``            what every file above holds: quantity, unit, encoding, invalid marker,
                                for each colour picture its colour map and range in px, and the size
                                of the maps, the input's and the scale (``size``)
==============================  ====================================================================

Output size (``output_size``): ``"input"`` (default) writes every map at the input images' size, resized
back from the size the model ran at (``scale``); ``"processed"`` writes them at the size the model ran at,
disparities and bounds in pixels of that size and variances in its px² (the legend's ``size`` gives the
factors back to the input's pixels), so that a huge pair run at a small scale needs no input-size maps.

Confidence filtering (``max_uncertainty``): pixels whose chosen uncertainty (``aleatoric``,
``epistemic`` or ``variance`` = their sum, all px²) is above the threshold are marked invalid in the
disparity outputs. A pair's files are first written to temporary files in the output folder and only
then renamed into place together, so an interruption never leaves a partial file.

Batches: pairs of the same size are stacked into batches of up to ``batch_size``. Images smaller than
the model's ``min_input_size`` are padded (edge replication, right/bottom) and the outputs cropped back.
The images are normalised as the model's input contract says
(:meth:`evidential_fusion.contract.InputContract.preprocess`), unless a ``preprocess`` is given.

This module runs the model; the input checks are :mod:`.prediction_inputs`, the outputs' names, legend
and bytes :mod:`.prediction_outputs`, the atomic writes :mod:`.output_files` (their names are
re-exported here).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion.calibration import FUSED as FUSED_OUTPUT
from evidential_fusion.calibration import interval_maps
from evidential_fusion.compose import check_finite
from evidential_fusion.contract import contract_of, min_input_size
from evidential_fusion.data.errors import DataFormatError
from evidential_fusion.data.image_io import read_rgb, reduction_for
from evidential_fusion.validation import pad_spatial

from .memory import check_inference_memory
from .output_files import (  # noqa: F401  (public names re-exported)
    OutputWriteError,
    encode_npy,
    encode_png,
    write_files_atomically,
)
from .prediction_inputs import (  # noqa: F401  (public names re-exported)
    IMAGE_EXTENSIONS,
    PredictionInputError,
    StereoPairFiles,
    check_output_dir,
    check_pairs,
    destination_problems,
    find_pairs,
    input_folders,
    input_overwrite_problems,
    match_pairs,
    missing_input_problem,
    one_line,
)
from .prediction_outputs import (  # noqa: F401  (public names re-exported)
    UNCERTAINTY_KINDS,
    PairPrediction,
    confidence_mask,
    encode_prediction,
    output_names,
    prediction_legend,
    size_legend,
)
from .progress import ProgressDisplay

OUTPUT_SIZES = ("input", "processed")  # maps at the input images' size, or at the size the model ran at
PROCESSED_OUTPUT_OPTION = "--output-size processed"  # what the memory guard suggests where only it fits

ImagePreprocess = Callable[[np.ndarray], Tensor]
Log = Callable[[str], None]


# ----------------------------------------------------------------------------- devices
def resolve_device(spec: str | torch.device | None) -> torch.device:
    """``"auto"``/None → CUDA when available, else CPU; otherwise the named device, checked to exist.

    Raises:
        ValueError: an unknown device string, or CUDA/MPS asked for where it is not available.
    """
    if spec is None or str(spec) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"unknown device {str(spec)!r}; use cpu, cuda, cuda:N or auto") from err
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {str(spec)!r} asked for, but CUDA is not available here; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            count = torch.cuda.device_count()
            raise ValueError(f"device {str(spec)!r} does not exist: this machine has {count} GPU(s)")
    if device.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise ValueError(f"device {str(spec)!r} asked for, but MPS is not available here")
    return device


# ----------------------------------------------------------------------------- running the model
def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _resize_images(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(B, H, W, 3) uint8 resized to ``size`` = (H', W') by area averaging."""
    return np.stack([cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA) for image in images])


def _resize_maps(maps: np.ndarray, size: tuple[int, int], factor: float) -> np.ndarray:
    """(B, h, w) float32 maps resized bilinearly to ``size`` = (H, W) and multiplied by ``factor``."""
    return np.stack([cv2.resize(m, (size[1], size[0]), interpolation=cv2.INTER_LINEAR) * np.float32(factor)
                     for m in maps]).astype(np.float32)


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The (H, W) a ``scale`` gives (at least 1×1)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


@dataclass(frozen=True)
class ModelMaps:
    """What :func:`run_model` returns: (B, H, W) float32 maps, the interval bounds, the model time."""

    disparity: np.ndarray
    aleatoric: np.ndarray
    epistemic: np.ndarray
    interval: tuple[np.ndarray, np.ndarray] | None
    seconds: float


@torch.inference_mode()
def run_model(model: nn.Module, left: np.ndarray, right: np.ndarray, device: torch.device,
              preprocess: ImagePreprocess | None = None, scale: float = 1.0,
              interval: float | None = None, output_size: tuple[int, int] | None = None) -> ModelMaps:
    """Fused δ, aleatoric and epistemic maps of a batch of pairs (and the bounds of a central interval).

    Args:
        model: an evidential model whose output has ``.fused`` (a NIG with (B, H, W) fields), e.g.
            :class:`~evidential_fusion.compose.EvidentialFusion`; it should be in eval mode.
        left, right: (B, H, W, 3) uint8 RGB.
        preprocess: (B, H, W, 3) uint8 → (B, 3, H, W) network input (default: the model contract's
            normalisation).
        scale: run the model on the pair resized by this factor; the maps come back at (H, W), the
            disparity divided by ``scale`` and the variances by ``scale²``.
        interval: also the central predictive interval of this probability (e.g. 0.9) of the fused
            output, recalibrated when the model carries a calibration.
        output_size: the (H, W) the maps come back at (default: the images'), for images read already
            resized; the disparity is multiplied by the width ratio and the variances by its square.
    Returns:
        :class:`ModelMaps`: float32 (B, H, W) NumPy arrays and the model time in seconds.

    Raises:
        NonFiniteOutputError: the model produced NaN/Inf (naming the branch, for a composition).
    """
    height, width = left.shape[1:3]
    run_size = scaled_size(height, width, scale)
    if run_size != (height, width):
        left, right = _resize_images(left, run_size), _resize_images(right, run_size)
    preprocess = preprocess or contract_of(model).preprocess
    min_size = min_input_size(model)
    padded = (max(run_size[0], min_size[0]), max(run_size[1], min_size[1]))
    inputs = [pad_spatial(preprocess(images), padded, "replicate").to(device) for images in (left, right)]
    _synchronize(device)
    started = time.perf_counter()
    output = model(*inputs)
    _synchronize(device)
    elapsed = time.perf_counter() - started
    fused = output.fused.float()
    check_finite("the model's fused output", fused)
    fields = [fused.delta, fused.aleatoric, fused.epistemic]
    if interval is not None:
        fields += list(interval_maps(output, FUSED_OUTPUT, interval))
    maps = [value[:, : run_size[0], : run_size[1]].detach().cpu().numpy().astype(np.float32) for value in fields]
    target = output_size or (height, width)
    if run_size != target:
        factor = target[1] / run_size[1]
        factors = (factor, factor**2, factor**2, factor, factor)
        maps = [_resize_maps(m, target, f) for m, f in zip(maps, factors)]
    bounds = (maps[3], maps[4]) if interval is not None else None
    return ModelMaps(maps[0], maps[1], maps[2], bounds, elapsed)


def read_resized(paths: Sequence[Path], full_size: tuple[int, int], run_size: tuple[int, int]) -> np.ndarray:
    """(B, h, w, 3) uint8 RGB of ``paths`` at the model's ``run_size``, each decoded reduced where that
    still leaves at least ``run_size`` (:func:`~evidential_fusion.data.image_io.reduction_for`) and
    resized on its own, so no batch of full-size images is ever held."""
    factor = reduction_for(full_size, run_size)
    images = []
    for path in paths:
        image = read_rgb(path, factor)
        if image.shape[:2] != run_size:
            image = cv2.resize(image, (run_size[1], run_size[0]), interpolation=cv2.INTER_AREA)
        images.append(image)
    return np.stack(images)


def plan_batches(pairs: Sequence[StereoPairFiles], sizes: Mapping[str, tuple[int, int]],
                 batch_size: int) -> list[list[StereoPairFiles]]:
    """Group pairs of equal size (first-seen order of sizes, input order inside a size) into batches."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    by_size: dict[tuple[int, int], list[StereoPairFiles]] = {}
    for pair in pairs:
        by_size.setdefault(sizes[pair.name], []).append(pair)
    return [group[i:i + batch_size] for group in by_size.values() for i in range(0, len(group), batch_size)]


def validate_prediction_inputs(
    left: str | os.PathLike,
    right: str | os.PathLike,
    output_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    device: str | torch.device | None = "auto",
    max_uncertainty: float | None = None,
    uncertainty_kind: str = "variance",
    scale: float = 1.0,
    interval: float | None = None,
    output_size: str = "input",
) -> tuple[list[StereoPairFiles], dict[str, tuple[int, int]], torch.device]:
    """Check every input of :func:`predict_files` (images by their headers only) and write nothing.

    Returns:
        (pairs, name → (H, W), device).

    Raises:
        PredictionInputError: with one line for every problem found (options, device, pairs, images,
            output folder).
    """
    problems: list[str] = []
    if not str(output_dir).strip():  # Path("") is the current folder
        problems.append("the output folder is empty; name a folder (e.g. -o out)")
    if uncertainty_kind not in UNCERTAINTY_KINDS:
        problems.append(f"uncertainty kind must be one of {', '.join(UNCERTAINTY_KINDS)}, got {uncertainty_kind!r}")
    if max_uncertainty is not None and not max_uncertainty >= 0:
        problems.append(f"the uncertainty threshold must be a number >= 0, got {max_uncertainty}")
    if batch_size < 1:
        problems.append(f"batch size must be >= 1, got {batch_size}")
    if output_size not in OUTPUT_SIZES:
        problems.append(f"the output size must be one of {', '.join(OUTPUT_SIZES)}, got {output_size!r}")
    if not (math.isfinite(scale) and scale > 0):
        problems.append(f"the scale must be a number > 0, got {scale}")
    if interval is not None and not 0 < interval < 1:
        problems.append(f"the interval level must be a probability strictly between 0 and 1 (e.g. 0.9), got {interval}")
    torch_device = torch.device("cpu")
    try:
        torch_device = resolve_device(device)
    except ValueError as err:
        problems.append(str(err))
    pairs: list[StereoPairFiles] = []
    sizes: dict[str, tuple[int, int]] = {}
    pairs, pairing_problems = match_pairs(left, right)
    problems += pairing_problems
    try:
        sizes = check_pairs(pairs)
    except PredictionInputError as err:
        problems += err.problems
    try:
        check_output_dir(output_dir)
    except PredictionInputError as err:
        problems += err.problems
    else:
        out = Path(output_dir)
        targets = [out / name for pair in pairs for name in output_names(pair.name, interval).values()]
        problems += destination_problems(targets)
        problems += input_overwrite_problems(pairs, input_folders(left, right, pairs), out, targets)
    if problems:
        raise PredictionInputError(problems)
    return pairs, sizes, torch_device


def _undecodable(pairs: Sequence[StereoPairFiles], sizes: Mapping[str, tuple[int, int]],
                 scale: float = 1.0) -> list[str]:
    """One line per image of ``pairs`` whose pixels do not decode, each decoded as the run will
    (reduced where the run's size allows, :func:`read_resized`), so the check holds no more than it."""
    problems = []
    reductions = {path: reduction_for(sizes[pair.name], scaled_size(*sizes[pair.name], scale))
                  for pair in pairs for path in (pair.left, pair.right)}
    for path, factor in reductions.items():
        try:
            read_rgb(path, factor)
        except (OSError, DataFormatError) as err:
            problems.append(one_line(err))
    return problems


def small_input_note(model: nn.Module, height: int, width: int) -> str | None:
    """The notice for a (height, width) input below the model's ``min_input_size`` (None otherwise):
    such inputs are padded (edge replication) and the outputs cropped back."""
    min_h, min_w = min_input_size(model)
    if height >= min_h and width >= min_w:
        return None
    return (f"note: {height}x{width} is smaller than the model's minimum input {min_h}x{min_w}; the images are "
            "padded (edge replication) and the outputs cropped back, so expect unreliable disparities")


#: The least side a ``scale`` may bring a pair to (a smaller image keeps its own side): below it a run
#: says nothing (``--scale 1e-9`` ran at 1x1). Between it and a model's ``min_input_size`` the pair is
#: padded and noted, as an image that small on disk is.
MIN_SCALED_SIDE = 16


def smallest_scale(height: int, width: int) -> float:
    """The smallest scale (rounded up to 3 significant digits) that keeps each side of a (height, width)
    image at :data:`MIN_SCALED_SIDE` pixels or more (at its own size where it is smaller: 1 then).

    Example:
        >>> smallest_scale(24, 32), smallest_scale(20000, 20000), smallest_scale(10, 400)
        (0.667, 0.0008, 1.0)
    """
    needed = max(min(MIN_SCALED_SIDE, height) / height, min(MIN_SCALED_SIDE, width) / width)
    digits = 2 - math.floor(math.log10(needed))
    rounded = math.ceil(needed * 10**digits - 1e-9) / 10**digits
    return min(1.0, rounded)


def scale_problems(sizes: Mapping[str, tuple[int, int]], scale: float, option: str = "--scale") -> list[str]:
    """One line when ``scale`` shrinks a pair below :data:`MIN_SCALED_SIDE` pixels on a side, naming the
    smallest scale that works for every pair (none when the scale shrinks nothing that far)."""
    if scale >= 1 or not sizes:
        return []
    shrunk = {name: scaled_size(*size, scale) for name, size in sizes.items()}
    below = [name for name, (h, w) in shrunk.items()
             if h < min(MIN_SCALED_SIDE, sizes[name][0]) or w < min(MIN_SCALED_SIDE, sizes[name][1])]
    if not below:
        return []
    name = below[0]
    needed = max(smallest_scale(*size) for size in sizes.values())
    (height, width), (run_h, run_w) = sizes[name], shrunk[name]
    return [f"{option} {scale:g} makes pair {name!r} ({height}x{width}) {run_h}x{run_w}, smaller than the "
            f"{MIN_SCALED_SIDE} pixels a side that a scaled run keeps; use {option} {needed:g} or more"]


def _note_small_inputs(model: nn.Module, sizes: Mapping[str, tuple[int, int]], scale: float, log: Log | None) -> None:
    """Say once which pairs are below the model's minimum input size."""
    notes = {name: small_input_note(model, *scaled_size(*size, scale)) for name, size in sizes.items()}
    small = [name for name, note in notes.items() if note]
    if small and log is not None:
        log(f"{notes[small[0]]} (pair {small[0]!r}{f' and {len(small) - 1} more' if len(small) > 1 else ''})")


@dataclass
class PredictionReport:
    """What :func:`predict_files` did: files per pair and timings (seconds)."""

    output_dir: Path
    device: str
    files: dict[str, list[Path]] = field(default_factory=dict)
    model_seconds: dict[str, float] = field(default_factory=dict)
    total_seconds: float = 0.0

    @property
    def num_pairs(self) -> int:
        return len(self.files)


def predict_files(
    model: nn.Module | Callable[[], nn.Module],
    left: str | os.PathLike,
    right: str | os.PathLike,
    output_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    device: str | torch.device | None = "auto",
    preprocess: ImagePreprocess | None = None,
    max_uncertainty: float | None = None,
    uncertainty_kind: str = "variance",
    max_disparity: float | None = None,
    scale: float = 1.0,
    interval: float | None = None,
    memory_check: bool = True,
    output_size: str = "input",
    log: Log | None = print,
    progress: bool = True,
) -> PredictionReport:
    """Predict every pair that ``left``/``right`` name and write its outputs to ``output_dir``.

    Args:
        model: evidential model (see :func:`run_model`), or a function returning one, called only once
            every input has been checked (so a slow model build never delays an input error); it is
            moved to ``device`` and put in eval mode.
        left, right: two files, two folders or two glob patterns (see :func:`find_pairs`).
        output_dir: created if missing (only after every input has been checked).
        batch_size: pairs per forward pass (pairs of the same size only).
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
        preprocess: (B, H, W, 3) uint8 → (B, 3, H, W) network input (default: the model contract's
            normalisation, :meth:`~evidential_fusion.contract.InputContract.preprocess`).
        max_uncertainty: confidence filter threshold (px²) on ``uncertainty_kind``; None = no filter.
        max_disparity: top of the disparity colour scale (default: each map's largest value).
        scale: run the model on each pair resized by this factor (outputs at the input size unless
            ``output_size`` is ``"processed"``).
        interval: also write the bounds of the fused central predictive interval of this probability
            (``NAME_interval90_low/high`` .pfm/.npy for 0.9), recalibrated when the model carries a
            calibration: the maps whose meaning calibration fixes.
        memory_check: refuse (:class:`~.memory.MemoryBudgetError`) a batch whose estimated peak memory
            exceeds the free memory, before any image is decoded.
        output_size: ``"input"``: every map at its pair's size; ``"processed"``: at the size the model
            ran at, disparities in its pixels (the legend states that size and the scale).
        log: where notices and the closing line go (None: silent).
        progress: one line per pair, or a live bar on a terminal (stderr).

    Raises:
        PredictionInputError: any bad input (all reported together); nothing has been written then.
        MemoryBudgetError: the largest batch would not fit; nothing has been written then.
        NonFiniteOutputError: the model produced NaN/Inf for a pair; nothing is written for it.
    """
    started = time.perf_counter()
    pairs, sizes, torch_device = validate_prediction_inputs(
        left, right, output_dir, batch_size=batch_size, device=device, max_uncertainty=max_uncertainty,
        uncertainty_kind=uncertainty_kind, scale=scale, interval=interval, output_size=output_size)
    processed = output_size == "processed"
    if not isinstance(model, nn.Module):
        model = model()

    out = Path(output_dir)
    model = model.to(torch_device).eval()
    report = PredictionReport(output_dir=out, device=str(torch_device))
    batches = plan_batches(pairs, sizes, batch_size)
    too_small = scale_problems(sizes, scale)
    if too_small:
        raise PredictionInputError(too_small)
    if memory_check:
        largest = max(batches, key=lambda b: len(b) * sizes[b[0].name][0] * sizes[b[0].name][1])
        height, width = scaled_size(*sizes[largest[0].name], scale)
        file_bytes = max(path.stat().st_size for pair in pairs for path in (pair.left, pair.right))
        check_inference_memory(model, height, width, batch=len(largest), device=torch_device,
                               what=f"pair {largest[0].name!r}" + (f" at scale {scale:g}" if scale != 1 else ""),
                               current_scale=scale, input_size=sizes[largest[0].name], file_bytes=file_bytes,
                               processed_outputs=processed, processed_option=PROCESSED_OUTPUT_OPTION)
    undecodable = _undecodable(pairs, sizes, scale)  # headers can be intact where the pixel data is truncated
    if undecodable:
        raise PredictionInputError(undecodable)
    _note_small_inputs(model, sizes, scale, log)
    bar = ProgressDisplay(len(pairs), desc="predict", unit="pair", keys=(), enabled=progress, plain_lines=False)
    done = 0
    for batch in batches:
        full_size = sizes[batch[0].name]
        run_size = scaled_size(*full_size, scale)
        lefts = read_resized([p.left for p in batch], full_size, run_size)
        rights = read_resized([p.right for p in batch], full_size, run_size)
        maps = run_model(model, lefts, rights, torch_device, preprocess, interval=interval,
                         output_size=None if processed else full_size)  # None: at the run size
        disparity, aleatoric, epistemic, seconds = maps.disparity, maps.aleatoric, maps.epistemic, maps.seconds
        for index, pair in enumerate(batch):
            keep = confidence_mask(aleatoric[index], epistemic[index], max_uncertainty, uncertainty_kind)
            bounds = None if maps.interval is None else (maps.interval[0][index], maps.interval[1][index])
            prediction = PairPrediction(disparity[index], aleatoric[index], epistemic[index], keep, bounds)
            contents = encode_prediction(prediction, pair.name, max_disparity, interval, max_uncertainty,
                                         uncertainty_kind, full_size, scale)
            report.files[pair.name] = write_files_atomically({out / n: c for n, c in contents.items()})
            report.model_seconds[pair.name] = seconds / len(batch)
            done += 1
            bar.update(done)
            if log is not None and bar.mode != "bar":
                height, width = sizes[pair.name]
                kept = f", {100 * keep.mean():.1f}% kept" if max_uncertainty is not None else ""
                written = f" (maps at {run_size[0]}x{run_size[1]})" if processed and run_size != full_size else ""
                log(f"[{done}/{len(pairs)}] {pair.name}: {height}x{width}{written}, model {seconds / len(batch):.2f} s"
                    f"{kept}")
    bar.close()
    report.total_seconds = time.perf_counter() - started
    if log is not None:
        model_total = sum(report.model_seconds.values())
        log(f"predicted {report.num_pairs} pair(s) on {report.device} in {report.total_seconds:.2f} s "
            f"(model {model_total:.2f} s, {model_total / max(1, report.num_pairs):.2f} s per pair); "
            f"outputs in {out}")
    return report


