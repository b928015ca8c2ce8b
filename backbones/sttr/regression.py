"""STTR's regression head: from raw row attention to disparity and occlusion.

1. Optimal transport with a learnable dustbin score φ turns the raw attention (B, H', W', W') into a
   matching plan (B, H', W'+1, W'+1).
2. Low-resolution disparity: for each left pixel i, the most attended right pixel j* and its two
   neighbours, re-normalised, give disparity Σ p_j·max(i − j, 0) (in sampled-column units); the
   matched mass Σ p_j gives occlusion 1 − Σ p_j. Where the mass is degenerate it is replaced by 1: at
   the ground-truth occluded pixels when an occlusion mask is given, else wherever it is below 0.1.
3. Upsampling: disparity × (W / W'), nearest-neighbour resized to H×W, normalised per sample
   (mean, unbiased std) and refined with the image by the context adjustment layer.
4. Training targets (when ground truth is given): the plan's response at the true match
   (``gt_response``), and its dustbin mass at occluded left/right pixels (``gt_response_occ_*``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .context_adjustment import ContextAdjustmentLayer
from .optimal_transport import SINKHORN_ITERATIONS, optimal_transport

DEGENERATE_MASS = 0.1  # matched mass below this is treated as "no match" when no occlusion mask is given
NORMALISATION_EPS = 1e-6


@dataclass(frozen=True)
class Sampling:
    """Every ``step``-th row and column from ``offset`` on (STTR's ``downsample``).

    ``start`` sets the offset; by default it is STTR's ``step // 2``. Features that a strided network
    computed (token ``j`` centred on pixel ``step·j``) use ``start=0``.
    """

    step: int = 3
    start: int | None = None

    @property
    def offset(self) -> int:
        return self.step // 2 if self.start is None else self.start

    def count(self, size: int) -> int:
        """Number of sampled positions out of ``size``."""
        return len(range(self.offset, size, self.step))

    def __call__(self, x: Tensor) -> Tensor:
        """Sample the last two dims of (..., H, W) → (..., H', W') (a view)."""
        return x[..., self.offset :: self.step, self.offset :: self.step]


def low_res_disparity(plan: Tensor, occluded: Tensor | None) -> tuple[Tensor, Tensor]:
    """3-tap window around the argmax of each row of the matched plan.

    Args:
        plan: (B, H', W', W') matching probabilities (left pixel i × right pixel j), dustbins removed.
        occluded: (B, H', W') bool ground-truth occlusion at the sampled pixels, or ``None``.
    Returns:
        disparity (B, H', W') in sampled-column units, and the window's matched mass (B, H', W', 1)
        after the degenerate-mass replacement.
    """
    width = plan.shape[-1]
    best = plan.argmax(dim=-1)
    window = torch.stack([best - 1, best, best + 1], dim=-1)  # (B, H', W', 3), may reach −1 and W'
    weights = F.pad(plan, [1, 1]).gather(-1, window + 1)
    mass = weights.sum(-1, keepdim=True)
    if occluded is None:
        mass = torch.where(mass < DEGENERATE_MASS, torch.ones_like(mass), mass)
    else:
        mass = mass.masked_fill(occluded[..., None], 1.0)
    column = torch.arange(width, device=plan.device, dtype=plan.dtype)[:, None]
    inside = (window >= 0) & (window < width)
    shift = torch.where(inside, (column - window.to(plan.dtype)).clamp(min=0), torch.zeros((), dtype=plan.dtype))
    return (weights / mass * shift).sum(-1), mass


def sample_linear(source: Tensor, position: Tensor) -> Tensor:
    """Linear interpolation of ``source`` (..., N) at ``position`` (..., 1) along the last dim.

    Indices are clamped to [0, N−1]; the weights use the clamped floor, as the official code does
    (so positions left of 0 extrapolate from element 0). Returns (...).
    """
    last = source.shape[-1] - 1
    low = position.floor().long().clamp(0, last)
    high = position.ceil().long().clamp(0, last)
    weight_high = position - low
    out = source.gather(-1, low) * (1 - weight_high) + source.gather(-1, high) * weight_high
    return out.squeeze(-1)


class RegressionHead(nn.Module):
    """Raw attention → disparity / occlusion at low and full resolution (see the module docstring).

    Parameters: ``phi`` (the dustbin score) and ``cal`` (:class:`ContextAdjustmentLayer`).
    """

    def __init__(self, cal: ContextAdjustmentLayer, sinkhorn_iterations: int = SINKHORN_ITERATIONS) -> None:
        super().__init__()
        self.cal = cal
        self.phi = nn.Parameter(torch.tensor(0.0))
        self.sinkhorn_iterations = sinkhorn_iterations

    def forward(
        self,
        raw_attention: Tensor,
        left: Tensor,
        sampling: Sampling,
        disp: Tensor | None = None,
        occ_mask: Tensor | None = None,
        occ_mask_right: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """
        Args:
            raw_attention: (B, H', W', W') last-layer cross-attention logits (−inf above the diagonal).
            left: (B, 3, H, W) normalised left image.
            sampling: the row/column sampling that produced H', W'.
            disp: (B, H, W) ground-truth disparity, optional.
            occ_mask, occ_mask_right: (B, H, W) bool ground-truth occlusion, optional.
        Returns:
            ``disp_pred``, ``occ_pred`` (B, H, W); ``disp_pred_low_res`` (in pixels), ``occ_pred_low_res``
            (B, H', W'); ``attn_ot`` (B, H', W'+1, W'+1); with ground truth also ``gt_response``
            (B, H', W'), ``gt_response_occ_left`` / ``gt_response_occ_right`` (1-D, masked values).
        """
        width = left.shape[-1]
        scale = width / float(raw_attention.shape[-1])
        # transport and disparity maths in at least float32 (e.g. under bf16 autocast)
        raw_attention = raw_attention.to(torch.promote_types(raw_attention.dtype, torch.float32))
        plan = optimal_transport(raw_attention, self.phi, self.sinkhorn_iterations)
        matched = plan[..., :-1, :-1]
        out: dict[str, Tensor] = {"attn_ot": plan}

        if disp is not None:
            columns = torch.linspace(0, width - 1, width, device=disp.device, dtype=disp.dtype)
            target = sampling(columns - disp)[..., None] / scale  # true match, in sampled-column units
            out["gt_response"] = sample_linear(matched, target)

        occluded = None
        if occ_mask is not None:
            occluded = sampling(occ_mask)
            out["gt_response_occ_left"] = plan[..., :-1, -1][occluded]
            if occ_mask_right is not None:
                out["gt_response_occ_right"] = plan[..., -1, :-1][sampling(occ_mask_right)]

        disparity, mass = low_res_disparity(matched, occluded)
        occlusion = 1.0 - mass.squeeze(-1)
        out["occ_pred_low_res"] = occlusion
        out["disp_pred_low_res"] = disparity * scale
        out["disp_pred"], out["occ_pred"] = self._refine(out["disp_pred_low_res"], occlusion, left)
        return out

    def _refine(self, disparity: Tensor, occlusion: Tensor, left: Tensor) -> tuple[Tensor, Tensor]:
        """Low-res disparity (pixels) and occlusion (B, H', W') → full-resolution refined (B, H, W) each."""
        size = left.shape[-2:]
        disp_up = F.interpolate(disparity[:, None], size=size, mode="nearest")
        occ_up = F.interpolate(occlusion[:, None], size=size, mode="nearest")
        mean = disp_up.mean(dim=(1, 2, 3), keepdim=True)
        std = disp_up.std(dim=(1, 2, 3), keepdim=True) + NORMALISATION_EPS
        refined, occ = self.cal((disp_up - mean) / std, (occ_up - 0.5) / 0.5, left)
        return (refined * std + mean).squeeze(1), occ.squeeze(1).to(disparity.dtype)
