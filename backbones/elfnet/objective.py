"""The ELFNet training objective (paper §3.3, eq. 11) and the official training metrics.

Paper form::

    L = L_U(local) + λ1·L_U(global) + λ2·L_U(fused) + λ3·L_RR + λ4·L_BE,   λ = (1, 2, 1, 1), τ = 0.5

where ``L_U`` is the masked mean of the evidential NLL plus ``τ·|y−δ|·(2γ+α)`` (paper eqs. 3–5; the
core's :class:`evidential_fusion.losses.EvidentialLoss`), "local" is the PCWNet branch, "global" the STTR
branch, and ``L_RR``/``L_BE`` are STTR's relative-response and occlusion binary-entropy losses.

The official code (``module/loss.py`` at b2051cd) computes a few more terms and names them
differently; this module returns the official names so that logs and the reference fixtures line up:

==============  ================================================  ===============  ===============
name            term                                              official weight  paper (eq. 11)
==============  ================================================  ===============  ===============
``rr``          relative response on the STTR attention           1                λ3 = 1
``l1_raw``      Smooth-L1 of STTR's raw low-resolution disparity  1                absent
``l1``          ``L_U`` of the STTR (global) NIG (not an L1)      1                λ1 = 1
``l1_pcw``      ``L_U`` of the PCWNet (local) NIG                 1                1
``l1_combine``  ``L_U`` of the fused NIG                          2                λ2 = 2
``occ_be``      occlusion binary entropy of STTR's ``occ_pred``   1                λ4 = 1
==============  ================================================  ===============  ===============

The regulariser weight τ is ``weight_reg``: 0.05 in ``main.py``'s defaults, 0.5 in the paper and in the
official pre-training script (``--weight_reg 0.5``). Presets: :data:`PRESETS` / :meth:`ELFNetLoss.preset`.

Valid pixels are ``0 < disp < validation_max_disp`` (192). The evidential and Smooth-L1 terms are means
over the valid pixels of the whole batch (pooled, not per image). All losses are computed in float32,
even when the network ran in bf16/fp16 or under autocast. A batch without a single valid pixel (where
the official criterion returns ``None`` and the step is skipped) gives every loss ``0`` with zero
gradient, never ``NaN``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, ClassVar, Protocol

import torch
from torch import Tensor, nn

from evidential_fusion.losses import EvidentialLoss
from evidential_fusion.nig import NIG

from .stereo_losses import (
    low_res_smooth_l1,
    occlusion_binary_entropy,
    relative_response_loss,
    sample_grid,
    sampled_positions,
)

# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class ELFNetLossWeights:
    """Weight of each loss term in ``aggregated`` (field names = the official loss names)."""

    rr: float = 1.0
    l1_raw: float = 1.0
    l1: float = 1.0
    occ_be: float = 1.0
    l1_pcw: float = 1.0
    l1_combine: float = 2.0

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_mapping(
        cls, weights: Mapping[str, float], base: ELFNetLossWeights | None = None
    ) -> ELFNetLossWeights:
        """Override some weights of ``base`` (default: the official ones); unknown names raise."""
        unknown = sorted(set(weights) - set(cls.names()))
        if unknown:
            raise ValueError(f"unknown ELFNet loss term(s) {unknown}; the terms are {list(cls.names())}")
        return replace(base or cls(), **{name: float(value) for name, value in weights.items()})

    @classmethod
    def parse(cls, spec: str) -> ELFNetLossWeights:
        """Parse the official ``--loss_weight`` syntax, e.g. ``"rr:1.0, l1_raw:1.0, l1_combine:2.0"``."""
        pairs: dict[str, float] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            name, sep, value = item.partition(":")
            if not sep:
                raise ValueError(f"loss weight {item!r} is not of the form name:value")
            pairs[name.strip()] = float(value)
        return cls.from_mapping(pairs)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


#: ``main.py`` defaults.
OFFICIAL_WEIGHTS = ELFNetLossWeights()
#: Paper eq. 11 with λ = (1, 2, 1, 1): the three ``L_U`` terms, ``L_RR`` and ``L_BE``; no low-res Smooth-L1.
PAPER_WEIGHTS = ELFNetLossWeights(rr=1.0, l1_raw=0.0, l1=1.0, occ_be=1.0, l1_pcw=1.0, l1_combine=2.0)

#: Named configurations for :meth:`ELFNetLoss.preset`.
PRESETS: dict[str, dict[str, Any]] = {
    # main.py defaults (what the fixture ``losses`` entry was computed with).
    "official": {"weights": OFFICIAL_WEIGHTS, "weight_reg": 0.05},
    # scripts/elfnet_pretrain.sh: main.py defaults with --weight_reg 0.5 (fixture ``losses_weight_reg_0.5``).
    "official_pretrain": {"weights": OFFICIAL_WEIGHTS, "weight_reg": 0.5},
    # The paper's eq. 11 and §4.2: λ = (1, 2, 1, 1), τ = 0.5, nothing else.
    "paper": {"weights": PAPER_WEIGHTS, "weight_reg": 0.5},
}

# ----------------------------------------------------------------------------- inputs


class _Branch(Protocol):
    nig: NIG
    extras: Mapping[str, Any]


class _Composition(Protocol):
    """What the objective reads from the composition output (``evidential_fusion.compose.FusionOutput``)."""

    fused: NIG
    branches: Mapping[str, _Branch]


_REQUIRED_STTR_EXTRAS = ("disp_pred_low_res", "occ_pred", "gt_response")

# ----------------------------------------------------------------------------- the objective


class ELFNetLoss(nn.Module):
    """ELFNet's weighted training objective plus the official per-step metrics.

    Args:
        weights: an :class:`ELFNetLossWeights`, or a mapping overriding some official weights.
        weight_reg: τ, the evidence-regulariser weight inside each ``L_U`` (0.05 = ``main.py``,
            0.5 = paper and pre-training script).
        validation_max_disp: pixels with ``disp >= validation_max_disp`` are invalid (``None``: no bound).
        px_error_threshold: threshold (px) of the ``error_px`` count.
        d1_threshold: absolute threshold (px) of ``D1`` (the official code always uses 3, whatever
            ``px_error_threshold`` is); a pixel is a D1 outlier when its error is above this *and* above
            5 % of the ground truth.
        local_branch, global_branch: branch names in the composition (PCWNet and STTR).
        downsample: STTR's sampling stride, used to rebuild the low-resolution grid when neither the
            caller nor the STTR extras give ``sampled_rows``/``sampled_cols``.
    """

    #: The official metric names, logged again under names that say which output they score.
    log_aliases: ClassVar[dict[str, str]] = {"epe_global": "epe", "epe_local": "epe_pcw", "epe_fused": "epe_combine"}

    def __init__(
        self,
        weights: ELFNetLossWeights | Mapping[str, float] | None = None,
        weight_reg: float = 0.05,
        validation_max_disp: float | None = 192,
        px_error_threshold: float = 3,
        d1_threshold: float = 3,
        local_branch: str = "pcwnet",
        global_branch: str = "sttr",
        downsample: int = 3,
    ) -> None:
        super().__init__()
        if weights is None:
            weights = OFFICIAL_WEIGHTS
        elif not isinstance(weights, ELFNetLossWeights):
            weights = ELFNetLossWeights.from_mapping(weights)
        if weight_reg < 0 or not math.isfinite(weight_reg):
            raise ValueError(f"weight_reg must be a finite number >= 0, got {weight_reg}")
        self.weights = weights
        self.weight_reg = float(weight_reg)
        self.validation_max_disp = validation_max_disp
        self.px_error_threshold = float(px_error_threshold)
        self.d1_threshold = float(d1_threshold)
        self.local_branch = local_branch
        self.global_branch = global_branch
        self.downsample = int(downsample)
        self.uncertainty = EvidentialLoss(tau=self.weight_reg)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ELFNetLoss:
        """Build one of :data:`PRESETS` (``"official"``, ``"official_pretrain"``, ``"paper"``)."""
        if name not in PRESETS:
            raise ValueError(f"unknown ELFNet loss preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def extra_repr(self) -> str:
        return (
            f"weights={self.weights.as_dict()}, weight_reg={self.weight_reg}, "
            f"validation_max_disp={self.validation_max_disp}, px_error_threshold={self.px_error_threshold}"
        )

    # ------------------------------------------------------------------ forward
    def valid_mask(self, disp: Tensor) -> Tensor:
        """Pixels with usable ground truth: ``0 < disp < validation_max_disp`` (NaN is invalid)."""
        valid = disp > 0
        if self.validation_max_disp is not None:
            valid = valid & (disp < self.validation_max_disp)
        return valid

    def forward(
        self,
        output: _Composition,
        disp: Tensor,
        occ_mask: Tensor | None = None,
        occ_mask_right: Tensor | None = None,
        *,
        sampled_rows: Tensor | None = None,
        sampled_cols: Tensor | None = None,
    ) -> OrderedDict[str, Tensor]:
        """Compute every loss term, ``aggregated`` and the official metrics.

        Args:
            output: the composition output: ``.fused`` (NIG), ``.branches[local_branch].nig``,
                ``.branches[global_branch].nig`` and ``.branches[global_branch].extras`` with
                ``disp_pred_low_res`` (B,h,w), ``occ_pred`` (B,H,W), ``gt_response`` (B,h,w) and, when
                the branch saw occlusion ground truth, ``gt_response_occ_left``/``_right`` (flat).
                NIG fields are (B,H,W).
            disp: (B,H,W) ground-truth disparity (invalid pixels ``<= 0``, or ``>= validation_max_disp``).
            occ_mask: (B,H,W) bool ground-truth occlusion of the left image (``None``: no occlusion).
            occ_mask_right: accepted for symmetry and unused here: the right-image occlusion enters the
                loss only through ``gt_response_occ_right``, which the STTR branch computes.
            sampled_rows, sampled_cols: (B,h) / (B,w) int64 STTR grid; default: the STTR extras' entries
                of the same name, else ``arange(downsample // 2, size, downsample)``.

        Returns:
            Ordered dict (official key order) of 0-dim tensors: the losses ``rr, l1_raw, l1, l1_pcw,
            l1_combine, occ_be, aggregated`` (float32, differentiable) and, detached, for the STTR output
            (no suffix), PCWNet (``_pcw``) and the fused output (``_combine``): ``error_px``, ``total_px``,
            ``epe``, ``D1``, plus ``iou`` for STTR's occlusion. See :func:`official_disparity_metrics` and
            :func:`two_class_occlusion_iou` for their exact (official) semantics.
        """
        if disp.dim() != 3:
            raise ValueError(f"disp must have shape (B, H, W), got {tuple(disp.shape)}")
        local, sttr = self._branch(output, self.local_branch), self._branch(output, self.global_branch)
        extras = sttr.extras
        missing = [key for key in _REQUIRED_STTR_EXTRAS if extras.get(key) is None]
        if missing:
            raise ValueError(
                f"the {self.global_branch!r} branch extras lack {missing}: run the STTR branch with the "
                "ground truth (disp, occ_mask, occ_mask_right) to get its training outputs"
            )

        with torch.autocast(device_type=disp.device.type, enabled=False):
            target = disp.float()
            valid = self.valid_mask(target)
            occluded = torch.zeros_like(valid) if occ_mask is None else occ_mask.to(torch.bool)
            rows, cols = self._sampled_grid(extras, target, sampled_rows, sampled_cols)
            valid_low = sample_grid(valid, rows, cols)
            target_low = sample_grid(target, rows, cols)
            low_res_disp = extras["disp_pred_low_res"].float()
            if low_res_disp.shape != valid_low.shape:
                raise ValueError(
                    f"disp_pred_low_res has shape {tuple(low_res_disp.shape)} but the sampled grid is "
                    f"{tuple(valid_low.shape)}; pass the STTR sampled_rows/sampled_cols"
                )
            occ_pred = extras["occ_pred"].float()

            losses: OrderedDict[str, Tensor] = OrderedDict()
            losses["rr"] = relative_response_loss(
                extras["gt_response"].float(),
                valid_low,
                (extras.get("gt_response_occ_left"), extras.get("gt_response_occ_right")),
            )
            losses["l1_raw"] = low_res_smooth_l1(low_res_disp, target_low, valid_low)
            losses["l1"] = self.uncertainty(sttr.nig.float(), target, valid)
            losses["l1_pcw"] = self.uncertainty(local.nig.float(), target, valid)
            losses["l1_combine"] = self.uncertainty(output.fused.float(), target, valid)
            losses["occ_be"] = occlusion_binary_entropy(occ_pred, occluded, valid)

            # No valid pixel at all: the official criterion skips the step; here every term becomes 0
            # (still attached to the graph, so backward() works and gives zero gradients). No host sync.
            any_valid = valid.any().to(torch.float32)
            for name in list(losses):
                losses[name] = losses[name] * any_valid
            weights = self.weights.as_dict()
            losses["aggregated"] = sum(weights[name] * losses[name] for name in ELFNetLossWeights.names())

            with torch.no_grad():
                self._add_metrics(losses, sttr.nig.delta, target, valid, "")
                losses["iou"] = two_class_occlusion_iou(occ_pred, occluded, valid)
                self._add_metrics(losses, local.nig.delta, target, valid, "_pcw")
                self._add_metrics(losses, output.fused.delta, target, valid, "_combine")
        return _official_order(losses)

    # ------------------------------------------------------------------ helpers
    def _branch(self, output: _Composition, name: str) -> _Branch:
        try:
            return output.branches[name]
        except KeyError:
            raise KeyError(
                f"ELFNetLoss needs a branch named {name!r}; the composition has {sorted(output.branches)}"
            ) from None

    def _sampled_grid(
        self, extras: Mapping[str, Any], disp: Tensor, rows: Tensor | None, cols: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        batch, height, width = disp.shape
        rows = rows if rows is not None else extras.get("sampled_rows")
        cols = cols if cols is not None else extras.get("sampled_cols")
        if rows is None:
            rows = sampled_positions(height, self.downsample, batch, disp.device)
        if cols is None:
            cols = sampled_positions(width, self.downsample, batch, disp.device)
        return rows.long(), cols.long()

    def _add_metrics(
        self, out: dict[str, Tensor], pred: Tensor, target: Tensor, valid: Tensor, suffix: str
    ) -> None:
        metrics = official_disparity_metrics(
            pred.detach().float(), target, valid, self.px_error_threshold, self.d1_threshold
        )
        for name, value in metrics.items():
            out[name + suffix] = value


_OFFICIAL_KEY_ORDER = (
    "rr", "l1_raw", "l1", "l1_pcw", "l1_combine", "occ_be", "aggregated",
    "error_px", "total_px", "epe", "D1", "iou",
    "error_px_pcw", "total_px_pcw", "epe_pcw", "D1_pcw",
    "error_px_combine", "total_px_combine", "epe_combine", "D1_combine",
)  # fmt: skip


def _official_order(values: Mapping[str, Tensor]) -> OrderedDict[str, Tensor]:
    return OrderedDict((key, values[key]) for key in _OFFICIAL_KEY_ORDER)


# ----------------------------------------------------------------------------- metrics


def official_disparity_metrics(
    pred: Tensor, target: Tensor, valid: Tensor, px_threshold: float = 3, d1_threshold: float = 3
) -> dict[str, Tensor]:
    """The official per-step disparity metrics, with their (quirky) batch semantics kept for parity.

    Each image ``b`` is scored on its valid pixels ``V_b`` with error ``E = |pred − target|``:

    * ``error_px``: the **count** of pixels with ``E > px_threshold`` (not a rate);
    * ``epe``: mean ``E``;
    * ``D1``: fraction with ``E > d1_threshold`` and ``E / |target| > 0.05`` (KITTI D1 when 3 px);

    and the batch value is the **mean over images** of these per-image numbers. So for batch size B > 1,
    ``error_px`` is the mean count per image while ``total_px`` is the **sum** of ``|V_b|`` over the
    batch: ``error_px / total_px`` (the official "px error rate") is then B times too small. As in the
    official code, an image is left out of the mean when ``|V_b| < 0.1 · #(target_b > 0)``; unlike it, an
    image with no valid pixel is left out too (the official code would give NaN). With no image left the
    metrics are 0.

    Args:
        pred, target: (B,H,W) float disparities; valid: (B,H,W) bool.

    Returns:
        ``error_px``, ``epe``, ``D1`` (float32 0-dim) and ``total_px`` (int64 0-dim).
    """
    safe_pred = torch.where(valid, pred, target)
    error = torch.where(valid, (safe_pred - target).abs(), torch.zeros_like(target))
    n_valid = valid.sum(dim=(1, 2)).to(torch.float32)
    n_positive = (target > 0).sum(dim=(1, 2)).to(torch.float32)
    kept = (n_valid > 0) & ~(n_valid < 0.1 * n_positive)
    relative = error / target.abs()
    bad = valid & (error > px_threshold)
    d1_outlier = valid & (error > d1_threshold) & (relative > 0.05)
    per_image = {
        "error_px": bad.sum(dim=(1, 2)).to(torch.float32),
        "epe": error.sum(dim=(1, 2)) / n_valid.clamp_min(1),
        "D1": d1_outlier.sum(dim=(1, 2)).to(torch.float32) / n_valid.clamp_min(1),
    }
    n_kept = kept.sum().clamp_min(1).to(torch.float32)
    metrics = {
        name: torch.where(kept, value, torch.zeros_like(value)).sum() / n_kept
        for name, value in per_image.items()
    }
    return {
        "error_px": metrics["error_px"],
        "total_px": valid.sum(),
        "epe": metrics["epe"],
        "D1": metrics["D1"],
    }


def two_class_occlusion_iou(occ_pred: Tensor, occ_mask: Tensor, valid: Tensor, threshold: float = 0.5) -> Tensor:
    """The official two-class occlusion IoU, pooled over the batch.

    With ``P = occ_pred > threshold`` (predicted occluded), ``O = occ_mask`` and ``V = valid``:

        iou = (|P ∩ O| + |¬P ∩ V|) / (|(P ∩ V) ∪ O| + |(¬P ∩ O) ∪ V|)

    i.e. the occluded-class and visible-class intersections over their unions, summed before dividing.
    Pixels in neither ``O`` nor ``V`` do not count. When ``O`` and ``V`` are disjoint (as in the official
    data pipeline, which zeroes occluded disparities) this is ``n_right / (n_right + 2·n_wrong)`` over the
    pixels of ``O ∪ V``. Returns a float32 0-dim tensor (0 if the union is empty).
    """
    predicted = occ_pred > threshold
    intersection = (predicted & occ_mask).sum() + (~predicted & valid).sum()
    union = ((predicted & valid) | occ_mask).sum() + ((~predicted & occ_mask) | valid).sum()
    return intersection.to(torch.float32) / union.clamp_min(1).to(torch.float32)
