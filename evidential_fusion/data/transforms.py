"""Seeded stereo augmentations that keep the ground truth consistent with the images.

Every transform is a callable ``transform(sample, rng) -> sample`` taking a :class:`StereoSample` and a
``numpy.random.Generator`` (an int seed or None is also accepted); it never touches global random
state, so a seed reproduces the result exactly. Inputs are not modified. Photometric transforms keep
the image dtype (uint8 results are rounded and clipped to [0, 255]).

The photometric and geometric training recipe of Lou et al. 2023 and Li et al. 2021 is
:func:`flip_shift_colour_augmentation`: flip with left/right swap, random crop, a small shift/rotation
of the right image, an asymmetric colour shift, then either Gaussian noise or brightness/contrast.
:func:`crop_colour_augmentation` is the recipe for data without right-view ground truth (no flip).

A model's input contract names its recipe declaratively, by a name of :data:`AUGMENTATIONS` and a crop
(:class:`~evidential_fusion.contract.TrainingAugmentation`); :func:`training_augmentation` builds it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from evidential_fusion.data.geometry import left_out_of_view, right_out_of_view
from evidential_fusion.data.sample import StereoSample

Transform = Callable[[StereoSample, np.random.Generator], StereoSample]
Seed = np.random.Generator | int | None


def _generator(rng: Seed) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _check_probability(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value}")


def _restore_dtype(image: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype == np.uint8:
        return np.rint(np.clip(image, 0.0, 255.0)).astype(np.uint8)
    return np.clip(image, 0.0, 255.0).astype(dtype, copy=False)


# ----------------------------------------------------------------------------- composition
@dataclass
class Compose:
    """Apply ``transforms`` in order with one shared generator."""

    transforms: Sequence[Transform]

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        rng = _generator(rng)
        for transform in self.transforms:
            sample = transform(sample, rng)
        return sample


@dataclass
class OneOf:
    """Apply exactly one of ``transforms``, picked with ``weights`` (uniform by default)."""

    transforms: Sequence[Transform]
    weights: Sequence[float] | None = None

    def __post_init__(self) -> None:
        if not self.transforms:
            raise ValueError("OneOf needs at least one transform")
        if self.weights is not None and len(self.weights) != len(self.transforms):
            raise ValueError("OneOf weights must match the transforms one to one")

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        rng = _generator(rng)
        p = None
        if self.weights is not None:
            total = float(sum(self.weights))
            p = [w / total for w in self.weights]
        choice = int(rng.choice(len(self.transforms), p=p))
        return self.transforms[choice](sample, rng)


# ----------------------------------------------------------------------------- geometry
def _crop(array: np.ndarray | None, y0: int, x0: int, height: int, width: int) -> np.ndarray | None:
    return None if array is None else np.ascontiguousarray(array[y0:y0 + height, x0:x0 + width])


def _pad(array: np.ndarray | None, height: int, width: int) -> np.ndarray | None:
    if array is None:
        return None
    extra = [(0, height - array.shape[0]), (0, width - array.shape[1])] + [(0, 0)] * (array.ndim - 2)
    return np.pad(array, extra, mode="constant", constant_values=0)


def pad_to(sample: StereoSample, height: int, width: int) -> StereoSample:
    """Zero-pad at the bottom and right to at least ``height × width``; padding has ``valid = False``.

    Padding on those sides moves no pixel, so disparities are unchanged.
    """
    height, width = max(height, sample.height), max(width, sample.width)
    if (height, width) == (sample.height, sample.width):
        return sample
    fields = ("left", "right", "disparity", "valid", "occlusion", "disparity_right", "valid_right", "occlusion_right")
    return sample.replace(**{name: _pad(getattr(sample, name), height, width) for name in fields})


@dataclass
class PadTo:
    """Transform form of :func:`pad_to`: pad samples smaller than ``height × width`` (invalid padding), e.g.
    to a model's minimum input size; larger samples pass unchanged."""

    height: int
    width: int

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        return pad_to(sample, self.height, self.width)


def _mark_out_of_view(sample: StereoSample) -> StereoSample:
    """Add pixels whose match left the image (after a crop) to the known occlusion masks."""
    changes = {}
    if sample.occlusion is not None and sample.disparity is not None:
        changes["occlusion"] = sample.occlusion | (left_out_of_view(sample.disparity) & sample.valid)
    if sample.occlusion_right is not None and sample.disparity_right is not None:
        changes["occlusion_right"] = sample.occlusion_right | (
            right_out_of_view(sample.disparity_right) & sample.valid_right)
    return sample.replace(**changes) if changes else sample


@dataclass
class RandomCrop:
    """Crop ``height × width`` at a uniformly random position (any offset, not a fixed corner).

    Both images are cut at the same columns, so disparities are unchanged; pixels whose match falls
    outside the crop are added to the known occlusion masks. Images smaller than the crop are
    zero-padded first (``valid = False`` there) when ``pad_if_smaller``, else rejected.
    ``meta['crop']`` records ``(y0, x0, height, width)`` in the (padded) input.
    """

    height: int
    width: int
    pad_if_smaller: bool = True

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"crop size must be positive, got {self.height}x{self.width}")

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        rng = _generator(rng)
        if sample.height < self.height or sample.width < self.width:
            if not self.pad_if_smaller:
                raise ValueError(f"cannot crop {self.height}x{self.width} from a "
                                 f"{sample.height}x{sample.width} image (pad_if_smaller=False)")
            sample = pad_to(sample, self.height, self.width)
        y0 = int(rng.integers(0, sample.height - self.height + 1))
        x0 = int(rng.integers(0, sample.width - self.width + 1))
        fields = ("left", "right", "disparity", "valid", "occlusion", "disparity_right", "valid_right",
                  "occlusion_right")
        cropped = sample.replace(**{name: _crop(getattr(sample, name), y0, x0, self.height, self.width)
                                    for name in fields})
        cropped.meta["crop"] = (y0, x0, self.height, self.width)
        return _mark_out_of_view(cropped)


def _flip(array: np.ndarray | None) -> np.ndarray | None:
    return None if array is None else np.ascontiguousarray(array[:, ::-1])


@dataclass
class HorizontalFlipSwap:
    """With probability ``p``, mirror both images and swap them (the mirrored right image becomes the
    left one), so that disparities stay positive; the ground truth of the two views swaps too.

    Needs right-view ground truth when the sample has left-view ground truth. Without it,
    ``missing_right="error"`` raises and ``"skip"`` leaves the sample unchanged.
    """

    p: float = 0.5
    missing_right: str = "error"

    def __post_init__(self) -> None:
        _check_probability("p", self.p)
        if self.missing_right not in ("error", "skip"):
            raise ValueError(f"missing_right must be 'error' or 'skip', got {self.missing_right!r}")

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        rng = _generator(rng)
        if not rng.random() < self.p:
            return sample
        if sample.disparity is not None and sample.disparity_right is None:
            if self.missing_right == "skip":
                return sample
            raise ValueError("HorizontalFlipSwap needs right-view ground truth (disparity_right); this dataset "
                             "has none — drop the flip or pass missing_right='skip'")
        flipped = sample.replace(
            left=_flip(sample.right), right=_flip(sample.left),
            disparity=_flip(sample.disparity_right), valid=_flip(sample.valid_right),
            occlusion=_flip(sample.occlusion_right),
            disparity_right=_flip(sample.disparity), valid_right=_flip(sample.valid),
            occlusion_right=_flip(sample.occlusion),
        )
        flipped.meta["flipped"] = not sample.meta.get("flipped", False)
        return flipped


@dataclass
class RightShiftRotate:
    """Perturb the rectification: rotate the right image by up to ``max_rotation`` degrees about its
    centre and shift it vertically by up to ``max_shift`` px (with probability ``p``).

    The left-view ground truth is kept as it is (the network should learn to tolerate the error); the
    right-view ground truth is moved with the image (nearest neighbour, ``valid_right = False`` where
    it leaves the frame) so the two stay aligned.
    """

    max_shift: float = 1.5
    max_rotation: float = 0.2
    p: float = 1.0

    def __post_init__(self) -> None:
        _check_probability("p", self.p)

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        rng = _generator(rng)
        if not rng.random() < self.p:
            return sample
        shift = float(rng.uniform(-self.max_shift, self.max_shift))
        angle = float(rng.uniform(-self.max_rotation, self.max_rotation))
        size = (sample.width, sample.height)
        matrix = cv2.getRotationMatrix2D(((sample.width - 1) / 2, (sample.height - 1) / 2), angle, 1.0)
        matrix[1, 2] += shift
        right = cv2.warpAffine(sample.right.astype(np.float32), matrix, size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        changes = {"right": _restore_dtype(right.reshape(sample.right.shape), sample.right.dtype)}

        def move(array: np.ndarray) -> np.ndarray:
            moved = cv2.warpAffine(array.astype(np.float32), matrix, size, flags=cv2.INTER_NEAREST,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            return moved

        if sample.disparity_right is not None:
            changes["disparity_right"] = move(sample.disparity_right)
            changes["valid_right"] = move(sample.valid_right) > 0.5
        if sample.occlusion_right is not None:
            changes["occlusion_right"] = move(sample.occlusion_right) > 0.5
        out = sample.replace(**changes)
        out.meta["right_shift_rotate"] = (shift, angle)
        return out


# ----------------------------------------------------------------------------- photometric
@dataclass
class _Photometric:
    """Base of image-only transforms: same parameters for both views unless, with probability
    ``p_asym``, the right view draws its own."""

    p: float = 1.0
    p_asym: float = 0.0

    def __post_init__(self) -> None:
        _check_probability("p", self.p)
        _check_probability("p_asym", self.p_asym)

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...]):  # pragma: no cover - abstract
        raise NotImplementedError

    def apply(self, image: np.ndarray, params) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, sample: StereoSample, rng: Seed = None) -> StereoSample:
        rng = _generator(rng)
        if not rng.random() < self.p:
            return sample
        left_params = self.draw(rng, sample.left.shape)
        right_params = self.draw(rng, sample.right.shape) if rng.random() < self.p_asym else left_params
        left = self.apply(sample.left.astype(np.float32), left_params)
        right = self.apply(sample.right.astype(np.float32), right_params)
        return sample.replace(left=_restore_dtype(left, sample.left.dtype),
                              right=_restore_dtype(right, sample.right.dtype))


@dataclass
class GaussianNoise(_Photometric):
    """Add N(0, σ²) noise per pixel and channel, σ uniform in ``sigma_range`` (0–255 scale).

    The defaults match the official recipe (variance 10–50, independent noise for the right view).
    """

    sigma_range: tuple[float, float] = (math.sqrt(10.0), math.sqrt(50.0))
    p_asym: float = 1.0

    def draw(self, rng, shape):
        sigma = float(rng.uniform(*self.sigma_range))
        return rng.standard_normal(shape, dtype=np.float32) * np.float32(sigma)

    def apply(self, image, params):
        return image + params


@dataclass
class BrightnessContrast(_Photometric):
    """``x·(1 + c) + 255·b`` with contrast change c ∈ ±``contrast`` and brightness b ∈ ±``brightness``."""

    brightness: float = 0.1
    contrast: float = 0.1
    p_asym: float = 0.5

    def draw(self, rng, shape):
        return 1.0 + float(rng.uniform(-self.contrast, self.contrast)), 255.0 * float(
            rng.uniform(-self.brightness, self.brightness))

    def apply(self, image, params):
        gain, offset = params
        return image * np.float32(gain) + np.float32(offset)


@dataclass
class ColourShift(_Photometric):
    """Add a per-channel constant drawn from ±``shift`` (0–255 scale); asymmetric with ``p_asym``."""

    shift: float = 20.0
    p_asym: float = 0.3

    def draw(self, rng, shape):
        return rng.uniform(-self.shift, self.shift, size=3).astype(np.float32)

    def apply(self, image, params):
        return image + params


# ----------------------------------------------------------------------------- recipes
def flip_shift_colour_augmentation(crop: tuple[int, int] | None = None) -> Compose:
    """The photometric and geometric stereo training recipe of Lou et al. 2023 / Li et al. 2021: flip
    with left/right swap (p = 0.5), a random ``crop`` (H, W) (``None`` keeps the full frame), a small
    shift and rotation of the right image, an asymmetric colour shift, then Gaussian noise or
    brightness/contrast. It needs the right view's ground truth for the swap (where a sample has it).

    Example:
        >>> import numpy as np
        >>> from evidential_fusion.data.sample import StereoSample
        >>> image = np.random.default_rng(0).integers(0, 255, (40, 60, 3), dtype=np.uint8)
        >>> sample = StereoSample(image, image, np.full((40, 60), 2.0, np.float32), np.ones((40, 60), bool))
        >>> flip_shift_colour_augmentation((32, 40))(sample, 0).left.shape
        (32, 40, 3)
    """
    steps: list[Transform] = [HorizontalFlipSwap(p=0.5)]
    if crop is not None:
        steps.append(RandomCrop(*crop))
    steps += [
        RightShiftRotate(max_shift=1.5, max_rotation=0.2),
        ColourShift(shift=20.0, p_asym=0.3),
        OneOf([GaussianNoise(p_asym=1.0), BrightnessContrast(p_asym=0.5)]),
    ]
    return Compose(steps)


def crop_colour_augmentation(crop: tuple[int, int] | None = None) -> Compose:
    """A random ``crop`` (H, W) anywhere (``None``: the full frame) plus asymmetric colour and
    brightness/contrast changes; no flip, so data without right-view ground truth (KITTI) can use it.

    Example:
        >>> import numpy as np
        >>> from evidential_fusion.data.sample import StereoSample
        >>> image = np.zeros((40, 60, 3), np.uint8)
        >>> crop_colour_augmentation((16, 16))(StereoSample(image, image), 0).left.shape
        (16, 16, 3)
    """
    steps: list[Transform] = [] if crop is None else [RandomCrop(*crop)]
    return Compose([*steps, ColourShift(shift=20.0, p_asym=0.5), BrightnessContrast(p_asym=0.5)])


def kitti_training_augmentation(crop: tuple[int, int] = (256, 512)) -> Compose:
    """KITTI fine-tuning: :func:`crop_colour_augmentation` with a random crop (default 256×512)."""
    return crop_colour_augmentation(crop)


#: ``name → factory(crop) -> transform``: the recipes an input contract may name.
AUGMENTATIONS: dict[str, Callable[[tuple[int, int] | None], Transform]] = {
    "flip_shift_colour": flip_shift_colour_augmentation,
    "crop_colour": crop_colour_augmentation,
}


def register_augmentation(name: str, factory: Callable[[tuple[int, int] | None], Transform]) -> None:
    """Add a recipe ``factory(crop) -> transform`` under ``name`` (a name registered twice is an error).

    Example:
        >>> register_augmentation("doc_nothing", lambda crop: Compose([]))
        >>> type(training_augmentation("doc_nothing")).__name__
        'Compose'
        >>> del AUGMENTATIONS["doc_nothing"]
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"an augmentation name is a non-empty string, got {name!r}")
    if name in AUGMENTATIONS:
        raise ValueError(f"an augmentation named {name!r} is already registered")
    AUGMENTATIONS[name] = factory


def training_augmentation(name: str, crop: tuple[int, int] | None = None) -> Transform:
    """The recipe registered as ``name`` with its random ``crop`` (H, W) (``None``: the full frame).

    Raises:
        ValueError: no recipe has that name.

    Example:
        >>> training_augmentation("flip_shift_colour", (64, 96)).transforms[1]
        RandomCrop(height=64, width=96, pad_if_smaller=True)
    """
    if name not in AUGMENTATIONS:
        raise ValueError(f"no training augmentation named {name!r}; registered: {', '.join(sorted(AUGMENTATIONS))}")
    return AUGMENTATIONS[name](crop)
