"""Fit the post-hoc calibration of a composition on held-out data, the model frozen.

    from evidential_fusion.engine.calibrate import fit_calibration
    model.calibration = fit_calibration(model, SyntheticStereoDataset(32, config, seed=2101))

:func:`collect_calibration_pixels` runs the model (raw outputs: any calibration it already carries is
switched off) on every sample and keeps, at up to ``pixels_per_image`` randomly chosen scored pixels
per image (valid ground truth with ``0 < d < max_disparity``, the evaluation's rule; the same pixels
for every output), each output's raw NIG and the true disparity. :func:`fit_calibration` then fits
one :class:`~evidential_fusion.calibration.QuantileRecalibration` per output (every branch and the
fused NIG) to the PIT values u = F(y) of those pixels
(:func:`~evidential_fusion.calibration.fit_quantile_recalibration`). Nothing of the model changes:
the NIGs, hence the disparity and the ranking of pixels by uncertainty, stay as they were. Fit on
data the model was never trained on, and never on the images you report.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion.calibration import (
    DEFAULT_BLEND,
    DEFAULT_KNOTS,
    FUSED,
    OutputCalibration,
    fit_quantile_recalibration,
    uncalibrated,
)
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.nig import NIG

from .predict import ImagePreprocess, Log, imagenet_preprocess, resolve_device

DEFAULT_PIXELS_PER_IMAGE = 4096
METHOD = "quantile recalibration of the Student-t PIT (Kuleshov et al. 2018), piecewise-linear"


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
    max_disparity: float | None = 192.0,
    preprocess: ImagePreprocess = imagenet_preprocess,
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
        max_disparity: score only ``d < max_disparity`` (None: no bound), as the evaluation does.
        preprocess: (1, H, W, 3) uint8 → (1, 3, H, W) network input.
        device: where the model runs (``"auto"``: CUDA when available).
        seed: the pixel sampling generator's seed.
        log: one line per image (None: silent).
    """
    torch_device = resolve_device(device)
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


def fit_calibration_to_pixels(pixels: CalibrationPixels, num_knots: int = DEFAULT_KNOTS,
                              blend: float = DEFAULT_BLEND,
                              outputs: tuple[str, ...] | None = None) -> OutputCalibration:
    """One :class:`~evidential_fusion.calibration.QuantileRecalibration` per output of ``pixels`` (or
    of ``outputs``); ``report`` records the method, the pixel count and each output's raw coverage
    of its central 90 % interval on these pixels."""
    names = tuple(pixels.nigs) if outputs is None else outputs
    maps, raw_coverage = {}, {}
    for name in names:
        pit = pit_values(pixels.nigs[name], pixels.target)
        maps[name] = fit_quantile_recalibration(pit, num_knots, blend)
        raw_coverage[name] = float(((2 * pit - 1).abs() <= 0.9).double().mean())
    fused = maps.pop(FUSED, None)
    calibration = OutputCalibration(maps, fused)
    calibration.report = {"method": METHOD, "num_knots": num_knots, "blend": blend,
                          "num_pixels": pixels.num_pixels, "num_images": int(pixels.image.unique().numel()),
                          "raw_coverage_0.9_on_fit_pixels": raw_coverage}
    return calibration


def fit_calibration(
    model: nn.Module,
    dataset: Any,
    *,
    num_knots: int = DEFAULT_KNOTS,
    blend: float = DEFAULT_BLEND,
    pixels_per_image: int | None = DEFAULT_PIXELS_PER_IMAGE,
    max_disparity: float | None = 192.0,
    preprocess: ImagePreprocess = imagenet_preprocess,
    device: str | torch.device | None = "auto",
    seed: int = 0,
    log: Log | None = print,
    describe: Mapping[str, Any] | None = None,
) -> OutputCalibration:
    """Fit the calibration of every output of ``model`` (each branch and the fused NIG) on ``dataset``.

    The model is frozen (eval mode, no gradients) and run raw; it is not modified — attach the
    result with ``model.calibration = fit_calibration(model, data)``. Arguments as in
    :func:`collect_calibration_pixels`; ``num_knots`` and ``blend`` as in
    :func:`~evidential_fusion.calibration.fit_quantile_recalibration`; ``describe`` (JSON-able, e.g. the
    dataset's seed and size) is kept in ``report["data"]``.

    Example:
        >>> import torch
        >>> from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead
        >>> from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset
        >>> class Tiny(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.head = NIGHead(6, num_layers=0)
        ...     def forward(self, left, right, **kwargs):
        ...         return BranchOutput(self.head(torch.cat([left, right], 1)))
        >>> model = EvidentialFusion({"a": Tiny(), "b": Tiny()})
        >>> data = SyntheticStereoDataset(2, SyntheticSceneConfig(height=32, width=48), seed=5)
        >>> calibration = fit_calibration(model, data, device="cpu", log=None)
        >>> calibration.outputs
        ('a', 'b', 'fused')
    """
    pixels = collect_calibration_pixels(model, dataset, pixels_per_image=pixels_per_image,
                                        max_disparity=max_disparity, preprocess=preprocess, device=device,
                                        seed=seed, log=log)
    calibration = fit_calibration_to_pixels(pixels, num_knots, blend)
    calibration.report.update(pixels_per_image=pixels_per_image, max_disparity=max_disparity, pixel_seed=seed,
                              data=dict(describe or {}))
    if log is not None:
        for name, coverage in calibration.report["raw_coverage_0.9_on_fit_pixels"].items():
            log(f"{name}: raw 90 % interval held {100 * coverage:.1f} % of the {pixels.num_pixels} fit pixels")
    return calibration
