"""The official ELFNet evaluation preprocessing: the core's bit-exact ImageNet normalisation.

``normalize_images(uint8 RGB)`` gives exactly the official model input (see
:mod:`evidential_fusion.data.normalize` for the formula and why the textbook form is not bit-exact).
"""

from evidential_fusion.data.normalize import IMAGENET_MEAN, IMAGENET_STD, normalize_images

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "normalize_images"]
