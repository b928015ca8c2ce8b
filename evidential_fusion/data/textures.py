"""Random colour textures for the synthetic scenes: real photographs and procedural patterns.

Every function draws only from the ``numpy.random.Generator`` it is given, so a seed reproduces the
same texture for a fixed photograph bank. Textures are float32 (h, w, 3) on the 0–255 scale.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

# scikit-image photographs that ship inside its wheel (no download needed).
PHOTO_NAMES = (
    "astronaut", "brick", "camera", "chelsea", "coffee", "coins", "grass", "gravel",
    "rocket", "immunohistochemistry", "moon", "hubble_deep_field", "colorwheel", "clock",
)
TEXTURE_KINDS = ("photo", "value_noise", "stripes", "checker", "gradient")


@functools.lru_cache(maxsize=1)
def photo_bank() -> tuple[np.ndarray, ...]:
    """The scikit-image photographs as uint8 (H, W, 3) arrays, or ``()`` without scikit-image.

    Loaded once per process; grey photographs are repeated over three channels.
    """
    try:
        import skimage.data as skimage_data
    except ImportError:
        return ()
    photos = []
    for name in PHOTO_NAMES:
        loader = getattr(skimage_data, name, None)
        if loader is None:
            continue
        try:
            image = np.asarray(loader())
        except Exception:  # a photograph missing from this scikit-image build: use the others
            continue
        if image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        if image.dtype != np.uint8:
            continue
        photos.append(np.ascontiguousarray(image[:, :, :3]))
    return tuple(photos)


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.0, 255.0, size=3).astype(np.float32)


def _smooth_noise(rng: np.random.Generator, height: int, width: int, cell: float, channels: int) -> np.ndarray:
    """Value noise: a coarse uniform grid (one value per ``cell`` px) upsampled bicubically."""
    grid_h = max(2, math.ceil(height / cell) + 1)
    grid_w = max(2, math.ceil(width / cell) + 1)
    grid = rng.random((grid_h, grid_w, channels), dtype=np.float32)
    up = cv2.resize(grid, (max(width, 1), max(height, 1)), interpolation=cv2.INTER_CUBIC)
    return up.reshape(height, width, channels)


def value_noise_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Multi-octave coloured value noise between two random colours, plus fine grain."""
    octaves = int(rng.integers(2, 5))
    base_cell = float(rng.uniform(8.0, 64.0))
    field = np.zeros((height, width, 3), dtype=np.float32)
    weight_sum = 0.0
    for octave in range(octaves):
        weight = 0.5**octave
        field += weight * _smooth_noise(rng, height, width, max(base_cell / 2**octave, 1.5), 3)
        weight_sum += weight
    field /= weight_sum
    low, high = _random_colour(rng), _random_colour(rng)
    return low + (high - low) * field


def stripes_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Sinusoidal stripes of random period and orientation between two colours."""
    period = float(rng.uniform(4.0, 40.0))
    angle = float(rng.uniform(0.0, math.pi))
    phase = float(rng.uniform(0.0, 2 * math.pi))
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    wave = 0.5 + 0.5 * np.sin((xs * math.cos(angle) + ys * math.sin(angle)) * (2 * math.pi / period) + phase)
    low, high = _random_colour(rng), _random_colour(rng)
    return low + (high - low) * wave[:, :, None]


def checker_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A rotated, slightly blurred checkerboard between two colours."""
    cell = float(rng.uniform(4.0, 32.0))
    angle = float(rng.uniform(0.0, math.pi / 2))
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    u = xs * math.cos(angle) + ys * math.sin(angle)
    v = -xs * math.sin(angle) + ys * math.cos(angle)
    board = ((np.floor(u / cell) + np.floor(v / cell)) % 2).astype(np.float32)
    board = cv2.GaussianBlur(board, (0, 0), 0.7)
    low, high = _random_colour(rng), _random_colour(rng)
    return low + (high - low) * board[:, :, None]


def gradient_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A colour ramp, linear in x and y, that stays within [0, 255] over the patch."""
    centre = rng.uniform(80.0, 176.0, size=3).astype(np.float32)
    limit = 70.0 / (height + width)  # the ramp changes by < 70 levels across the patch
    slope_x = rng.uniform(-limit, limit, size=3).astype(np.float32)
    slope_y = rng.uniform(-limit, limit, size=3).astype(np.float32)
    xs = np.arange(width, dtype=np.float32)[None, :, None] - width / 2
    ys = np.arange(height, dtype=np.float32)[:, None, None] - height / 2
    return centre + slope_x * xs + slope_y * ys


def photo_texture(rng: np.random.Generator, height: int, width: int, photos: tuple[np.ndarray, ...]) -> np.ndarray:
    """A randomly scaled, rotated and placed crop of one photograph, with a random colour gain."""
    photo = photos[int(rng.integers(len(photos)))]
    photo_h, photo_w = photo.shape[:2]
    scale = float(rng.uniform(0.5, 2.0))  # photo pixels per texture pixel
    angle = float(rng.uniform(-math.pi, math.pi))
    centre_x, centre_y = rng.uniform(0, photo_w), rng.uniform(0, photo_h)
    cos_a, sin_a = scale * math.cos(angle), scale * math.sin(angle)
    # texture (u, v) -> photo (x, y): rotate/scale about the texture centre onto the photo point.
    matrix = np.array([
        [cos_a, -sin_a, centre_x - cos_a * width / 2 + sin_a * height / 2],
        [sin_a, cos_a, centre_y - sin_a * width / 2 - cos_a * height / 2],
    ], dtype=np.float64)
    texture = cv2.warpAffine(photo, matrix, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT_101)
    gain = rng.uniform(0.6, 1.3, size=3)
    offset = rng.uniform(-30.0, 30.0, size=3)
    colour = np.concatenate([np.diag(gain), offset[:, None]], axis=1)  # per-channel gain and offset
    return cv2.transform(texture.reshape(height, width, 3).astype(np.float32), colour)


def random_texture(
    rng: np.random.Generator,
    height: int,
    width: int,
    photos: tuple[np.ndarray, ...] = (),
    kinds: tuple[str, ...] = TEXTURE_KINDS,
    photo_probability: float = 0.5,
    grain: float = 6.0,
) -> np.ndarray:
    """One random texture of shape (height, width, 3), float32 on the 0–255 scale (not clipped).

    A photograph with probability ``photo_probability`` when ``"photo"`` is in ``kinds`` and
    ``photos`` is not empty; otherwise one of the other ``kinds``, chosen uniformly. Grey grain (uniform
    noise of standard deviation up to ``grain``) is added so that no surface is perfectly flat (flat
    regions have no defined match).
    """
    unknown = set(kinds) - set(TEXTURE_KINDS)
    if unknown:
        raise ValueError(f"unknown texture kinds {sorted(unknown)}; choose from {TEXTURE_KINDS}")
    procedural = [k for k in kinds if k != "photo"]
    use_photo = "photo" in kinds and bool(photos) and (not procedural or rng.random() < photo_probability)
    if use_photo:
        texture = photo_texture(rng, height, width, photos)
    elif procedural:
        kind = procedural[int(rng.integers(len(procedural)))]
        texture = _PROCEDURAL[kind](rng, height, width)
    else:
        raise ValueError("texture kinds are ('photo',) but no photographs are available (install scikit-image)")
    if grain > 0:
        # luminance grain, uniform with standard deviation sigma (cheaper than Gaussian, same role)
        sigma = float(rng.uniform(0.0, grain))
        noise = rng.random((height, width, 1), dtype=np.float32)
        texture = texture + (noise - 0.5) * np.float32(sigma * math.sqrt(12.0))
    return texture.astype(np.float32, copy=False)


_PROCEDURAL = {
    "value_noise": value_noise_texture,
    "stripes": stripes_texture,
    "checker": checker_texture,
    "gradient": gradient_texture,
}
