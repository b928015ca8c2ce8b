"""Output files: PNG and NumPy encoding, and writing a set of files all or nothing (temporaries beside
their destinations, renamed into place together), for prediction, evaluation reports, plots and the demo.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from evidential_fusion.checkpoint import current_umask, remove_stale_temporaries

from .prediction_inputs import PredictionInputError, destination_problems


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 RGB (H, W, 3) picture or a uint8/uint16 (H, W) single-channel image."""
    array = np.ascontiguousarray(image)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".png", array)
    if not ok:
        raise OSError(f"OpenCV could not encode a PNG of shape {array.shape} and dtype {array.dtype}")
    return encoded.tobytes()


def encode_npy(array: np.ndarray) -> bytes:
    """``.npy`` bytes of ``array`` (C order; no pickled objects)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


class OutputWriteError(OSError):
    """A write of an output file failed (disk full, quota, read-only, no permission): ``filename`` is
    the destination, ``errno`` and ``strerror`` the system's reason; the temporaries are gone."""


def write_files_atomically(files: Mapping[Path, bytes]) -> list[Path]:
    """Write every ``path → content`` all or nothing: each destination is checked first, the folders are
    created, every file goes to a temporary file beside its destination, then all are renamed into place.

    Raises:
        PredictionInputError: a destination is a folder or lies under a file; nothing was written.
        OutputWriteError: a write failed (an OSError naming the destination); every temporary file is
            removed and no destination was touched.
    """
    targets = [Path(p) for p in files]
    problems = destination_problems(targets)
    if problems:
        raise PredictionInputError(problems)
    for parent in dict.fromkeys(p.parent for p in targets):
        parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(parent)  # what writes killed earlier left there
    staged: list[tuple[str, Path]] = []
    mode = 0o666 & ~current_umask()  # what open() would give; mkstemp alone makes files private (0600)
    path = targets[0] if targets else Path()
    try:
        for path, content in zip(targets, files.values()):
            handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            staged.append((temporary, path))
            os.chmod(temporary, mode)
            with os.fdopen(handle, "wb") as stream:
                stream.write(content)
                stream.flush()
                os.fsync(stream.fileno())
        for temporary, path in staged:
            os.replace(temporary, path)
    except BaseException as err:
        for temporary, _ in staged:
            Path(temporary).unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, OutputWriteError) and err.errno is not None:
            raise OutputWriteError(err.errno, err.strerror, str(path)) from err  # name the file, not its temporary
        raise
    return [path for _, path in staged]
