"""The 3-D hourglass of the PSMNet family's cost aggregation, written once for every layout.

PSMNet, PCWNet and the timm GwcNet branch name (and group) the layers of their hourglasses as their
checkpoints do, so each keeps its own module tree; the computation is this one function, which each
``forward`` calls with its own layers.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

from .layers import sum_into

Layer = Callable[[Tensor], Tensor]


def hourglass_3d(
    volume: Tensor | list[Tensor],
    down_half: Layer,
    down_quarter: Layer,
    up_half: Layer,
    up_full: Layer,
    skip_half: Layer,
    activation: Layer,
    skip_full: Layer | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Encoder to 1/2 and 1/4 of the input's (D, h, w), decoder back with skip connections:

        half    = down_half(volume)                                  (B, C₁, D/2, h/2, w/2)
        half_up = activation(up_half(down_quarter(half)) + skip_half(half))
        out     = up_full(half_up)                                   (B, C, D, h, w)
        out     = activation(out + skip_full(volume))                only when skip_full is given

    Args:
        volume: (B, C, D, h, w), D, h and w multiples of 4; or a list holding it, which is emptied:
            the volume is then freed once ``skip_full`` and ``down_half`` have read it (the caller
            must hold no other reference), so that it does not sit under the decoder's peak.
        down_half: stride-2 encoder level, C → C₁ channels.
        down_quarter: stride-2 encoder level, C₁ → C₂ channels (at 1/4).
        up_half: transposed conv back to 1/2, C₂ → C₁.
        up_full: transposed conv back to the input size, C₁ → C.
        skip_half: the 1/2-level skip applied to ``half`` (identity, a 1×1 projection, or a volume
            from the previous hourglass of a stack).
        activation: applied after each skip sum.
        skip_full: the input-level skip applied to ``volume``; None: ``out`` is returned as
            ``up_full`` gives it (PSMNet adds its own residual outside).

    Returns:
        ``(out, half, half_up)``; a stacked hourglass (PSMNet) passes ``half`` and ``half_up`` on.
    """
    if isinstance(volume, list):
        volume = volume.pop()
    skip = None if skip_full is None else skip_full(volume)  # read first: the volume can go after half
    half = down_half(volume)
    del volume
    half_up = activation(sum_into(up_half(down_quarter(half)), skip_half(half)))
    out = up_full(half_up)
    if skip is not None:
        out = activation(sum_into(out, skip))
    return out, half, half_up
