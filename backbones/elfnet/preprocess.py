"""The official ELFNet evaluation preprocessing: the core's bit-exact normalisation with ImageNet's mean
and standard deviation, ELFNet's input contract (:mod:`evidential_fusion_backbones.common.contracts`).

``normalize_images(uint8 RGB)`` gives exactly the official model input (see
:mod:`evidential_fusion.data.normalize` for the formula and why the textbook form is not bit-exact).
"""

from __future__ import annotations

import numpy as np
from torch import Tensor

from evidential_fusion.contract import IMAGENET_MEAN, IMAGENET_STD
from evidential_fusion.data.normalize import normalize_images as normalize_with

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "normalize_images"]


def normalize_images(images: Tensor | np.ndarray) -> Tensor:
    """(H, W, 3), (B, H, W, 3) or (B, 3, H, W) uint8 RGB → (B, 3, H, W) float32, normalised with
    ImageNet's mean and standard deviation as the official ELFNet code does.

    Example:
        >>> batch = normalize_images(np.zeros((4, 5, 3), np.uint8))
        >>> batch.shape, round(float(batch[0, 0, 0, 0]), 4)
        (torch.Size([1, 3, 4, 5]), -2.1179)
    """
    return normalize_with(images, IMAGENET_MEAN, IMAGENET_STD)
