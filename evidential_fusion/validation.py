"""Checks on a stereo pair given to a network, with errors that say what is wrong and how to fix it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch
import torch.nn.functional as F
from torch import Tensor


class StereoInputError(ValueError):
    """A stereo pair that a network cannot take as it is."""


_values_checked: ContextVar[bool] = ContextVar("stereo_pair_values_checked", default=False)


@contextmanager
def pair_values_checked() -> Iterator[None]:
    """Inside this block :func:`validate_stereo_pair` skips its pass over the pixel values (a caller,
    e.g. a composition running its branches, has checked them once already); shapes are still checked."""
    token = _values_checked.set(True)
    try:
        yield
    finally:
        _values_checked.reset(token)


def validate_stereo_pair(
    left: Tensor,
    right: Tensor,
    min_size: tuple[int, int] = (1, 1),
    channels: int = 3,
) -> None:
    """Raise :class:`StereoInputError` unless ``left`` and ``right`` are a usable (B, C, H, W) pair.

    Checks: tensors, 4 dimensions, ``channels`` channels, floating dtype, identical shapes, devices and
    dtypes, H ≥ min_size[0] and W ≥ min_size[1], all values finite (skipped inside
    :func:`pair_values_checked`).
    """
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, Tensor):
            raise StereoInputError(f"{name} image must be a torch.Tensor, got {type(image).__name__}")
        if image.dim() != 4:
            raise StereoInputError(
                f"{name} image must have shape (B, {channels}, H, W), got {tuple(image.shape)}; "
                "add a batch dimension with .unsqueeze(0) for a single pair"
            )
        if image.shape[1] != channels:
            raise StereoInputError(
                f"{name} image must have {channels} channels in dim 1, got shape {tuple(image.shape)}; "
                "images are (B, C, H, W): permute HWC arrays with .permute(0, 3, 1, 2)"
            )
        if not torch.is_floating_point(image):
            raise StereoInputError(
                f"{name} image must be floating point (normalised), got {image.dtype}; "
                "use the model's preprocessing (e.g. normalize_images) on uint8 images"
            )
    if left.shape != right.shape:
        raise StereoInputError(
            f"left and right images differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}; "
            "rectified stereo pairs must have the same size"
        )
    if left.device != right.device or left.dtype != right.dtype:
        raise StereoInputError(
            f"left and right images must share device and dtype, got {left.device}/{left.dtype} and "
            f"{right.device}/{right.dtype}"
        )
    height, width = left.shape[-2:]
    if height < min_size[0] or width < min_size[1]:
        raise StereoInputError(
            f"stereo pair of {height}x{width} is smaller than this model's minimum of "
            f"{min_size[0]}x{min_size[1]} (HxW); upsample or pad the images to at least that size"
        )
    if _values_checked.get():
        return
    for name, image in (("left", left), ("right", right)):
        bad = ~torch.isfinite(image)
        if bad.any():
            raise StereoInputError(
                f"{name} image holds {int(bad.sum())} NaN/Inf value(s); replace them (e.g. torch.nan_to_num) "
                "before running the model"
            )


def pad_spatial(tensor: Tensor, size: tuple[int, int], mode: str = "constant") -> Tensor:
    """``tensor`` (..., H, W) padded right/bottom to ``size`` = (H', W') ≥ (H, W): ``"replicate"``
    repeats the last row/column (images, (B, C, H, W) floating), ``"constant"`` fills with zeros/False."""
    pad_h, pad_w = size[0] - tensor.shape[-2], size[1] - tensor.shape[-1]
    if pad_h < 0 or pad_w < 0:
        raise ValueError(f"cannot pad {tuple(tensor.shape[-2:])} to the smaller size {size}")
    if mode == "replicate":
        return F.pad(tensor, (0, pad_w, 0, pad_h), mode="replicate")
    out = tensor.new_zeros((*tensor.shape[:-2], *size))
    out[..., : tensor.shape[-2], : tensor.shape[-1]] = tensor
    return out


def crop_spatial(tensor: Tensor, size: tuple[int, int]) -> Tensor:
    """The top-left ``size`` = (H, W) window of ``tensor`` (..., H', W')."""
    return tensor[..., : size[0], : size[1]]
