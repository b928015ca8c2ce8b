"""Input handling shared by the metrics: tensors or arrays, (H, W) or (B, H, W), masks."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

ArrayLike = Tensor | np.ndarray


def as_batch(value: ArrayLike, name: str) -> Tensor:
    """``value`` as a (B, H, W) tensor (a torch view where possible; NumPy arrays are wrapped).

    Accepts (H, W), (B, H, W) and (B, 1, H, W).
    """
    tensor = torch.as_tensor(value)
    if tensor.dim() == 2:
        tensor = tensor.unsqueeze(0)
    elif tensor.dim() == 4 and tensor.shape[1] == 1:
        tensor = tensor[:, 0]
    if tensor.dim() != 3:
        raise ValueError(f"{name} must be (H, W), (B, H, W) or (B, 1, H, W), got shape {tuple(tensor.shape)}")
    return tensor


def as_mask(mask: ArrayLike, like: Tensor) -> Tensor:
    """``mask`` as a (B, H, W) bool tensor on ``like``'s device, checked against ``like``'s shape."""
    mask_t = as_batch(mask, "mask").to(device=like.device)
    if mask_t.dtype != torch.bool:
        raise ValueError(f"mask must be boolean, got {mask_t.dtype}")
    if mask_t.shape != like.shape:
        raise ValueError(f"mask shape {tuple(mask_t.shape)} differs from {tuple(like.shape)}")
    return mask_t


def evaluation_mask(target: Tensor, mask: ArrayLike | None) -> Tensor:
    """(B, H, W) bool: the given ``mask`` (all True if None) AND a finite target."""
    keep = torch.isfinite(target)
    return keep if mask is None else keep & as_mask(mask, target)


def check_same_shape(**tensors: Tensor) -> None:
    shapes = {name: tuple(t.shape) for name, t in tensors.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"shapes differ: {shapes}")
