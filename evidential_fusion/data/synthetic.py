"""Synthetic FlyingThings-like stereo scenes with exact ground truth.

A scene is a textured background plane plus a random number of flat objects (ellipses and convex
polygons), each lying on its own plane — fronto-parallel or slanted — in front of the background.
Everything is described in left-image coordinates: object ``k`` covers, on row ``y``, the columns
``lo_k(y) ≤ x ≤ hi_k(y)`` (convex shapes make this one interval per row, computed in closed form) and
has disparity ``d_k(x, y) = a_k + b_k·x + c_k·y``. The right camera sees that surface point at
``x − d_k(x, y)``, an affine map of ``x`` for each row, so both views are rendered from the same
analytic scene:

* **left view** — every pixel centre takes the nearest surface covering it (a z-buffer on disparity:
  the per-pixel form of the painter's algorithm, exact even where slanted planes interpenetrate);
  colours are the object's texture at that pixel, disparities exact.
* **right view** — the same, with each object's row interval and texture mapped by
  ``x ↦ x − d_k(x, y)`` (bilinear texture sampling via ``cv2.warpAffine``).
* **occlusion** — a left pixel with disparity d is occluded iff ``x − d < 0`` or another object
  covers the right-view point ``x − d`` with a larger disparity there; tested analytically against
  every object's right-view interval, so the masks are exact at sub-pixel positions. The right-view
  mask is computed the same way in the other direction.

Ground truth is dense: ``valid`` is all True. A given ``seed`` reproduces the scene exactly for a fixed
texture bank (scikit-image photographs if installed and ``"photo"`` is among the texture kinds, else
procedural textures only).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from evidential_fusion.data.sample import StereoSample
from evidential_fusion.data.textures import TEXTURE_KINDS, photo_bank, random_texture

_DEPTH_EPS = 1e-6
_TEXTURE_MARGIN = 2


@dataclass(frozen=True)
class SyntheticSceneConfig:
    """Scene parameters (sizes in pixels, disparities in pixels).

    Attributes:
        height, width: image size.
        num_objects: inclusive range of the number of objects.
        disparity_range: (low, high) of all disparities; the background plane stays within the lowest
            ``background_fraction`` of it and the objects lie above that.
        object_radius: range of an object's radii as a fraction of ``min(height, width)``.
        slanted_probability: chance that an object's plane is slanted (else fronto-parallel).
        max_slant: bound on ``|∂d/∂x|`` and ``|∂d/∂y|`` (px per px); must be < 0.5.
        ellipse_probability: chance that an object is an ellipse (else a convex polygon).
        texture_kinds: texture families to draw from (see :data:`~.textures.TEXTURE_KINDS`);
            ``"photo"`` uses the scikit-image photographs when installed and is skipped otherwise.
        photo_probability: share of photograph textures when photos are available.
        grain: upper bound of the per-texture Gaussian grain (0–255 scale).
    """

    height: int = 256
    width: int = 512
    num_objects: tuple[int, int] = (6, 16)
    disparity_range: tuple[float, float] = (1.0, 64.0)
    background_fraction: float = 0.2
    object_radius: tuple[float, float] = (0.05, 0.3)
    slanted_probability: float = 0.5
    max_slant: float = 0.2
    ellipse_probability: float = 0.4
    texture_kinds: tuple[str, ...] = TEXTURE_KINDS
    photo_probability: float = 0.5
    grain: float = 6.0

    def __post_init__(self) -> None:
        if self.height < 2 or self.width < 2:
            raise ValueError(f"image size must be at least 2x2, got {self.height}x{self.width}")
        low, high = self.disparity_range
        if not 0 <= low < high:
            raise ValueError(f"disparity_range must satisfy 0 <= low < high, got {self.disparity_range}")
        if not 0 <= self.num_objects[0] <= self.num_objects[1]:
            raise ValueError(f"num_objects must be an increasing range of counts, got {self.num_objects}")
        if not 0 < self.object_radius[0] <= self.object_radius[1]:
            raise ValueError(f"object_radius must be a positive increasing range, got {self.object_radius}")
        if not 0 <= self.max_slant < 0.5:
            raise ValueError(f"max_slant must be in [0, 0.5), got {self.max_slant}")
        unknown = set(self.texture_kinds) - set(TEXTURE_KINDS)
        if not self.texture_kinds or unknown:
            raise ValueError(f"texture_kinds must be a non-empty subset of {TEXTURE_KINDS}, got {self.texture_kinds}")
        if not 0 < self.background_fraction < 1:
            raise ValueError(f"background_fraction must be in (0, 1), got {self.background_fraction}")


@dataclass
class _Layer:
    """One planar surface: per-row left-view column interval, plane and texture patch."""

    row0: int
    lo: np.ndarray  # (R,) float64; +inf / -inf on rows the shape misses
    hi: np.ndarray
    a: float
    b: float
    c: float
    texture: np.ndarray  # (R, P, 3) float32, column 0 is image column tex_col0
    tex_col0: int

    @property
    def rows(self) -> np.ndarray:
        return np.arange(self.row0, self.row0 + self.lo.shape[0], dtype=np.float64)

    def right_interval(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-row right-view interval: ``x ↦ x − d(x, y) = (1 − b)x − a − c·y`` is increasing."""
        offset = self.a + self.c * self.rows
        return (1 - self.b) * self.lo - offset, (1 - self.b) * self.hi - offset


@dataclass
class SyntheticScene:
    """A rendered scene: the :class:`StereoSample` plus per-pixel surface ids of both views.

    ``left_ids``/``right_ids`` are (H, W) int32: 0 = background, k ≥ 1 = k-th drawn object.
    """

    sample: StereoSample
    left_ids: np.ndarray
    right_ids: np.ndarray


# ----------------------------------------------------------------------------- shapes
def _ellipse_rows(cx, cy, p, q, theta, height):
    """Row range and per-row [lo, hi] of the ellipse ((x,y) rotated by θ)ᵀ diag(1/p², 1/q²) (·) ≤ 1."""
    cos_t, sin_t = math.cos(theta), math.sin(theta)
    half_height = math.sqrt((p * sin_t) ** 2 + (q * cos_t) ** 2)
    row0, row1 = max(0, math.ceil(cy - half_height)), min(height - 1, math.floor(cy + half_height))
    if row0 > row1:
        return None
    Y = np.arange(row0, row1 + 1, dtype=np.float64) - cy
    A = cos_t**2 / p**2 + sin_t**2 / q**2
    B = 2 * Y * cos_t * sin_t * (1 / p**2 - 1 / q**2)
    C = Y**2 * (sin_t**2 / p**2 + cos_t**2 / q**2) - 1
    disc = B * B - 4 * A * C
    root = np.sqrt(np.maximum(disc, 0.0))
    lo = np.where(disc >= 0, cx + (-B - root) / (2 * A), np.inf)
    hi = np.where(disc >= 0, cx + (-B + root) / (2 * A), -np.inf)
    return row0, lo, hi


def _polygon_rows(vertices, height):
    """Row range and per-row [lo, hi] of a convex polygon given as (K, 2) (x, y) vertices."""
    area2 = np.sum(vertices[:, 0] * np.roll(vertices[:, 1], -1) - np.roll(vertices[:, 0], -1) * vertices[:, 1])
    if area2 < 0:
        vertices = vertices[::-1]
    row0 = max(0, math.ceil(vertices[:, 1].min()))
    row1 = min(height - 1, math.floor(vertices[:, 1].max()))
    if row0 > row1:
        return None
    y = np.arange(row0, row1 + 1, dtype=np.float64)
    edges = np.roll(vertices, -1, axis=0) - vertices
    # inside ⇔ A·x + B·y + C ≥ 0 for every edge (cross(edge, p − v) ≥ 0)
    A = -edges[:, 1]
    B = edges[:, 0]
    C = edges[:, 1] * vertices[:, 0] - edges[:, 0] * vertices[:, 1]
    rhs = -(B[:, None] * y[None, :] + C[:, None])  # A·x ≥ rhs
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = rhs / A[:, None]
    lo = np.where(A[:, None] > 1e-12, bound, -np.inf).max(axis=0)
    hi = np.where(A[:, None] < -1e-12, bound, np.inf).min(axis=0)
    flat_ok = np.where(np.abs(A[:, None]) <= 1e-12, rhs <= 0, True).all(axis=0)
    empty = ~flat_ok | (lo > hi)
    return row0, np.where(empty, np.inf, lo), np.where(empty, -np.inf, hi)


def _random_shape(rng, config, cx, cy, radius):
    """(row0, lo, hi) of a random ellipse or convex polygon within ``radius`` of (cx, cy), or None."""
    if rng.random() < config.ellipse_probability:
        p = radius
        q = radius * float(rng.uniform(0.3, 1.0))
        theta = float(rng.uniform(0, math.pi))
        return _ellipse_rows(cx, cy, p, q, theta, config.height)
    count = int(rng.integers(3, 9))
    angles = (np.arange(count) + rng.uniform(-0.35, 0.35, count)) * (2 * math.pi / count) + rng.uniform(0, 2 * math.pi)
    rx, ry = radius, radius * float(rng.uniform(0.3, 1.0))
    phi = float(rng.uniform(0, math.pi))
    px, py = rx * np.cos(angles), ry * np.sin(angles)
    vertices = np.stack([cx + px * math.cos(phi) - py * math.sin(phi),
                         cy + px * math.sin(phi) + py * math.cos(phi)], axis=1)
    return _polygon_rows(vertices, config.height)


def _random_plane(rng, slanted, max_slant, cx, cy, half_w, half_h, d_low, d_high):
    """(a, b, c) of d = a + b·x + c·y with d ∈ [d_low, d_high] over the box centred at (cx, cy)."""
    d_centre = float(rng.uniform(d_low, d_high))
    b = c = 0.0
    if slanted and max_slant > 0:
        b, c = (float(v) for v in rng.uniform(-max_slant, max_slant, 2))
        deviation = abs(b) * half_w + abs(c) * half_h
        allowed = min(d_centre - d_low, d_high - d_centre)
        if deviation > allowed:
            shrink = allowed / deviation
            b, c = b * shrink, c * shrink
    return d_centre - b * cx - c * cy, b, c


def _make_layer(rng, config, photos, row0, lo, hi, plane, column_limit) -> _Layer | None:
    """Clip a shape's row intervals to the columns either camera can see and give it a texture patch
    covering them (plus a margin for bilinear sampling); None if nothing is left."""
    lo = np.maximum(lo, -1.0)
    hi = np.minimum(hi, column_limit)
    hi = np.where(lo > hi, -np.inf, hi)
    lo = np.where(np.isfinite(hi), lo, np.inf)
    finite = np.isfinite(lo)
    if not finite.any():
        return None
    tex_col0 = math.floor(lo[finite].min()) - _TEXTURE_MARGIN
    tex_col1 = math.ceil(hi[finite].max()) + _TEXTURE_MARGIN
    texture = random_texture(rng, lo.shape[0], tex_col1 - tex_col0 + 1, photos, kinds=config.texture_kinds,
                             photo_probability=config.photo_probability, grain=config.grain)
    return _Layer(row0, lo, hi, *plane, texture=texture, tex_col0=tex_col0)


def _build_layers(config: SyntheticSceneConfig, rng: np.random.Generator) -> list[_Layer]:
    height, width = config.height, config.width
    d_low, d_high = config.disparity_range
    d_background = d_low + config.background_fraction * (d_high - d_low)
    column_limit = width + d_high + 1.0  # no column right of this is seen by either camera
    photos = photo_bank() if "photo" in config.texture_kinds else ()

    # Background: a plane over the whole visible domain, kept in [d_low, d_background].
    half_w, half_h = (column_limit + 1) / 2, height / 2
    plane = _random_plane(rng, True, config.max_slant * 0.25, half_w - 1, half_h, half_w, half_h, d_low, d_background)
    full_lo = np.full(height, -1.0)
    full_hi = np.full(height, column_limit)
    layers = [_make_layer(rng, config, photos, 0, full_lo, full_hi, plane, column_limit)]

    count = int(rng.integers(config.num_objects[0], config.num_objects[1] + 1))
    scale = min(height, width)
    objects = []
    for _ in range(count):
        radius = float(rng.uniform(*config.object_radius)) * scale
        cx = float(rng.uniform(-0.05 * width, width + 0.8 * d_high))
        cy = float(rng.uniform(-0.05 * height, 1.05 * height))
        shape = _random_shape(rng, config, cx, cy, radius)
        slanted = rng.random() < config.slanted_probability
        # the shape lies within `radius` of its centre, so bounding d over that box bounds it on the shape
        plane = _random_plane(rng, slanted, config.max_slant, cx, cy, radius, radius, d_background, d_high)
        if shape is None:
            continue
        row0, lo, hi = shape
        layer = _make_layer(rng, config, photos, row0, lo, hi, plane, column_limit)
        if layer is not None:
            objects.append((plane[0] + plane[1] * cx + plane[2] * cy, layer))
    objects.sort(key=lambda item: item[0])  # far to near (the z-buffer makes the order immaterial)
    return layers + [layer for _, layer in objects]


# ----------------------------------------------------------------------------- rendering
def _render(layers, height, width, right_view: bool):
    """One view by z-buffer: each layer paints the pixels it covers where it is nearer (larger
    disparity) than what is there. Returns (image, disparity, surface ids)."""
    image = np.zeros((height, width, 3), dtype=np.float32)
    depth = np.full((height, width), -np.inf)
    ids = np.full((height, width), -1, dtype=np.int32)
    columns = np.arange(width, dtype=np.float64)
    for index, layer in enumerate(layers):
        lo, hi = layer.right_interval() if right_view else (layer.lo, layer.hi)
        finite = np.isfinite(lo)
        c0 = max(0, math.ceil(lo[finite].min()))
        c1 = min(width - 1, math.floor(hi[finite].max()))
        if c0 > c1:
            continue
        rows = slice(layer.row0, layer.row0 + layer.lo.shape[0])
        xs = columns[None, c0:c1 + 1]
        ys = layer.rows[:, None]
        covered = (lo[:, None] <= xs) & (xs <= hi[:, None])
        x_left = (xs + layer.a + layer.c * ys) / (1 - layer.b) if right_view else xs
        disparity = layer.a + layer.b * x_left + layer.c * ys
        update = covered & (disparity > depth[rows, c0:c1 + 1])
        if not update.any():
            continue
        np.copyto(depth[rows, c0:c1 + 1], disparity, where=update)
        np.copyto(ids[rows, c0:c1 + 1], index, where=update)
        texture_columns = slice(c0 - layer.tex_col0, c1 + 1 - layer.tex_col0)
        patch = _right_patch(layer, c0, c1) if right_view else layer.texture[:, texture_columns]
        np.copyto(image[rows, c0:c1 + 1], patch, where=update[:, :, None])
    return image, depth, ids


def _right_patch(layer, c0: int, c1: int) -> np.ndarray:
    """The layer's texture seen in right-view columns c0..c1: right pixel (u, v) of the box samples
    texture column x_left − tex_col0, row v (an affine map, bilinear)."""
    n_rows = layer.lo.shape[0]
    inv = 1.0 / (1 - layer.b)
    matrix = np.array([[inv, layer.c * inv, (c0 + layer.a + layer.c * layer.row0) * inv - layer.tex_col0],
                       [0.0, 1.0, 0.0]])
    patch = cv2.warpAffine(layer.texture, matrix, (c1 - c0 + 1, n_rows),
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return patch.reshape(n_rows, c1 - c0 + 1, 3)


def _occlusion(layers, depth, ids, to_right: bool):
    """Exact occlusion of one view's pixels with respect to the other camera (see module doc)."""
    width = depth.shape[1]
    columns = np.arange(width, dtype=np.float64)
    target = columns[None, :] - depth if to_right else columns[None, :] + depth
    occluded = target < 0 if to_right else target > width - 1
    d_min, d_max = float(depth.min()), float(depth.max())
    for index, layer in enumerate(layers):
        lo, hi = layer.right_interval() if to_right else (layer.lo, layer.hi)
        finite = np.isfinite(lo)
        shift_lo, shift_hi = (d_min, d_max) if to_right else (-d_max, -d_min)
        c0 = max(0, math.floor(lo[finite].min() + shift_lo))
        c1 = min(width - 1, math.ceil(hi[finite].max() + shift_hi))
        if c0 > c1:
            continue
        rows = slice(layer.row0, layer.row0 + layer.lo.shape[0])
        ys = layer.rows[:, None]
        point = target[rows, c0:c1 + 1]
        inside = (point >= lo[:, None]) & (point <= hi[:, None])
        x_left = (point + layer.a + layer.c * ys) / (1 - layer.b) if to_right else point
        other = layer.a + layer.b * x_left + layer.c * ys
        hidden = inside & (other > depth[rows, c0:c1 + 1] + _DEPTH_EPS) & (ids[rows, c0:c1 + 1] != index)
        occluded[rows, c0:c1 + 1] |= hidden
    return occluded


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(image, 0.0, 255.0, out=image), out=image).astype(np.uint8)


def _as_generator(seed: int | np.random.Generator | None) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def generate_scene(
    config: SyntheticSceneConfig | None = None, seed: int | np.random.Generator | None = 0
) -> SyntheticScene:
    """Render one random scene; see the module docstring for the model and its guarantees.

    Args:
        config: scene parameters (default :class:`SyntheticSceneConfig`).
        seed: an int (reproducible), a ``numpy.random.Generator`` (advanced in place) or None.

    Returns:
        :class:`SyntheticScene` whose ``sample`` has uint8 images, float32 disparities for both views,
        all-True ``valid``/``valid_right`` and exact ``occlusion``/``occlusion_right``.
    """
    config = config or SyntheticSceneConfig()
    rng = _as_generator(seed)
    layers = _build_layers(config, rng)
    height, width = config.height, config.width
    left, left_depth, left_ids = _render(layers, height, width, right_view=False)
    right, right_depth, right_ids = _render(layers, height, width, right_view=True)
    occlusion = _occlusion(layers, left_depth, left_ids, to_right=True)
    occlusion_right = _occlusion(layers, right_depth, right_ids, to_right=False)
    full = np.ones((height, width), dtype=bool)
    sample = StereoSample(
        left=_to_uint8(left),
        right=_to_uint8(right),
        disparity=left_depth.astype(np.float32),
        valid=full,
        occlusion=occlusion,
        disparity_right=right_depth.astype(np.float32),
        valid_right=full.copy(),
        occlusion_right=occlusion_right,
        meta={"dataset": "synthetic", "num_objects": len(layers) - 1,
              "seed": seed if isinstance(seed, int) else None},
    )
    return SyntheticScene(sample=sample, left_ids=left_ids, right_ids=right_ids)


# ----------------------------------------------------------------------------- datasets
Transform = Callable[[StereoSample, np.random.Generator], StereoSample]
_SCENE_STREAM, _AUGMENT_STREAM = 0, 1


def synthetic_item(config: SyntheticSceneConfig, seed: int, index: int,
                   transform: Transform | None = None) -> StereoSample:
    """Item ``index`` of the synthetic stream ``seed``: the scene and its augmentation are drawn from
    independent generators seeded by ``(seed, index)``, so the result does not depend on workers."""
    sample = generate_scene(config, np.random.default_rng([seed, index, _SCENE_STREAM])).sample
    sample.meta.update(seed=seed, index=index, name=f"synthetic-{seed}-{index}")
    if transform is not None:
        sample = transform(sample, np.random.default_rng([seed, index, _AUGMENT_STREAM]))
    return sample


class SyntheticStereoDataset(Dataset):
    """A fixed-length map-style dataset of synthetic scenes; item ``i`` is always the same scene."""

    def __init__(self, length: int, config: SyntheticSceneConfig | None = None, seed: int = 0,
                 transform: Transform | None = None) -> None:
        if length < 0:
            raise ValueError(f"length must be >= 0, got {length}")
        self.length = length
        self.config = config or SyntheticSceneConfig()
        self.seed = seed
        self.transform = transform

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> StereoSample:
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} synthetic scenes")
        return synthetic_item(self.config, self.seed, index % self.length, self.transform)


class InfiniteSyntheticStereoDataset(IterableDataset):
    """An endless stream of synthetic scenes: items 0, 1, 2, … of :func:`synthetic_item`.

    With ``DataLoader`` workers, worker ``w`` of ``n`` yields the items ``w, w + n, w + 2n, …`` so the
    workers never repeat each other and the set of scenes is fixed by ``seed`` alone.
    """

    def __init__(self, config: SyntheticSceneConfig | None = None, seed: int = 0,
                 transform: Transform | None = None) -> None:
        self.config = config or SyntheticSceneConfig()
        self.seed = seed
        self.transform = transform

    def __iter__(self) -> Iterator[StereoSample]:
        worker = get_worker_info()
        index, step = (0, 1) if worker is None else (worker.id, worker.num_workers)
        while True:
            yield synthetic_item(self.config, self.seed, index, self.transform)
            index += step
