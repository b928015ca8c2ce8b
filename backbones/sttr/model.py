"""The STTR evidential branch of ELFNet: STTR (SPP backbone, dense tokenizer, row transformer,
optimal-transport regression, context adjustment) plus three evidential heads giving NIG(δ, γ, α, β).

Numerically it is the official ELFNet's ``sttr`` sub-module at batch size 1, in train and eval mode;
a batch of any size gives every sample its batch-of-one result (the official BatchNorm statistics,
CAL normalisation and head reshape mix samples; here all three are per sample).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from evidential_fusion.compose import BranchOutput
from evidential_fusion.contract import InputContract
from evidential_fusion.heads import DEFAULT_MIN_EVIDENCE, NIGActivation
from evidential_fusion.nig import NIG
from evidential_fusion.validation import StereoInputError, validate_stereo_pair
from evidential_fusion_backbones.common.contracts import STTR_GROUND_TRUTH, stereo_contract
from evidential_fusion_backbones.common.memory import LARGE_IMAGE_PIXELS, release_freed_heap

from .backbone import MIN_INPUT_SIZE, SppBackbone
from .context_adjustment import ContextAdjustmentLayer
from .layers import PairBatchNorm2d
from .optimal_transport import SINKHORN_ITERATIONS
from .position_encoding import relative_sine_table
from .regression import RegressionHead, Sampling
from .tokenizer import Tokenizer
from .transformer import Transformer
from .uncertainty_head import UncertaintyHead


class STTRBranch(nn.Module):
    """STTR + evidential heads; ``forward(left, right, ...)`` → :class:`BranchOutput`.

    Args (defaults are ELFNet's):
        hidden_dim, num_heads, num_attn_layers: transformer width, heads and depth.
        downsample: attention runs on every ``downsample``-th row and column (from ``downsample // 2``).
        cal_num_blocks, cal_feat_dim, cal_expansion_ratio: context adjustment layer size.
        sinkhorn_iterations: optimal-transport iterations.
        uncertainty_dim: width of the evidential heads.
        min_evidence: floor added after softplus to γ, α−1 and β (the core's default; 0 = official).
        gradient_checkpointing: recompute the tokenizer, transformer layers and CAL in backward
            (training only; never active in eval or without autograd). On by default, as in the
            official STTR, whose attention layers always recompute: measured on the project's 2-core
            CPU, an ELFNet training step at 128×256 peaks about 1 GB lower with it (3.15 against
            4.08 GB in ``benchmarks/elfnet_speed.py --train-step``) and takes about 3 % longer on
            average over three paired runs (19.0–20.8 s against 18.2–20.7 s).

    State-dict keys are the official ``sttr.*`` keys without the prefix.
    """

    min_input_size = (MIN_INPUT_SIZE, MIN_INPUT_SIZE)
    # fp32 inference activations per input pixel, the largest measured by benchmarks/memory_per_pixel.py
    inference_bytes_per_pixel = 4400
    #: ImageNet-normalised input, the Scene Flow augmentation, and its training ground truth (the
    #: attention target is built from the disparity and both occlusion masks); attention has no range.
    input_contract: InputContract = stereo_contract(ground_truth=STTR_GROUND_TRUTH)

    def __init__(
        self,
        hidden_dim: int = 128,
        num_heads: int = 8,
        num_attn_layers: int = 6,
        downsample: int = 3,
        cal_num_blocks: int = 8,
        cal_feat_dim: int = 16,
        cal_expansion_ratio: int = 4,
        sinkhorn_iterations: int = SINKHORN_ITERATIONS,
        uncertainty_dim: int = 32,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
        gradient_checkpointing: bool = True,
    ) -> None:
        super().__init__()
        if downsample < 1:
            raise ValueError(f"downsample must be >= 1, got {downsample}")
        self.hidden_dim = hidden_dim
        self.sampling = Sampling(downsample)
        self.gradient_checkpointing = gradient_checkpointing
        self.backbone = SppBackbone()
        self.tokenizer = Tokenizer(hidden_dim)
        self.transformer = Transformer(hidden_dim, num_heads, num_attn_layers, gradient_checkpointing)
        cal = ContextAdjustmentLayer(cal_num_blocks, cal_feat_dim, cal_expansion_ratio)
        self.regression_head = RegressionHead(cal, sinkhorn_iterations)
        self.uncertainty_head_1 = UncertaintyHead(2 * hidden_dim, uncertainty_dim)  # γ
        self.uncertainty_head_2 = UncertaintyHead(2 * hidden_dim, uncertainty_dim)  # α
        self.uncertainty_head_3 = UncertaintyHead(2 * hidden_dim, uncertainty_dim)  # β
        self.activation = NIGActivation(min_evidence)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The official initialisation: Kaiming-normal (fan-out) convs with zero bias, unit norms."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, (PairBatchNorm2d, nn.LayerNorm)):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    # ------------------------------------------------------------------ helpers
    def _maybe_checkpoint(self, function: Callable[..., Any], *args: Any) -> Any:
        if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(function, *args, use_reentrant=False)
        return function(*args)

    def _validate(self, left: Tensor, right: Tensor, ground_truth: dict[str, Tensor | None]) -> None:
        validate_stereo_pair(left, right)
        height, width = left.shape[-2:]
        if height < MIN_INPUT_SIZE or width < MIN_INPUT_SIZE:
            raise StereoInputError(
                f"STTR needs images of at least {MIN_INPUT_SIZE}x{MIN_INPUT_SIZE} pixels (its largest "
                f"spatial-pyramid pool averages 16x16 cells of the 1/8-resolution features); got "
                f"{height}x{width}. Pad the pair (e.g. zero-pad right/bottom) or resize it to at least "
                f"{MIN_INPUT_SIZE} in both dimensions"
            )
        expected = (left.shape[0], height, width)
        for name, value in ground_truth.items():
            if value is not None and tuple(value.shape) != expected:
                raise StereoInputError(f"{name} must have shape (B, H, W) = {expected}, got {tuple(value.shape)}")

    def _row_features(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """Images (B, 3, H, W) → sampled left and right token rows, each (B·H', W', C)."""
        tokens = self._maybe_checkpoint(
            lambda images: self.tokenizer(self.backbone(images)), torch.cat([left, right], dim=0)
        )
        sampled = self.sampling(tokens)  # (2B, C, H', W')
        rows = sampled.permute(0, 2, 3, 1).flatten(0, 1)  # (2B·H', W', C), sample-major
        return rows.chunk(2, dim=0)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        left: Tensor,
        right: Tensor,
        disp: Tensor | None = None,
        occ_mask: Tensor | None = None,
        occ_mask_right: Tensor | None = None,
        **kwargs: Any,
    ) -> BranchOutput:
        """
        Args:
            left, right: (B, 3, H, W) normalised images, H, W ≥ 121.
            disp: (B, H, W) ground-truth disparity (adds ``gt_response``).
            occ_mask, occ_mask_right: (B, H, W) bool ground-truth occlusion (adds
                ``gt_response_occ_left/right``; ``occ_mask`` also changes the low-res regression).
            kwargs: ignored (other branches' inputs).
        Returns:
            ``BranchOutput(nig=NIG(disp_pred, γ, α, β) each (B, H, W), extras)``, extras:
            ``occ_pred`` (B, H, W); ``disp_pred_low_res``, ``occ_pred_low_res`` (B, H', W');
            ``attn_raw`` (B, H', W', W'); ``attn_ot`` (B, H', W'+1, W'+1); with ground truth
            ``gt_response`` (B, H', W'), ``gt_response_occ_left``, ``gt_response_occ_right`` (1-D).
        """
        self._validate(left, right, {"disp": disp, "occ_mask": occ_mask, "occ_mask_right": occ_mask_right})
        release_freed_heap(left, LARGE_IMAGE_PIXELS)  # what an earlier branch freed: under the tokenizer
        batch, _, height, width = left.shape
        left_rows, right_rows = self._row_features(left, right)
        rows_per_sample = left_rows.shape[0] // batch
        sampled_width = left_rows.shape[1]

        table = relative_sine_table(sampled_width, width / float(sampled_width), self.hidden_dim, device=left.device)
        left_rows, right_rows, raw = self.transformer(left_rows, right_rows, table)
        raw = raw.unflatten(0, (batch, rows_per_sample))  # (B, H', W', W')

        regression = self._maybe_checkpoint(
            lambda *args: self.regression_head(*args), raw, left, self.sampling, disp, occ_mask, occ_mask_right
        )
        features = torch.cat([left_rows, right_rows], dim=-1)  # (B·H', W', 2C): left channels first
        features = features.unflatten(0, (batch, rows_per_sample)).permute(0, 3, 1, 2)
        size = (height, width)
        gamma, alpha, beta = self.activation(
            self.uncertainty_head_1.upsampled(features, size),
            self.uncertainty_head_2.upsampled(features, size),
            self.uncertainty_head_3.upsampled(features, size),
        )
        nig = NIG(regression.pop("disp_pred"), gamma, alpha, beta, validate_values=False)
        regression["attn_raw"] = raw
        return BranchOutput(nig=nig, extras=regression, occlusion=regression["occ_pred"])
