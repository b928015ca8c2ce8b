"""Portable Float Map (PFM) reading and writing.

The format (as used by Middlebury, Scene Flow and ETH3D) is a three-line ASCII header followed by raw
IEEE float32 samples::

    PF\\n            "PF" = three channels (colour), "Pf" = one channel (grey)
    <width> <height>\\n
    <scale>\\n       a non-zero number; its sign gives the byte order: negative = little endian,
                    positive = big endian. |scale| is an application-defined factor (usually 1).

The samples follow immediately, row-major with interleaved channels, and the rows are stored
**bottom to top** (the first row in the file is the bottom row of the image). This module returns and
accepts arrays in the usual top-to-bottom order.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from evidential_fusion.data.errors import DataFormatError

_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+]?[0-9.]+(?:[eE][-+]?\d+)?)\s")
_HEADER_PEEK_BYTES = 512


def parse_pfm(buffer: bytes, source: str = "<bytes>") -> tuple[np.ndarray, float]:
    """Decode PFM bytes.

    Args:
        buffer: the whole file content.
        source: a name used in error messages.

    Returns:
        ``(image, scale)`` where ``image`` is float32, native byte order, C-contiguous, top row first,
        of shape (H, W) for ``Pf`` or (H, W, 3) for ``PF``; ``scale`` is the header value with its sign
        (so ``scale < 0`` means the file was little endian).

    Raises:
        DataFormatError: bad magic, malformed header, zero scale or too few samples.
    """
    match = _HEADER.match(buffer[:_HEADER_PEEK_BYTES])
    if match is None:
        start = buffer[:16]
        raise DataFormatError(
            f"{source}: not a PFM file (expected 'PF' or 'Pf', '<width> <height>', '<scale>' header; "
            f"file starts with {start!r})"
        )
    magic, width_text, height_text, scale_text = match.groups()
    width, height = int(width_text), int(height_text)
    try:
        scale = float(scale_text)
    except ValueError as err:  # e.g. "1.2.3"
        raise DataFormatError(f"{source}: PFM scale {scale_text!r} is not a number") from err
    if width <= 0 or height <= 0:
        raise DataFormatError(f"{source}: PFM size must be positive, got {width}x{height}")
    if scale == 0.0:
        raise DataFormatError(f"{source}: PFM scale is 0, so the byte order is undefined")
    channels = 3 if magic == b"PF" else 1
    count = width * height * channels
    offset = match.end()
    available = (len(buffer) - offset) // 4
    if available < count:
        raise DataFormatError(
            f"{source}: truncated PFM: header says {width}x{height}x{channels} = {count} floats, "
            f"file holds {available}"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    data = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset)
    shape = (height, width, 3) if channels == 3 else (height, width)
    image = np.ascontiguousarray(data.reshape(shape)[::-1], dtype=np.float32)
    return image, scale


def read_pfm(path: str | Path) -> tuple[np.ndarray, float]:
    """Read a PFM file; see :func:`parse_pfm` for the returned ``(image, scale)``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DataFormatError: the file is not a valid PFM.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PFM file not found: {path}")
    return parse_pfm(path.read_bytes(), source=str(path))


def encode_pfm(image: np.ndarray, scale: float = 1.0, little_endian: bool = True) -> bytes:
    """Encode an image as PFM bytes.

    Args:
        image: (H, W) or (H, W, 1) → ``Pf``; (H, W, 3) → ``PF``. Any real dtype; stored as float32.
            Top row first (it is written bottom row first, as the format requires).
        scale: the magnitude written in the header (> 0); its sign is set from ``little_endian``.
        little_endian: byte order of the samples.

    Returns:
        ``b"P?\\n<W> <H>\\n<±scale as %f>\\n"`` followed by the samples.
    """
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        magic = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"PFM holds (H, W) or (H, W, 3) images, got shape {array.shape}")
    if not np.isrealobj(array) or array.dtype == bool:
        raise ValueError(f"PFM stores real numbers, got dtype {array.dtype}")
    if not scale > 0:
        raise ValueError(f"PFM scale magnitude must be > 0, got {scale}")
    height, width = array.shape[:2]
    signed_scale = -abs(scale) if little_endian else abs(scale)
    header = magic + b"\n" + f"{width} {height}\n{signed_scale:f}\n".encode("ascii")
    dtype = np.dtype("<f4") if little_endian else np.dtype(">f4")
    samples = np.ascontiguousarray(array[::-1], dtype=dtype)
    return header + samples.tobytes()


def write_pfm(path: str | Path, image: np.ndarray, scale: float = 1.0, little_endian: bool = True) -> None:
    """Write ``image`` to ``path`` as PFM; arguments as in :func:`encode_pfm`."""
    Path(path).write_bytes(encode_pfm(image, scale=scale, little_endian=little_endian))
