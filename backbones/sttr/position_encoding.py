"""STTR's 1-D relative sine position encoding.

For an image row of ``w`` sampled columns, spaced ``scale`` pixels apart, the table has one row per
possible column offset, ``2w − 1`` rows ordered from offset ``+(w−1)`` down to ``−(w−1)``:

    table[r] = PE((w − 1 − r) · scale),   PE(x)[2m] = sin(x / T_m),  PE(x)[2m+1] = cos(x / T_m),
    T_m = temperature^(2m / C).

So the pair (query column i, key column j) at offset ``i − j`` reads row ``w − 1 − i + j``; the flipped
table (offset ``j − i``) serves the right-image queries of the cross attention.
Computed in float32, as the official code does, whatever the model's dtype.
"""

from __future__ import annotations

import torch
from torch import Tensor


def relative_sine_table(
    width: int,
    scale: float,
    channels: int = 128,
    temperature: float = 10000.0,
    device: torch.device | None = None,
) -> Tensor:
    """(2·width − 1, channels) float32 relative encoding table (row order in the module docstring)."""
    offsets = torch.linspace(width - 1, -width + 1, 2 * width - 1, dtype=torch.float32, device=device) * scale
    exponent = 2 * (torch.arange(channels, dtype=torch.float32, device=device) // 2) / channels
    periods = temperature**exponent  # T_m, repeated for the sin and the cos channel of each frequency
    angles = offsets[:, None] / periods
    return torch.stack((angles[:, 0::2].sin(), angles[:, 1::2].cos()), dim=2).flatten(1)
