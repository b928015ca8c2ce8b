"""The cost-volume NIG regression evaluated at chosen pixels only, for fast post-hoc head training.

:class:`~evidential_fusion.heads.CostVolumeNIGHead` maps a 4-channel coarse volume (V_δ, V_γ, V_α, V_β)
of size (D, h, w) to a NIG at every pixel of (H, W): all four channels are resized (trilinear,
``align_corners=True``) to (K = max_disp, H, W), p = softmax_K(V_δ), δ = Σ_k k·p_k and
logit_i = Σ_k V_i,k·p_k. Resizing is separable and linear, so at one output pixel (y, x)

    logit_i(y, x) = Σ_d ṽ_i,d(y, x) · q_d(y, x),   q = Rᵀ p,

where ṽ is the coarse volume bilinearly sampled at (y, x) (still D disparities) and R (K × D) is the
disparity resize. When PSMNet is frozen, V_δ is a constant, so δ and q at a set of pixels can be
computed once per training scene; each step then only needs ṽ at those pixels. The results equal the
full head's values at the same pixels up to float rounding (tested), at a small fraction of the cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from evidential_fusion.heads import NIGActivation, linear_resize_indices
from evidential_fusion.nig import NIG


@dataclass(frozen=True)
class PixelGrid:
    """Where B×P output pixels fall in a coarse (h, w) map resized to (H, W) with align_corners=True.

    ``top``/``left`` (B·P,) int64 index the upper-left coarse neighbour, ``bottom``/``right`` the other
    one, ``wy``/``wx`` (B·P,) the weights of bottom/right; ``batch`` (B·P,) the sample of each pixel.
    """

    batch: Tensor
    top: Tensor
    bottom: Tensor
    wy: Tensor
    left: Tensor
    right: Tensor
    wx: Tensor

    @classmethod
    def build(cls, rows: Tensor, cols: Tensor, coarse: tuple[int, int], full: tuple[int, int]) -> PixelGrid:
        """``rows``/``cols`` (B, P) int64 pixel coordinates in the (H, W) = ``full`` output."""
        device = rows.device
        y0, y1, ly = linear_resize_indices(coarse[0], full[0], device)
        x0, x1, lx = linear_resize_indices(coarse[1], full[1], device)
        flat_rows, flat_cols = rows.reshape(-1), cols.reshape(-1)
        batch = torch.arange(rows.shape[0], device=device).repeat_interleave(rows.shape[1])
        return cls(batch, y0[flat_rows], y1[flat_rows], ly[flat_rows], x0[flat_cols], x1[flat_cols], lx[flat_cols])

    def sample(self, volume: Tensor) -> Tensor:
        """Bilinear samples of (B, C, D, h, w) at the pixels → (B·P, C, D)."""
        wy = self.wy.to(volume.dtype).view(-1, 1, 1)
        wx = self.wx.to(volume.dtype).view(-1, 1, 1)

        def at(y: Tensor, x: Tensor) -> Tensor:
            return volume[self.batch, :, :, y, x]  # (B·P, C, D)

        upper = at(self.top, self.left) * (1 - wx) + at(self.top, self.right) * wx
        lower = at(self.bottom, self.left) * (1 - wx) + at(self.bottom, self.right) * wx
        return upper * (1 - wy) + lower * wy


def matching_weights(cost: Tensor, grid: PixelGrid, max_disp: int) -> tuple[Tensor, Tensor]:
    """δ and q = Rᵀp at the pixels of ``grid`` for a (B, 1, D, h, w) score volume.

    Returns δ (B·P,) and q (B·P, D), in the volume's dtype (float32 for half inputs).
    """
    dtype = torch.float32 if cost.dtype in (torch.float16, torch.bfloat16) else cost.dtype
    coarse = grid.sample(cost.to(dtype))[:, 0]  # (N, D)
    depth = coarse.shape[1]
    d0, d1, ld = linear_resize_indices(depth, max_disp, cost.device)
    ld = ld.to(dtype)
    fine = coarse[:, d0] * (1 - ld) + coarse[:, d1] * ld  # (N, K)
    probability = torch.softmax(fine, dim=1)
    delta = probability @ torch.arange(max_disp, dtype=dtype, device=cost.device)
    weights = coarse.new_zeros(coarse.shape)
    weights.index_add_(1, d0, probability * (1 - ld))
    weights.index_add_(1, d1, probability * ld)
    return delta, weights


def nig_at_pixels(
    logits: Tensor, grid: PixelGrid, delta: Tensor, weights: Tensor, activation: NIGActivation
) -> NIG:
    """Evidence logit volumes (B, 3, D, h, w) → NIG with fields (B·P,) at the pixels of ``grid``.

    ``delta``/``weights`` come from :func:`matching_weights` for the same pixels.
    """
    sampled = grid.sample(logits.to(weights.dtype))  # (N, 3, D)
    logit = torch.einsum("ncd,nd->nc", sampled, weights)
    gamma, alpha, beta = activation(logit[:, 0], logit[:, 1], logit[:, 2])
    return NIG(delta, gamma, alpha, beta, validate_values=False)
