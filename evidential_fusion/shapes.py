"""Broadcasting of field shapes without torch's symbolic-shape machinery in eager mode."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["broadcast_shape"]


def broadcast_shape(*shapes: Sequence[int]) -> torch.Size:
    """The shape that ``shapes`` broadcast to, as ``torch.broadcast_shapes`` (RuntimeError when they do
    not), by NumPy's rule in eager mode: torch's first call imports its symbolic-shape machinery (sympy),
    about 0.6 s of a process's first forward; under ``torch.compile`` it is torch's own.

    Example:
        >>> broadcast_shape((2, 1, 4), (3, 1))
        torch.Size([2, 3, 4])
    """
    if torch.compiler.is_compiling():
        return torch.broadcast_shapes(*shapes)
    try:
        return torch.Size(np.broadcast_shapes(*(tuple(shape) for shape in shapes)))
    except ValueError as err:
        raise RuntimeError(str(err)) from None
