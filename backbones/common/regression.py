"""The evidential cost-volume readout with its per-pixel chain fused into one CPU pass.

:class:`evidential_fusion.heads.CostVolumeNIGHead` reads δ and the (γ, α, β) logits out of a chunk of
pixels as a chain of whole-chunk passes (resize along disparity, softmax, two products). In float32
CPU inference :class:`FusedCostVolumeNIGHead` computes the same per block of 16 pixels in registers and
L1 (:func:`evidential_fusion_backbones.common.native.disparity_regression`); elsewhere it is the core head unchanged.
It has no parameters, so it loads and saves the same state as the core head.
"""

from __future__ import annotations

from torch import Tensor

from evidential_fusion.heads import CostVolumeNIGHead

from . import native


class FusedCostVolumeNIGHead(CostVolumeNIGHead):
    """:class:`~evidential_fusion.heads.CostVolumeNIGHead` with the fused CPU readout (same arguments,
    shapes and results up to float rounding).

    Example:
        >>> import torch
        >>> volume = torch.randn(1, 4, 12, 8, 10)
        >>> fused, core = FusedCostVolumeNIGHead(max_disp=48), CostVolumeNIGHead(max_disp=48)
        >>> with torch.no_grad():
        ...     a, b = fused(volume, output_size=(32, 40)), core(volume, output_size=(32, 40))
        >>> bool(torch.allclose(a.delta, b.delta, atol=1e-4)), bool(torch.allclose(a.alpha, b.alpha, rtol=1e-4))
        (True, True)
    """

    def _readout(
        self, chunk: Tensor, index: tuple[Tensor, Tensor, Tensor], resize: Tensor, readout: Tensor
    ) -> tuple[Tensor, Tensor]:
        fused = native.disparity_regression(chunk, index)
        return super()._readout(chunk, index, resize, readout) if fused is None else fused
