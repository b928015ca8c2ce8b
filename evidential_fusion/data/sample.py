"""The one sample type every reader, generator and transform in :mod:`evidential_fusion.data` uses.

Conventions (all arrays are NumPy, pixel-indexed ``[row, column]``, top-left origin):

* ``left``, ``right``: (H, W, 3) RGB images. Readers and the synthetic generator give ``uint8``;
  float32 on the same 0–255 scale is accepted everywhere too, and transforms keep the dtype.
* ``disparity``: (H, W) float32 left-view disparity in pixels, ``x_right = x_left − d`` (d ≥ 0). Where
  ``valid`` is False the value is 0 (never inf/NaN, so it can go straight into a loss).
* ``valid``: (H, W) bool, True where ground truth exists (Middlebury: finite; KITTI: code > 0).
* ``occlusion``: (H, W) bool or None. True where the left pixel is not seen by the right camera —
  hidden behind a nearer surface or falling outside the right image (``x − d < 0``). None = unknown.
* ``disparity_right``/``valid_right``/``occlusion_right``: the same for the right view, where the
  dataset has it (rendered datasets, Middlebury, the synthetic scenes); needed for the flip-and-swap augmentation.
* ``disparity``/``valid`` are None for splits without ground truth (benchmark test sets).
* ``meta``: free-form dict (``dataset``, ``name``, file paths, calibration, ...).

:meth:`StereoSample.to_tensors` and :func:`collate_stereo` produce the torch view used by models:
``left``/``right`` (B, 3, H, W) float32, and the ground truth under the field names: ``disparity``
(B, H, W) float32, ``valid``, ``occlusion``, ``occlusion_right`` (B, H, W) bool, ... A model's input
contract maps the keywords its forward accepts onto these fields
(:attr:`evidential_fusion.contract.InputContract.ground_truth_inputs`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..contract import DEFAULT_MEAN, DEFAULT_STD, GROUND_TRUTH_FIELDS
from .normalize import normalize_images

_IMAGE_FIELDS = ("left", "right")
_MAP_FIELDS = GROUND_TRUTH_FIELDS
_BOOL_FIELDS = ("valid", "occlusion", "valid_right", "occlusion_right")


@dataclass
class StereoSample:
    """A rectified stereo pair with its (optional) ground truth; see the module docstring."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray | None = None
    valid: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    disparity_right: np.ndarray | None = None
    valid_right: np.ndarray | None = None
    occlusion_right: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    @property
    def height(self) -> int:
        return int(self.left.shape[0])

    @property
    def width(self) -> int:
        return int(self.left.shape[1])

    def validate(self) -> StereoSample:
        """Check shapes and dtypes; raise ``ValueError`` naming the offending field."""
        for name in _IMAGE_FIELDS:
            image = getattr(self, name)
            if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
                shape = getattr(image, "shape", type(image).__name__)
                raise ValueError(f"StereoSample.{name} must be an (H, W, 3) array, got {shape}")
            if image.dtype not in (np.uint8, np.float32):
                raise ValueError(f"StereoSample.{name} must be uint8 or float32, got {image.dtype}")
        if self.right.shape != self.left.shape:
            raise ValueError(f"left {self.left.shape} and right {self.right.shape} differ in shape")
        size = self.left.shape[:2]
        for name in _MAP_FIELDS:
            value = getattr(self, name)
            if value is None:
                continue
            if not isinstance(value, np.ndarray) or value.shape != size:
                shape = getattr(value, "shape", type(value).__name__)
                raise ValueError(f"StereoSample.{name} must be an array of shape {size}, got {shape}")
            expected = np.bool_ if name in _BOOL_FIELDS else np.float32
            if value.dtype != expected:
                raise ValueError(f"StereoSample.{name} must be {np.dtype(expected)}, got {value.dtype}")
        if (self.disparity is None) != (self.valid is None):
            raise ValueError("StereoSample.disparity and .valid must be given together")
        if (self.disparity_right is None) != (self.valid_right is None):
            raise ValueError("StereoSample.disparity_right and .valid_right must be given together")
        return self

    def replace(self, **changes: Any) -> StereoSample:
        """A copy with some fields replaced (``meta`` is copied shallowly, never shared)."""
        changes.setdefault("meta", dict(self.meta))
        return dataclasses.replace(self, **changes)

    def to_tensors(
        self,
        normalize: bool = True,
        mean: Sequence[float] = DEFAULT_MEAN,
        std: Sequence[float] = DEFAULT_STD,
    ) -> dict[str, Any]:
        """Torch view of one sample (no batch dimension).

        Args:
            normalize: normalise the images with ``mean`` and ``std`` (per channel on 0–1 RGB; the
            defaults are the contract module's, :data:`~evidential_fusion.contract.DEFAULT_MEAN`),
            bit-exactly (:func:`~.normalize.normalize_images`); else ``x/255``.

        Returns:
            ``left``/``right``: (3, H, W) float32; ``disparity``/``disparity_right``: (H, W) float32;
            ``valid``/``occlusion``/``valid_right``/``occlusion_right``: (H, W) bool; ``meta``: the
            dict. Absent fields are left out.

        Example:
            >>> sample = StereoSample(np.zeros((2, 3, 3), np.uint8), np.zeros((2, 3, 3), np.uint8),
            ...                       np.ones((2, 3), np.float32), np.ones((2, 3), bool))
            >>> sorted(sample.to_tensors())
            ['disparity', 'left', 'meta', 'right', 'valid']
        """
        out: dict[str, Any] = {name: _image_to_tensor(getattr(self, name), normalize, mean, std)
                               for name in _IMAGE_FIELDS}
        for name in _MAP_FIELDS:
            value = getattr(self, name)
            if value is not None:
                out[name] = torch.from_numpy(np.ascontiguousarray(value))
        out["meta"] = self.meta
        return out


def _image_to_tensor(image: np.ndarray, normalize: bool, mean: Sequence[float], std: Sequence[float]) -> Tensor:
    tensor = torch.from_numpy(np.ascontiguousarray(image))
    if normalize:
        return normalize_images(tensor, mean, std)[0]
    return tensor.permute(2, 0, 1).float() / 255.0


def collate_stereo(samples: Sequence[StereoSample], normalize: bool = True, mean: Sequence[float] = DEFAULT_MEAN,
                   std: Sequence[float] = DEFAULT_STD) -> dict[str, Any]:
    """``collate_fn`` for a ``DataLoader`` over :class:`StereoSample`: stack into a batch dict, the
    images normalised with ``mean`` and ``std`` (as :meth:`StereoSample.to_tensors`; a model's own
    are its input contract's).

    All samples must share one size (crop them first). A ground-truth key is included only when
    every sample has it. ``meta`` becomes a list of dicts.

    Returns:
        ``left``/``right`` (B, 3, H, W) float32, ``disparity`` (B, H, W) float32, masks (B, H, W)
        bool, ``meta`` list.

    Example:
        >>> pair = np.zeros((2, 3, 3), np.uint8)
        >>> batch = collate_stereo([StereoSample(pair, pair, np.ones((2, 3), np.float32), np.ones((2, 3), bool))] * 2)
        >>> batch["left"].shape, batch["disparity"].shape
        (torch.Size([2, 3, 2, 3]), torch.Size([2, 2, 3]))
    """
    if not samples:
        raise ValueError("collate_stereo needs at least one sample")
    sizes = {s.left.shape[:2] for s in samples}
    if len(sizes) != 1:
        raise ValueError(f"cannot batch samples of different sizes {sorted(sizes)}; crop or resize them first")
    views = [s.to_tensors(normalize=normalize, mean=mean, std=std) for s in samples]
    batch: dict[str, Any] = {}
    keys = [k for k in views[0] if k != "meta"]
    for key in keys:
        if all(key in v for v in views):
            batch[key] = torch.stack([v[key] for v in views])
    batch["meta"] = [v["meta"] for v in views]
    return batch
