"""Stereo pairs made from single real photographs, with exact ground truth (after Watson et al., "Learning
Stereo from Single Images", ECCV 2020, without their monocular depth network).

One scene, in four steps, all drawn from one seeded generator:

1. **Content.** A random crop of one photograph of the bank (:mod:`.photos`), flipped or not, becomes
   the whole left view, wider on the right by the disparity range so the right camera sees real content
   at its right border.
2. **Disparity.** The crop is split into regions along its own edges (Felzenszwalb's graph
   segmentation, from scikit-image). A *layout* surface spans the scene (a ground-like ramp, nearer
   towards the bottom, a tilted wall or a slanted plane, with a few smooth bumps). Each region either
   lies on the layout (no depth edge at its border) or, with ``object_probability``, stands out of it as
   an object: a slanted plane, and sometimes a curved (paraboloid) cap, nearer than the layout at its
   centre. Depth edges therefore follow the photograph's edges; disparities cover the model's range as
   a near and a far plane drawn per scene (``near_fraction``, ``far_fraction``).
3. **Right view.** The left view is forward-warped with a z-buffer (:mod:`.forward_warp`) at
   ``oversample`` times the resolution and reduced with area averaging, so both views pass through the
   same resampling; disoccluded holes show the hidden far surface's mirrored texture.
4. **Camera differences.** Each view gets its own exposure, colour balance, gamma, blur and sensor noise.

Ground truth: ``disparity`` (dense, ``valid`` all True) and ``occlusion`` of the left view; the right
view's ``disparity_right``/``valid_right`` (False in disocclusions) and ``occlusion_right`` (the
disoccluded pixels), computed at the output resolution.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from torch.utils.data import Dataset

from .forward_warp import fill_disocclusions, left_occlusion, render_right_view
from .optional import import_optional
from .photos import Photo, load_photo_bank, split_of
from .sample import StereoSample

SPLITS = ("train", "held_out", "all")


@dataclass(frozen=True)
class PhotoSceneConfig:
    """Parameters of :func:`generate_photo_scene` (sizes and disparities in output pixels).

    Attributes:
        height, width: output size.
        max_disparity: every disparity stays below this (the model's range).
        near_fraction: range of the nearest disparity of a scene, as a share of ``max_disparity``.
        far_fraction: range of the farthest disparity, as a share of the nearest.
        regions: range of the number of regions the segmentation aims at.
        object_probability: chance that a region stands out of the layout as an object.
        max_slant: bound on an object plane's ``|∂d/∂x|`` and ``|∂d/∂y|`` (px per px).
        curved_probability: chance that an object is curved (a paraboloid cap over its plane).
        oversample: resolution factor of the forward warp (1 = warp at the output size).
        sources: photograph sources (see :data:`~.photos.PHOTO_SOURCES`).
        split: ``"train"``, ``"held_out"`` (the photographs :func:`~.photos.split_of` holds out) or ``"all"``.
        exposure: bound of each view's log exposure gain.
        colour: bound of each view's per-channel gain deviation.
        gamma: bound of each view's log gamma.
        noise: upper bound of each view's Gaussian noise σ (0–255 scale).
        blur: upper bound of each view's Gaussian blur σ (px).
    """

    height: int = 256
    width: int = 512
    max_disparity: float = 64.0
    near_fraction: tuple[float, float] = (0.4, 0.95)
    far_fraction: tuple[float, float] = (0.1, 0.6)
    regions: tuple[int, int] = (20, 80)
    object_probability: float = 0.35
    max_slant: float = 0.15
    curved_probability: float = 0.4
    oversample: int = 2
    sources: tuple[str, ...] = ("skimage", "oakd", "mate")
    split: str = "train"
    exposure: float = 0.15
    colour: float = 0.05
    gamma: float = 0.1
    noise: float = 3.0
    blur: float = 0.7

    def __post_init__(self) -> None:
        if self.height < 16 or self.width < 16:
            raise ValueError(f"image size must be at least 16x16, got {self.height}x{self.width}")
        if not self.max_disparity > 1:
            raise ValueError(f"max_disparity must be > 1 px, got {self.max_disparity}")
        for name in ("near_fraction", "far_fraction"):
            low, high = getattr(self, name)
            if not 0 < low <= high <= 1:
                raise ValueError(f"{name} must satisfy 0 < low <= high <= 1, got {(low, high)}")
        if not 1 <= self.regions[0] <= self.regions[1]:
            raise ValueError(f"regions must be an increasing range of counts >= 1, got {self.regions}")
        for name in ("object_probability", "curved_probability"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.max_slant < 0.5:
            raise ValueError(f"max_slant must be in [0, 0.5), got {self.max_slant}")
        if self.oversample < 1:
            raise ValueError(f"oversample must be >= 1, got {self.oversample}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        for name in ("exposure", "colour", "gamma", "noise", "blur"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def margin(self) -> int:
        """Columns the scene extends right of the left view (the right camera sees them)."""
        return math.ceil(self.max_disparity) + 2


def photos_for(config: PhotoSceneConfig) -> tuple[Photo, ...]:
    """The photographs a configuration draws from (its sources, restricted to its split)."""
    bank = load_photo_bank(tuple(config.sources))
    chosen = bank if config.split == "all" else tuple(p for p in bank if split_of(p.key) == config.split)
    if not chosen:
        raise ValueError(f"no photograph of {config.sources} is in split {config.split!r}")
    return chosen


# ----------------------------------------------------------------------------- content
def _crop(rng: np.random.Generator, photo: np.ndarray, height: int, width: int) -> np.ndarray:
    """A random crop of aspect width:height, 55–100 % of the largest one, resized to (height, width) float32
    (area averaging when shrinking, so the crop is not aliased)."""
    photo_h, photo_w = photo.shape[:2]
    largest = min(photo_h, photo_w * height / width)
    crop_h = max(2, round(largest * float(rng.uniform(0.55, 1.0))))
    crop_w = min(photo_w, max(2, round(crop_h * width / height)))
    top = int(rng.integers(0, photo_h - crop_h + 1))
    left = int(rng.integers(0, photo_w - crop_w + 1))
    patch = photo[top:top + crop_h, left:left + crop_w].astype(np.float32)
    interpolation = cv2.INTER_AREA if crop_w > width else cv2.INTER_LINEAR
    return cv2.resize(patch, (width, height), interpolation=interpolation).reshape(height, width, -1)


def _segment(rng: np.random.Generator, image: np.ndarray, regions: tuple[int, int]) -> np.ndarray:
    """(H, W) int region labels 0..R−1 along the image's edges (Felzenszwalb), about ``regions`` of them."""
    segmentation = import_optional("skimage.segmentation", extra="sample", feature="the photo-based scenes")
    target = int(rng.integers(regions[0], regions[1] + 1))
    min_size = max(16, image.shape[0] * image.shape[1] // target)
    labels = segmentation.felzenszwalb(image / 255.0, scale=float(rng.uniform(50, 400)), sigma=0.8, min_size=min_size)
    return labels.astype(np.int64)


# ----------------------------------------------------------------------------- disparity
@dataclass
class _Surfaces:
    """Per-region analytic surfaces over (x, y) in output pixels: the layout plus each object's own."""

    near: float
    far: float
    layout: Callable[[np.ndarray, np.ndarray], np.ndarray]
    objects: dict[int, tuple[float, float, float, float, float, float, float]] = field(default_factory=dict)

    def disparity(self, labels: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(H, W) float64 disparity of each pixel's region at the points (x, y)."""
        out = self.layout(x, y)
        for label, (a, b, c, cx, cy, cap, radius) in self.objects.items():
            inside = labels == label
            xs, ys = x[inside], y[inside]
            plane = a + b * (xs - cx) + c * (ys - cy)
            bulge = cap * np.clip(1 - ((xs - cx) ** 2 + (ys - cy) ** 2) / radius**2, 0, None)
            out[inside] = plane + bulge
        return np.clip(out, self.far * 0.5, self.near)


def _layout(rng: np.random.Generator, width: int, height: int, near: float, far: float):
    """A scene-wide surface from ``far`` to about ``near``: ground-like ramp, tilted wall or slanted plane,
    plus up to three smooth Gaussian bumps; returns a function of (x, y)."""
    kind = rng.choice(3, p=[0.6, 0.25, 0.15])
    top = float(rng.uniform(far, far + 0.3 * (near - far)))
    if kind == 0:  # ground-like: nearer towards the bottom, with a little side tilt
        bottom = float(rng.uniform(top + 0.3 * (near - top), near))
        power = float(rng.uniform(0.7, 2.0))
        tilt = float(rng.uniform(-0.15, 0.15)) * (near - far)
        base = lambda x, y: top + (bottom - top) * np.clip(y / height, 0, 1) ** power + tilt * (x / width - 0.5)  # noqa: E731
    elif kind == 1:  # a wall, tilted about the vertical axis
        tilt = float(rng.uniform(-0.4, 0.4)) * (near - far)
        base = lambda x, y: top + 0.1 * (near - far) + tilt * (x / width - 0.5) + 0 * y  # noqa: E731
    else:  # any slanted plane
        gx, gy = rng.uniform(-0.5, 0.5, 2) * (near - far)
        base = lambda x, y: top + 0.25 * (near - far) + gx * (x / width - 0.5) + gy * (y / height - 0.5)  # noqa: E731
    bumps = [(float(rng.uniform(0, width)), float(rng.uniform(0, height)), float(rng.uniform(0.1, 0.35)) * height,
              float(rng.uniform(-0.1, 0.15)) * (near - far)) for _ in range(int(rng.integers(0, 4)))]

    def layout(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = base(x, y).astype(np.float64)
        for bx, by, spread, amplitude in bumps:
            out = out + amplitude * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * spread**2))
        return np.clip(out, far, near)

    return layout


def _surfaces(rng: np.random.Generator, config: PhotoSceneConfig, labels: np.ndarray) -> _Surfaces:
    height, width = labels.shape
    near = config.max_disparity * float(rng.uniform(*config.near_fraction))
    far = near * float(rng.uniform(*config.far_fraction))
    surfaces = _Surfaces(near, far, _layout(rng, width, height, near, far))
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    count = np.bincount(labels.ravel())
    cx_all = np.bincount(labels.ravel(), xs.ravel()) / np.maximum(count, 1)
    cy_all = np.bincount(labels.ravel(), ys.ravel()) / np.maximum(count, 1)
    for label in range(count.shape[0]):
        chosen = rng.random() < config.object_probability
        slant = rng.uniform(-config.max_slant, config.max_slant, 2)
        curved = rng.random() < config.curved_probability
        lift_share = float(rng.uniform(0.05, 1.0))
        if not chosen or count[label] == 0:
            continue
        cx, cy = float(cx_all[label]), float(cy_all[label])
        ground = float(surfaces.layout(np.array([cx]), np.array([cy]))[0])
        centre = ground + max(1.0, lift_share * (near - ground))
        radius = max(2.0, math.sqrt(count[label] / math.pi) * 1.5)
        b, c = (float(v) * min(1.0, 0.5 * (near - far) / (config.max_slant * radius + 1e-9)) for v in slant)
        cap = float(rng.uniform(0.05, 0.25)) * min(radius, near - centre + 1.0) if curved else 0.0
        surfaces.objects[label] = (min(centre, near), b, c, cx, cy, cap, radius)
    return surfaces


# ----------------------------------------------------------------------------- camera
def _camera(rng: np.random.Generator, image: np.ndarray, config: PhotoSceneConfig) -> np.ndarray:
    """One view's exposure, colour balance, gamma, blur and noise; float32 in, uint8 out."""
    gain = math.exp(float(rng.uniform(-config.exposure, config.exposure)))
    balance = 1 + rng.uniform(-config.colour, config.colour, 3).astype(np.float32)
    gamma = math.exp(float(rng.uniform(-config.gamma, config.gamma)))
    sigma_blur = float(rng.uniform(0, config.blur))
    sigma_noise = float(rng.uniform(0, config.noise))
    out = np.clip(image * (gain * balance) / 255.0, 0, 1) ** gamma * 255.0
    if sigma_blur > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), sigma_blur)
    out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(sigma_noise)
    return np.rint(np.clip(out, 0, 255)).astype(np.uint8)


# ----------------------------------------------------------------------------- scene
def _grid(height: int, width: int, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates of a ``factor``-times finer grid, in output pixels."""
    ys, xs = np.mgrid[0:height * factor, 0:width * factor].astype(np.float64)
    return (xs + 0.5) / factor - 0.5, (ys + 0.5) / factor - 0.5


def generate_photo_scene(config: PhotoSceneConfig | None = None, seed: int | np.random.Generator | None = 0,
                         photos: Sequence[Photo] | None = None) -> StereoSample:
    """Make one stereo pair from a photograph; see the module docstring for the model.

    Args:
        config: scene parameters (default :class:`PhotoSceneConfig`).
        seed: an int (reproducible), a ``numpy.random.Generator`` (advanced in place) or None.
        photos: the photographs to draw from (default: :func:`photos_for` the configuration).

    Returns:
        a :class:`StereoSample` with uint8 (H, W, 3) views, dense left disparity, both occlusion masks
        and the right view's disparity; ``meta["photo"]`` names the photograph.

    Example:
        >>> import numpy as np
        >>> from evidential_fusion.data.photos import Photo
        >>> rng = np.random.default_rng(0)
        >>> photo = Photo("demo", "noise", rng.integers(0, 255, (120, 200, 3), dtype=np.uint8))
        >>> config = PhotoSceneConfig(height=40, width=80, max_disparity=12.0)
        >>> sample = generate_photo_scene(config, seed=1, photos=[photo])
        >>> sample.left.shape, sample.left.dtype, bool(0 < sample.disparity.max() < 12.0)
        ((40, 80, 3), dtype('uint8'), True)
    """
    config = config or PhotoSceneConfig()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    bank = tuple(photos) if photos is not None else photos_for(config)
    photo = bank[int(rng.integers(len(bank)))]
    height, width, factor = config.height, config.width, config.oversample
    wide = width + config.margin
    image = photo.image[:, ::-1] if rng.random() < 0.5 else photo.image
    fine = _crop(rng, np.ascontiguousarray(image), height * factor, wide * factor)
    coarse = cv2.resize(fine, (wide, height), interpolation=cv2.INTER_AREA).reshape(height, wide, -1)
    labels = _segment(rng, coarse, config.regions)
    surfaces = _surfaces(rng, config, labels)

    # the warp at the fine grid, then both views through the same area reduction
    fine_x, fine_y = _grid(height, wide, factor)
    fine_labels = np.repeat(np.repeat(labels, factor, axis=0), factor, axis=1)
    fine_disparity = surfaces.disparity(fine_labels, fine_x, fine_y) * factor
    right_fine, right_fine_d, hole_fine = render_right_view(fine, fine_disparity, max_step=0.5 * factor)
    right_fine, _ = fill_disocclusions(right_fine, right_fine_d, hole_fine)
    right = cv2.resize(right_fine, (wide, height), interpolation=cv2.INTER_AREA).reshape(height, wide, -1)

    # ground truth at the output grid
    ys, xs = np.mgrid[0:height, 0:wide].astype(np.float64)
    disparity = surfaces.disparity(labels, xs, ys)
    _, right_disparity, hole = render_right_view(np.zeros((height, wide, 1), np.float32), disparity, max_step=0.5)
    occlusion = left_occlusion(disparity, right_disparity)
    view = slice(0, width)
    valid_right = ~hole[:, view]
    return StereoSample(
        left=_camera(rng, coarse[:, view], config),
        right=_camera(rng, right[:, view], config),
        disparity=disparity[:, view].astype(np.float32),
        valid=np.ones((height, width), dtype=bool),
        occlusion=np.ascontiguousarray(occlusion[:, view]),
        disparity_right=np.where(valid_right, right_disparity[:, view], 0.0).astype(np.float32),
        valid_right=np.ascontiguousarray(valid_right),
        occlusion_right=np.ascontiguousarray(hole[:, view]),
        meta={"dataset": "photo_scenes", "photo": photo.key, "regions": int(labels.max()) + 1,
              "objects": len(surfaces.objects), "near": surfaces.near, "far": surfaces.far},
    )


Transform = Callable[[StereoSample, np.random.Generator], StereoSample]
_SCENE_STREAM, _AUGMENT_STREAM = 0, 1


def photo_scene_item(config: PhotoSceneConfig, seed: int, index: int, transform: Transform | None = None,
                     photos: Sequence[Photo] | None = None) -> StereoSample:
    """Item ``index`` of the photo-scene stream ``seed``: the scene from ``default_rng([seed, index, 0])``,
    its augmentation from ``[seed, index, 1]``, so it depends on neither workers nor reading order."""
    sample = generate_photo_scene(config, np.random.default_rng([seed, index, _SCENE_STREAM]), photos)
    sample.meta.update(seed=seed, index=index, name=f"photo-{seed}-{index}")
    if transform is not None:
        sample = transform(sample, np.random.default_rng([seed, index, _AUGMENT_STREAM]))
    return sample


class PhotoStereoDataset(Dataset):
    """A fixed-length map-style dataset of photo-based scenes; item ``i`` is always the same pair.

    Item ``i`` of seed ``s`` is drawn from ``default_rng([s, i, 0])`` (its augmentation, if any, from
    ``[s, i, 1]``), so it does not depend on workers or on the order items are read in.

    Example:
        >>> import numpy as np
        >>> from evidential_fusion.data.photos import Photo
        >>> photo = Photo("demo", "noise", np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8))
        >>> data = PhotoStereoDataset(2, PhotoSceneConfig(height=32, width=40, max_disparity=8.0), photos=[photo])
        >>> bool((data[1].left == data[1].left).all()) and data[0].meta["name"]
        'photo-0-0'
    """

    def __init__(self, length: int, config: PhotoSceneConfig | None = None, seed: int = 0,
                 transform: Transform | None = None, photos: Sequence[Photo] | None = None) -> None:
        if length < 0:
            raise ValueError(f"length must be >= 0, got {length}")
        self.length = length
        self.config = config or PhotoSceneConfig()
        self.seed = seed
        self.transform = transform
        self.photos = tuple(photos) if photos is not None else photos_for(self.config)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> StereoSample:
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} photo scenes")
        return photo_scene_item(self.config, self.seed, index % self.length, self.transform, self.photos)
