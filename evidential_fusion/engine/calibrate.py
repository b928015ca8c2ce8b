"""Fit the post-hoc calibration of a composition on held-out data, the model frozen.

    from evidential_fusion.engine.calibrate import fit_calibration
    model.calibration = fit_calibration(model, SyntheticStereoDataset(32, config, seed=2101))

:func:`collect_calibration_pixels` runs the model (raw outputs: any calibration it already carries is
switched off) on every sample and keeps, at up to ``pixels_per_image`` randomly chosen scored pixels
per image (valid ground truth with ``0 < d < max_disparity``, the evaluation's rule; the same pixels
for every output), each output's raw NIG and the true disparity. :func:`fit_calibration` then fits
one :class:`~evidential_fusion.calibration.QuantileRecalibration` per output (every branch and the
fused NIG) to the PIT values u = F(y) of those pixels
(:func:`~evidential_fusion.calibration.fit_quantile_recalibration`; ``family`` ``"quantile"`` or
``"symmetric"``). Nothing of the model changes: the NIGs, hence the disparity and the ranking of
pixels by uncertainty, stay as they were. Fit on data the model was never trained on, and never on
the images you report.

For the one-command calibration of a backbone's model file: :func:`fit_on_synthetic_scenes` (the
held-out scenes, the fit and the JSON record of how it was made) and
:func:`add_synthetic_calibration_arguments` (the command-line options of such a command, with the
backbone's own defaults). The images are normalised, and pixels bounded, as the model's input
contract says (:func:`evidential_fusion.contract.contract_of`) unless the caller says otherwise; the
scene sets are :mod:`evidential_fusion.scenes`' (re-exported here).
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion.calibration import (
    DEFAULT_BLEND,
    DEFAULT_FAMILY,
    DEFAULT_KNOTS,
    FAMILIES,
    FUSED,
    OutputCalibration,
    fit_quantile_recalibration,
    uncalibrated,
)
from evidential_fusion.contract import FROM_CONTRACT, ContractDefault, contract_of
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.nig import NIG
from evidential_fusion.scenes import PhotoScenes, Scenes, SyntheticScenes

from .predict import ImagePreprocess, Log, resolve_device

__all__ = ["DEFAULT_PIXELS_PER_IMAGE", "METHODS", "CalibrationPixels", "PhotoScenes", "SyntheticScenes",
           "add_synthetic_calibration_arguments", "collect_calibration_pixels", "fit_calibration",
           "fit_calibration_to_pixels", "fit_on_synthetic_scenes", "pit_values", "positive_count",
           "scenes_from_arguments"]

DEFAULT_PIXELS_PER_IMAGE = 4096
METHODS = {
    "quantile": "quantile recalibration of the Student-t PIT (Kuleshov et al. 2018), piecewise-linear",
    "symmetric": "symmetric quantile recalibration of the Student-t PIT: a piecewise-linear map of the two-sided "
                 "tail probability 2 min(u, 1 - u) (Kuleshov et al. 2018, constrained to R(1 - u) = 1 - R(u))",
}


@dataclass
class CalibrationPixels:
    """Held-out pixels for calibration: ``nigs[name]`` the raw NIG of each output (fields (N,),
    float32, CPU; ``"fused"`` for the fused NIG), ``target`` (N,) the true disparities, ``image`` (N,)
    the index of the sample each pixel came from."""

    nigs: dict[str, NIG]
    target: Tensor
    image: Tensor

    @property
    def num_pixels(self) -> int:
        return int(self.target.numel())


def _as_uint8(images: np.ndarray) -> np.ndarray:
    return images if images.dtype == np.uint8 else np.rint(np.clip(images, 0, 255)).astype(np.uint8)


def _scored_pixels(sample: StereoSample, max_disparity: float | None) -> np.ndarray:
    if sample.disparity is None:
        raise ValueError("calibration needs ground-truth disparity on every sample")
    disparity = np.asarray(sample.disparity, dtype=np.float32)
    scored = np.asarray(sample.valid, dtype=bool) & np.isfinite(disparity) & (disparity > 0)
    if max_disparity is not None:
        scored &= disparity < max_disparity
    return np.flatnonzero(scored)


def _pixels_of(nig: NIG, pick: Tensor) -> NIG:
    """Fields (1, H, W) → (P,) float32 CPU at the flat indices ``pick``."""
    shape = nig.shape
    return nig.detach().map(lambda f: f.float().cpu().expand(shape)[0].reshape(-1)[pick])


@torch.no_grad()
def collect_calibration_pixels(
    model: nn.Module,
    dataset: Any,
    *,
    pixels_per_image: int | None = DEFAULT_PIXELS_PER_IMAGE,
    max_disparity: float | ContractDefault | None = FROM_CONTRACT,
    preprocess: ImagePreprocess | None = None,
    device: str | torch.device | None = "auto",
    seed: int = 0,
    log: Log | None = print,
) -> CalibrationPixels:
    """Run ``model`` (raw outputs, eval mode, no gradients) on every sample and keep the raw NIG of
    every output at sampled scored pixels.

    Args:
        model: a composition whose output has ``.fused`` and ``.branches`` (a ``FusionOutput``).
        dataset: ``len`` and ``[i]`` giving :class:`~evidential_fusion.data.sample.StereoSample` with
            ground truth.
        pixels_per_image: scored pixels drawn per image without replacement (None or more than there
            are: all of them).
        max_disparity: score only ``d < max_disparity`` (None: no bound), as the evaluation does
            (default: the model contract's ``evaluation_max_disparity``).
        preprocess: (1, H, W, 3) uint8 → (1, 3, H, W) network input (default: the model contract's
            normalisation, :meth:`~evidential_fusion.contract.InputContract.preprocess`).
        device: where the model runs (``"auto"``: CUDA when available).
        seed: the pixel sampling generator's seed.
        log: one line per image (None: silent).
    """
    torch_device = resolve_device(device)
    contract = contract_of(model)
    preprocess = preprocess or contract.preprocess
    if max_disparity is FROM_CONTRACT:
        max_disparity = contract.evaluation_max_disparity
    model = model.to(torch_device).eval()
    rng = np.random.default_rng(seed)
    nigs: dict[str, list[NIG]] = {}
    targets, images = [], []
    started = time.perf_counter()
    for index in range(len(dataset)):
        sample = dataset[index]
        if not isinstance(sample, StereoSample):
            raise TypeError(f"item {index} of the dataset is a {type(sample).__name__}, not a StereoSample")
        scored = _scored_pixels(sample, max_disparity)
        if scored.size == 0:
            continue
        if pixels_per_image is not None and scored.size > pixels_per_image:
            scored = np.sort(rng.choice(scored, size=pixels_per_image, replace=False))
        pick = torch.from_numpy(scored)
        left = preprocess(_as_uint8(sample.left[None])).to(torch_device)
        right = preprocess(_as_uint8(sample.right[None])).to(torch_device)
        with uncalibrated(model):
            output = model(left, right)
        outputs = {name: branch.nig for name, branch in output.branches.items()}
        outputs[FUSED] = output.fused
        for name, nig in outputs.items():
            nigs.setdefault(name, []).append(_pixels_of(nig, pick))
        targets.append(torch.from_numpy(np.asarray(sample.disparity, dtype=np.float32).reshape(-1)[scored]))
        images.append(torch.full((scored.size,), index, dtype=torch.long))
        if log is not None:
            log(f"[{index + 1}/{len(dataset)}] {scored.size} pixels ({time.perf_counter() - started:.0f} s)")
    if not targets:
        raise ValueError("no sample of the dataset has a scored pixel")
    return CalibrationPixels({name: NIG.cat(parts) for name, parts in nigs.items()}, torch.cat(targets),
                             torch.cat(images))


def pit_values(nig: NIG, target: Tensor) -> Tensor:
    """u = F(y) under the NIG's Student-t predictive, float64 (fields and target (N,))."""
    nig = nig.map(lambda f: f.double())
    return nig.predictive().cdf(target.double())


def fit_calibration_to_pixels(
    pixels: CalibrationPixels,
    *,
    family: str = DEFAULT_FAMILY,
    num_knots: int = DEFAULT_KNOTS,
    blend: float = DEFAULT_BLEND,
    outputs: Sequence[str] | None = None,
) -> OutputCalibration:
    """One :class:`~evidential_fusion.calibration.QuantileRecalibration` of ``family`` per output of
    ``pixels`` (or of ``outputs``); ``report`` records the method, the pixel count and each output's raw
    coverage of its central 90 % interval on these pixels. ``family``, ``num_knots`` and ``blend`` as
    in :func:`~evidential_fusion.calibration.fit_quantile_recalibration`.

    Example:
        >>> import torch
        >>> nig = NIG(torch.zeros(4000), torch.ones(4000), torch.full((4000,), 3.0), torch.ones(4000))
        >>> target = 3 * torch.randn(4000, generator=torch.Generator().manual_seed(0))  # intervals too narrow
        >>> pixels = CalibrationPixels({"fused": nig}, target, torch.zeros(4000, dtype=torch.long))
        >>> calibration = fit_calibration_to_pixels(pixels, family="symmetric")
        >>> calibration.outputs, calibration.fused.family_name, calibration.report["family"]
        (('fused',), 'symmetric', 'symmetric')
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    names = tuple(pixels.nigs) if outputs is None else tuple(outputs)
    maps, raw_coverage = {}, {}
    for name in names:
        pit = pit_values(pixels.nigs[name], pixels.target)
        maps[name] = fit_quantile_recalibration(pit, num_knots, blend, family=family)
        raw_coverage[name] = float(((2 * pit - 1).abs() <= 0.9).double().mean())
    fused = maps.pop(FUSED, None)
    calibration = OutputCalibration(maps, fused)
    calibration.report = {"method": METHODS[family], "family": family, "num_knots": num_knots, "blend": blend,
                          "num_pixels": pixels.num_pixels, "num_images": int(pixels.image.unique().numel()),
                          "raw_coverage_0.9_on_fit_pixels": raw_coverage}
    return calibration


def fit_calibration(
    model: nn.Module,
    dataset: Any,
    *,
    family: str = DEFAULT_FAMILY,
    num_knots: int = DEFAULT_KNOTS,
    blend: float = DEFAULT_BLEND,
    outputs: Sequence[str] | None = None,
    pixels_per_image: int | None = DEFAULT_PIXELS_PER_IMAGE,
    max_disparity: float | ContractDefault | None = FROM_CONTRACT,
    preprocess: ImagePreprocess | None = None,
    device: str | torch.device | None = "auto",
    seed: int = 0,
    log: Log | None = print,
    describe: Mapping[str, Any] | None = None,
) -> OutputCalibration:
    """Fit the calibration of every output of ``model`` (each branch and the fused NIG, or only
    ``outputs``) on ``dataset``.

    The model is frozen (eval mode, no gradients) and run raw; it is not modified — attach the
    result with ``model.calibration = fit_calibration(model, data)``. ``family``, ``num_knots``,
    ``blend`` and ``outputs`` as in :func:`fit_calibration_to_pixels`; ``pixels_per_image`` …
    ``log`` as in :func:`collect_calibration_pixels`; ``describe`` (JSON-able, e.g. the dataset's
    seed and size) is kept in ``report["data"]``.

    Example:
        >>> import torch
        >>> from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead
        >>> from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset
        >>> class Stacked(torch.nn.Module):  # one evidential 1x1 head on the stacked pair
        ...     def __init__(self): super().__init__(); self.head = NIGHead(6, num_layers=0)
        ...     def forward(self, left, right, **kw): return BranchOutput(self.head(torch.cat([left, right], 1)))
        >>> model = EvidentialFusion({"a": Stacked(), "b": Stacked()})
        >>> data = SyntheticStereoDataset(2, SyntheticSceneConfig(height=32, width=40), seed=5)
        >>> calibration = fit_calibration(model, data, device="cpu", log=None)
        >>> calibration.outputs
        ('a', 'b', 'fused')
    """
    if max_disparity is FROM_CONTRACT:
        max_disparity = contract_of(model).evaluation_max_disparity
    pixels = collect_calibration_pixels(model, dataset, pixels_per_image=pixels_per_image,
                                        max_disparity=max_disparity, preprocess=preprocess, device=device,
                                        seed=seed, log=log)
    calibration = fit_calibration_to_pixels(pixels, family=family, num_knots=num_knots, blend=blend,
                                            outputs=outputs)
    calibration.report.update(pixels_per_image=pixels_per_image, max_disparity=max_disparity, pixel_seed=seed,
                              data=dict(describe or {}))
    if log is not None:
        for name, coverage in calibration.report["raw_coverage_0.9_on_fit_pixels"].items():
            log(f"{name}: raw 90 % interval held {100 * coverage:.1f} % of the {pixels.num_pixels} fit pixels")
    return calibration


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def fit_on_synthetic_scenes(
    model: nn.Module,
    scenes: Scenes | None = None,
    *,
    family: str = DEFAULT_FAMILY,
    pixels_per_image: int | None = DEFAULT_PIXELS_PER_IMAGE,
    preprocess: ImagePreprocess | None = None,
    device: str | torch.device | None = "cpu",
    command: str | None = None,
    log: Log | None = print,
) -> tuple[OutputCalibration, dict[str, Any]]:
    """:func:`fit_calibration` of ``model`` on ``scenes`` (default: the scenes its input contract
    names, ``calibration_scenes``), and the record of the fit to store with it.

    Returns ``(calibration, record)``: ``record`` is ``calibration.report`` (method, family, pixels,
    ``data`` = ``scenes.describe()``) with the seconds taken, the ``command`` that ran it, the git
    commit, the torch version and thread count. Arguments as in :func:`fit_calibration` (a runnable
    example is there); a backbone's command is::

        scenes = SyntheticScenes(num_scenes=32, seed=2104, size=(256, 320), disparity=(1.0, 64.0))
        calibration, record = fit_on_synthetic_scenes(model, scenes, family="symmetric", command=command)
    """
    scenes = scenes or contract_of(model).calibration_scenes
    started = time.perf_counter()
    calibration = fit_calibration(model, scenes.dataset(), family=family, pixels_per_image=pixels_per_image,
                                  preprocess=preprocess, device=device, log=log, describe=scenes.describe())
    seconds = time.perf_counter() - started
    record = {**calibration.report, "seconds": round(seconds, 1), "command": command, "commit": _commit(),
              "torch": torch.__version__, "threads": torch.get_num_threads()}
    if log is not None:
        log(f"calibration ({family}) fitted in {seconds:.0f} s on {record['num_pixels']} pixels of "
            f"{scenes.num_scenes} scenes")
    return calibration, record


def _size(text: str) -> tuple[int, int]:
    height, _, width = text.lower().partition("x")
    return int(height), int(width)


def positive_count(text: str) -> int:
    """An argparse type: a whole number >= 1 (scenes, pixels, threads), refused at parsing otherwise.

    Example:
        >>> positive_count("3")
        3
        >>> positive_count("0")
        Traceback (most recent call last):
        ...
        argparse.ArgumentTypeError: must be a whole number >= 1, got '0'
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return value


def add_synthetic_calibration_arguments(parser: argparse.ArgumentParser, defaults: SyntheticScenes | None,
                                        family: str = DEFAULT_FAMILY) -> argparse.ArgumentParser:
    """The options of a one-command calibration on synthetic scenes, with a backbone's ``defaults``:
    ``--family``, ``--num-scenes``, ``--seed``, ``--size HxW``, ``--disparity LOW HIGH``,
    ``--pixels-per-image``, ``--device``, ``--threads``; :func:`scenes_from_arguments` reads them back.
    ``defaults=None``: the scene options default to None, filled later from the scenes the model's
    contract names (``scenes_from_arguments(args, contract.calibration_scenes)``).

    Example:
        >>> parser = add_synthetic_calibration_arguments(argparse.ArgumentParser(), SyntheticScenes(8, 3, (64, 80),
        ...                                              (1.0, 16.0)))
        >>> scenes_from_arguments(parser.parse_args(["--size", "32x40", "--seed", "9"]))
        SyntheticScenes(num_scenes=8, seed=9, size=(32, 40), disparity=(1.0, 16.0))
    """
    parser.add_argument("--family", choices=FAMILIES, default=family,
                        help=f"family of the PIT map (default {family}; see evidential_fusion.calibration)")
    parser.add_argument("--num-scenes", type=positive_count, default=None if defaults is None else defaults.num_scenes)
    parser.add_argument("--seed", type=int, default=None if defaults is None else defaults.seed,
                        help="scene seed (never one used in training)")
    parser.add_argument("--size", type=_size, default=None if defaults is None else defaults.size, metavar="HxW")
    parser.add_argument("--disparity", type=float, nargs=2, default=None if defaults is None else defaults.disparity,
                        metavar=("LOW", "HIGH"))
    parser.add_argument("--pixels-per-image", type=positive_count, default=DEFAULT_PIXELS_PER_IMAGE)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=positive_count, default=2, help="torch CPU threads")
    return parser


def scenes_from_arguments(args: argparse.Namespace, defaults: Scenes | None = None) -> Scenes:
    """The scenes that the options of :func:`add_synthetic_calibration_arguments` describe, each option
    left unset (None) taken from ``defaults`` (e.g. the model contract's ``calibration_scenes``). Photo
    scenes stay photo scenes unless ``--disparity`` is given, which describes synthetic ones.

    Example:
        >>> parser = add_synthetic_calibration_arguments(argparse.ArgumentParser(), None)
        >>> scenes_from_arguments(parser.parse_args(["--seed", "9"]), PhotoScenes(4, 1, (32, 40), 8.0))
        PhotoScenes(num_scenes=4, seed=9, size=(32, 40), max_disparity=8.0, split='train')
    """
    given = {"num_scenes": args.num_scenes, "seed": args.seed,
             "size": None if args.size is None else tuple(args.size)}
    disparity = None if args.disparity is None else tuple(args.disparity)
    if defaults is None and (None in given.values() or disparity is None):
        raise ValueError("the calibration scenes need --num-scenes, --seed, --size and --disparity, or defaults")
    if isinstance(defaults, PhotoScenes) and disparity is None:
        return dataclasses.replace(defaults, **{key: value for key, value in given.items() if value is not None})
    chosen = {key: value if value is not None else getattr(defaults, key) for key, value in given.items()}
    return SyntheticScenes(chosen["num_scenes"], chosen["seed"], chosen["size"],
                           disparity if disparity is not None else defaults.disparity)
