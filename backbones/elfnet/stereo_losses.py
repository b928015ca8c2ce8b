"""STTR's auxiliary stereo losses (relative response, low-resolution Smooth-L1, occlusion binary entropy).

ELFNet keeps these three terms of the Stereo Transformer (Li et al., ICCV 2021) next to its evidential
terms. Each function here is a masked mean that

* treats a pixel outside its mask as absent: neither its value nor its gradient can leak in, even when
  the prediction or the target holds ``inf``/``NaN`` there (inputs are replaced by safe values *before*
  any non-linear op, so no ``0·inf`` appears in the backward pass);
* returns ``0`` (still attached to the graph, with zero gradient) when its mask is empty, instead of the
  ``NaN`` that ``tensor[mask].mean()`` gives.

Shapes: ``B`` batch, ``H×W`` full resolution, ``h×w`` the STTR sampled grid (rows/columns kept with
stride ``downsample``).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import Tensor

#: Added inside the logarithms of the relative-response and binary-entropy losses (as STTR does).
LOG_EPS = 1e-6


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over ``mask`` (same shape, bool); ``0`` with zero gradient when ``mask`` is empty.

    ``values`` must be finite where ``mask`` is False (sanitise inputs first); the result is a 0-dim tensor.
    """
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / mask.sum().clamp_min(1).to(values.dtype)


def sampled_positions(size: int, downsample: int, batch: int, device: torch.device) -> Tensor:
    """STTR's sampled indices along one image axis: ``downsample//2, downsample//2 + downsample, …``.

    Returns an int64 tensor of shape ``(batch, ceil((size - downsample//2) / downsample))``.
    """
    if downsample < 1:
        raise ValueError(f"downsample must be >= 1, got {downsample}")
    positions = torch.arange(downsample // 2, size, downsample, device=device, dtype=torch.long)
    return positions.unsqueeze(0).expand(batch, -1)


def sample_grid(full_res: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    """Pick the STTR grid out of a full-resolution map, per sample.

    Args:
        full_res: ``(B, H, W)`` tensor of any dtype (bool masks included).
        rows: ``(B, h)`` int64 row indices; cols: ``(B, w)`` int64 column indices.

    Returns:
        ``(B, h, w)`` with ``out[b, i, j] = full_res[b, rows[b, i], cols[b, j]]``.
    """
    batch, height, _ = full_res.shape
    rows = rows.to(full_res.device).expand(batch, -1)
    cols = cols.to(full_res.device).expand(batch, -1)
    kept_cols = torch.gather(full_res, 2, cols.unsqueeze(1).expand(batch, height, cols.shape[1]))
    return torch.gather(kept_cols, 1, rows.unsqueeze(2).expand(batch, rows.shape[1], cols.shape[1]))


def relative_response_loss(
    gt_response: Tensor,
    valid: Tensor,
    occluded_responses: Iterable[Tensor | None] = (),
    eps: float = LOG_EPS,
) -> Tensor:
    """Relative response loss: mean of ``−log(r + eps)`` over every supervised attention response.

    The supervised responses are the optimal-transport attention interpolated at the true match of each
    valid (non-occluded) low-resolution pixel, plus the dustbin responses of the occluded pixels of the
    left and right images. All of them enter one pooled mean.

    Args:
        gt_response: ``(B, h, w)`` attention at the ground-truth match, in ``[0, ∞)``.
        valid: ``(B, h, w)`` bool, pixels whose ``gt_response`` is supervised.
        occluded_responses: tensors of any shape (STTR gives flat ``(N,)`` vectors) whose every element is
            a supervised dustbin response; ``None`` entries are skipped.
        eps: added inside the logarithm.

    Returns:
        0-dim tensor; ``0`` when nothing is supervised.
    """
    matched = torch.where(valid, gt_response, torch.ones_like(gt_response))
    total = torch.where(valid, -torch.log(matched + eps), torch.zeros_like(matched)).sum()
    count = valid.sum().to(total.dtype)
    for responses in occluded_responses:
        if responses is None:
            continue
        responses = responses.to(total.dtype)
        total = total + (-torch.log(responses + eps)).sum()
        count = count + responses.numel()
    return total / count.clamp_min(1)


def low_res_smooth_l1(pred: Tensor, target: Tensor, valid: Tensor, beta: float = 1.0) -> Tensor:
    """Smooth-L1 (Huber with transition ``beta``) between ``pred`` and ``target``, averaged over ``valid``.

    Args:
        pred, target: ``(B, h, w)`` disparities (STTR's raw low-resolution disparity and the sampled GT).
        valid: ``(B, h, w)`` bool.

    Returns:
        0-dim tensor; ``0`` when ``valid`` is empty.
    """
    safe_pred = torch.where(valid, pred, torch.zeros_like(pred))
    safe_target = torch.where(valid, target, torch.zeros_like(target))
    per_pixel = F.smooth_l1_loss(safe_pred, safe_target, reduction="none", beta=beta)
    return masked_mean(per_pixel, valid)


def occlusion_binary_entropy(
    occ_pred: Tensor, occ_mask: Tensor, valid: Tensor, eps: float = LOG_EPS
) -> Tensor:
    """Binary cross-entropy of the occlusion probability, pooled over occluded and valid pixels.

    Occluded pixels (``occ_mask``) contribute ``−log(p + eps)``, valid pixels contribute
    ``−log(1 − p + eps)``; one mean is taken over both sets together (a pixel in both counts twice, as in
    STTR; with STTR's data pipeline the two sets are disjoint because occluded disparities are zeroed).

    Args:
        occ_pred: ``(B, H, W)`` occlusion probability in ``[0, 1]``.
        occ_mask: ``(B, H, W)`` bool ground-truth occlusion.
        valid: ``(B, H, W)`` bool pixels known to be visible (valid disparity).

    Returns:
        0-dim tensor; ``0`` when both sets are empty.
    """
    as_occluded = torch.where(occ_mask, occ_pred, torch.ones_like(occ_pred))
    as_visible = torch.where(valid, occ_pred, torch.zeros_like(occ_pred))
    zeros = torch.zeros_like(occ_pred)
    total = (
        torch.where(occ_mask, -torch.log(as_occluded + eps), zeros).sum()
        + torch.where(valid, -torch.log(1.0 - as_visible + eps), zeros).sum()
    )
    count = (occ_mask.sum() + valid.sum()).clamp_min(1).to(total.dtype)
    return total / count
