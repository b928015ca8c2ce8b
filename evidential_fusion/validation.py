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


def all_hold(flags: Tensor, message: str) -> bool:
    """Whether every element of the bool tensor ``flags`` is True (one host synchronisation).

    While ``torch.compile`` or ``torch.export`` traces, branching on that value would break the graph
    (compile) or stop the export (a data-dependent guard), so there the graph asserts it at run time
    instead (``torch._assert_async``: a RuntimeError with ``message`` when it fails) and this returns
    True: a traced model raises that RuntimeError where an eager one raises the caller's own error.

    Example:
        >>> all_hold(torch.tensor([True, True]), "unused"), all_hold(torch.tensor([True, False]), "unused")
        (True, False)
    """
    if torch.compiler.is_compiling():
        torch._assert_async(flags.all(), message)
        return True
    return bool(flags.all())


@contextmanager
def pair_values_checked() -> Iterator[None]:
    """Inside this block :func:`validate_stereo_pair` skips its pass over the pixel values (a caller,
    e.g. a composition running its branches, has checked them once already); shapes are still checked.
    Under ``torch.compile``/``torch.export`` it does nothing (dynamo cannot trace the context variable):
    there each check is a run-time assertion in the graph, no host synchronisation."""
    if torch.compiler.is_compiling():
        yield
        return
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
    if not torch.compiler.is_compiling() and _values_checked.get():
        return
    finite = torch.stack([torch.isfinite(left).all(), torch.isfinite(right).all()])
    if all_hold(finite, "the stereo pair holds NaN/Inf values; replace them (e.g. torch.nan_to_num) before running "
                        "the model"):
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
