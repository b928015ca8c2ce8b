"""Reading and writing 8-bit images and masks with OpenCV, with clear errors.

Every image this package hands out is RGB channel order (OpenCV itself works in BGR).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from evidential_fusion.data.errors import DataFormatError


def _decode(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    raw = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(raw, flags) if raw.size else None
    if image is None:
        raise DataFormatError(f"{path}: OpenCV cannot decode this file (corrupt, truncated or not an image)")
    return image


#: OpenCV's decode at 1/2, 1/4, 1/8 of each side (8-bit colour; JPEG never holds the full size).
REDUCED_COLOR_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def reduction_for(full_size: tuple[int, int], wanted: tuple[int, int]) -> int:
    """The largest reduced decode (1, 2, 4 or 8) whose image, each side divided and rounded down, is
    still at least ``wanted`` (H, W), so that resizing it to ``wanted`` only ever shrinks.

    Example:
        >>> reduction_for((20000, 20000), (1300, 1300)), reduction_for((24, 32), (24, 32))
        (8, 1)
    """
    for factor in sorted(REDUCED_COLOR_FLAGS, reverse=True):
        if full_size[0] // factor >= wanted[0] and full_size[1] // factor >= wanted[1]:
            return factor
    return 1


def read_rgb(path: str | Path, reduce: int = 1) -> np.ndarray:
    """Read a colour or grey image as uint8 RGB, at its full size or reduced by ``reduce`` (2, 4, 8).

    Returns:
        (H, W, 3) uint8 (each side divided by ``reduce``). Grey files are repeated over the three
        channels, an alpha channel is dropped and 16-bit files are scaled to 8 bits (value // 257).
    """
    path = Path(path)
    if reduce != 1:
        if reduce not in REDUCED_COLOR_FLAGS:
            raise ValueError(f"reduce must be 1, 2, 4 or 8, got {reduce}")
        return cv2.cvtColor(_decode(path, REDUCED_COLOR_FLAGS[reduce]), cv2.COLOR_BGR2RGB)
    image = _decode(path, cv2.IMREAD_UNCHANGED)
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DataFormatError(f"{path}: expected an 8- or 16-bit image, got dtype {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    if image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise DataFormatError(f"{path}: unsupported channel count {image.shape[2]}")


def read_gray_u8(path: str | Path) -> np.ndarray:
    """Read a single-channel 8-bit image (masks such as ``mask0nocc.png``) as (H, W) uint8.

    Raises:
        DataFormatError: the file is undecodable, or has several distinct channels or 16 bits.
    """
    path = Path(path)
    image = _decode(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        raise DataFormatError(f"{path}: expected an 8-bit mask image, got dtype {image.dtype}")
    if image.ndim == 3:
        first = image[:, :, 0]
        if not all(np.array_equal(first, image[:, :, c]) for c in range(1, min(3, image.shape[2]))):
            raise DataFormatError(f"{path}: expected a grey mask, got a colour image")
        image = first
    return np.ascontiguousarray(image)


def write_rgb(path: str | Path, image: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB (or (H, W) grey) to ``path``; the format follows the extension."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"write_rgb expects uint8, got {array.dtype}")
    if array.ndim == 3:
        if array.shape[2] != 3:
            raise ValueError(f"write_rgb expects (H, W, 3) or (H, W), got {array.shape}")
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    elif array.ndim != 2:
        raise ValueError(f"write_rgb expects (H, W, 3) or (H, W), got {array.shape}")
    ok, encoded = cv2.imencode(Path(path).suffix or ".png", array)
    if not ok:
        raise OSError(f"OpenCV could not encode an image for {path}")
    encoded.tofile(str(path))


def image_header(path: str | Path) -> tuple[int, int, bool]:
    """(height, width, colour) of an image file from its header alone, without decoding the pixels
    (Pillow reads only the header); formats Pillow cannot identify are decoded with OpenCV instead.

    ``colour`` is False for grey files (with or without alpha, 8 or 16 bits), True otherwise.

    Raises:
        FileNotFoundError: no such file.
        DataFormatError: neither library can read it as an image.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # the size is what we want to know; the caller decides what is too big
    try:
        with Image.open(path) as image:
            width, height = image.size
            return height, width, image.mode not in ("1", "L", "LA", "I", "I;16", "I;16B", "I;16L", "F")
    except (UnidentifiedImageError, OSError, ValueError):
        decoded = _decode(path, cv2.IMREAD_UNCHANGED)
        return decoded.shape[0], decoded.shape[1], decoded.ndim == 3 and decoded.shape[2] >= 3
    finally:
        Image.MAX_IMAGE_PIXELS = limit
