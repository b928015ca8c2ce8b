"""STTR-lite on another network's features: the attention branch of a trunk-sharing composition.

STTR matches rows by attention on features its own backbone and tokenizer compute at full resolution
and then subsample. This branch instead takes features that a (usually pretrained, frozen) network
already computed at 1/``stride`` resolution, e.g. PSMNet's 32-channel SPP features at 1/4:

1. a small tokenizer (3×3 conv to ``hidden_dim``, two residual 3×3 blocks, a 1×1 conv) per image;
2. STTR's row transformer (self attention on each image, cross attention between them) on every
   feature row; token ``j`` is centred on pixel ``stride·j`` (``Sampling(stride, start=0)``);
3. STTR's optimal-transport regression and context adjustment to full resolution, with the image;
4. STTR's three evidential heads on the final tokens → NIG(δ, γ, α, β) at full resolution.

The pair is zero-padded at the top and on the right to a multiple of ``pad_multiple`` (PSMNet's
convention, so that both branches see the same features) and the outputs are cropped back.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion.compose import BranchOutput
from evidential_fusion.contract import InputContract
from evidential_fusion.heads import DEFAULT_MIN_EVIDENCE, NIGActivation
from evidential_fusion.nig import NIG
from evidential_fusion.validation import StereoInputError, validate_stereo_pair
from evidential_fusion_backbones.common.contracts import STTR_GROUND_TRUTH, stereo_contract
from evidential_fusion_backbones.common.padding import pad_top_right

from .context_adjustment import ContextAdjustmentLayer
from .optimal_transport import SINKHORN_ITERATIONS
from .position_encoding import relative_sine_table
from .regression import RegressionHead, Sampling
from .transformer import Transformer
from .uncertainty_head import UncertaintyHead

FeatureFunction = Callable[[Tensor], Tensor]


class ResidualConvBlock(nn.Module):
    """x + conv3×3(ReLU(conv3×3(x))), then ReLU; (B, C, h, w) → (B, C, h, w). No normalisation, so a
    sample's output never depends on the rest of its batch."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class FeatureTokenizer(nn.Sequential):
    """(B, in_channels, h, w) features → (B, hidden_dim, h, w) tokens."""

    def __init__(self, in_channels: int, hidden_dim: int) -> None:
        super().__init__(
            nn.Conv2d(in_channels, hidden_dim, 3, padding=1), nn.ReLU(),
            ResidualConvBlock(hidden_dim), ResidualConvBlock(hidden_dim),
            nn.Conv2d(hidden_dim, hidden_dim, 1),
        )


class FeatureSTTRBranch(nn.Module):
    """STTR's attention, regression and evidential heads on precomputed 1/``stride`` features.

    Args:
        feature_channels: channels of the features (32 for PSMNet).
        stride: their resolution divisor (4 for PSMNet).
        hidden_dim, num_heads, num_attn_layers: transformer width, heads and depth.
        cal_num_blocks, cal_feat_dim, cal_expansion_ratio: context adjustment layer size.
        sinkhorn_iterations: optimal-transport iterations.
        uncertainty_dim: width of the evidential heads.
        min_evidence: floor added after softplus to γ, α−1 and β.
        pad_multiple: the pair is padded (top, right) to a multiple of this before features are taken.
        features: the function (B, 3, H, W) → (B, feature_channels, H/stride, W/stride) used when the
            caller passes no ``features``; it is not registered as a submodule (its owner keeps it).

    Example:
        >>> branch = FeatureSTTRBranch(feature_channels=8, hidden_dim=16, num_heads=2, num_attn_layers=1)
        >>> left, right = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
        >>> feats = (torch.rand(1, 8, 8, 12), torch.rand(1, 8, 8, 12))
        >>> branch(left, right, features=feats).nig.delta.shape
        torch.Size([1, 32, 48])
    """

    #: As STTR's: ImageNet-normalised input, the Scene Flow augmentation and its training ground truth.
    input_contract: InputContract = stereo_contract(ground_truth=STTR_GROUND_TRUTH)

    def __init__(
        self,
        feature_channels: int = 32,
        stride: int = 4,
        hidden_dim: int = 128,
        num_heads: int = 8,
        num_attn_layers: int = 4,
        cal_num_blocks: int = 8,
        cal_feat_dim: int = 16,
        cal_expansion_ratio: int = 4,
        sinkhorn_iterations: int = SINKHORN_ITERATIONS,
        uncertainty_dim: int = 32,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
        pad_multiple: int = 16,
        features: FeatureFunction | None = None,
    ) -> None:
        super().__init__()
        if stride < 1 or pad_multiple % stride:
            raise ValueError(f"stride must be >= 1 and divide pad_multiple, got {stride} and {pad_multiple}")
        self.hidden_dim = hidden_dim
        self.stride = stride
        self.pad_multiple = pad_multiple
        self.sampling = Sampling(stride, start=0)
        self.__dict__["_feature_function"] = features  # not a submodule: its owner saves it
        self.tokenizer = FeatureTokenizer(feature_channels, hidden_dim)
        self.transformer = Transformer(hidden_dim, num_heads, num_attn_layers)
        cal = ContextAdjustmentLayer(cal_num_blocks, cal_feat_dim, cal_expansion_ratio)
        self.regression_head = RegressionHead(cal, sinkhorn_iterations)
        self.uncertainty_head_1 = UncertaintyHead(2 * hidden_dim, uncertainty_dim)  # γ
        self.uncertainty_head_2 = UncertaintyHead(2 * hidden_dim, uncertainty_dim)  # α
        self.uncertainty_head_3 = UncertaintyHead(2 * hidden_dim, uncertainty_dim)  # β
        self.activation = NIGActivation(min_evidence)
        for module in self.modules():
            if isinstance(module, nn.Conv2d) and not hasattr(module, "weight_g"):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def compute_features(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """Features of a padded pair with the ``features`` function given at construction."""
        function = self.__dict__["_feature_function"]
        if function is None:
            raise ValueError("FeatureSTTRBranch was built without a feature function: pass features=(left, right)")
        both = function(torch.cat([left, right], dim=0))
        return both.chunk(2, dim=0)

    def forward(
        self,
        left: Tensor,
        right: Tensor,
        disp: Tensor | None = None,
        occ_mask: Tensor | None = None,
        occ_mask_right: Tensor | None = None,
        features: tuple[Tensor, Tensor] | None = None,
        **kwargs: Any,
    ) -> BranchOutput:
        """
        Args:
            left, right: (B, 3, H, W) normalised images.
            disp, occ_mask, occ_mask_right: optional (B, H, W) ground truth (training outputs, as STTR);
                with ground truth, H and W must be multiples of ``pad_multiple``.
            features: the padded pair's features, each (B, C, Hp/stride, Wp/stride), where (Hp, Wp) is
                (H, W) padded at the top and on the right to a multiple of ``pad_multiple``; computed
                with the construction-time feature function when ``None``.
            kwargs: ignored (other branches' inputs).
        Returns:
            ``BranchOutput(nig, extras)`` as :class:`~.model.STTRBranch` (fields (B, H, W)), extras also
            ``sampled_rows`` / ``sampled_cols`` (1, h) / (1, w): the pixel rows and columns of the tokens
            (in the padded frame), and ``tokens`` (B, 2·hidden_dim, h, w): what the evidential heads see.
        """
        validate_stereo_pair(left, right)
        batch, _, height, width = left.shape
        for name, value in {"disp": disp, "occ_mask": occ_mask, "occ_mask_right": occ_mask_right}.items():
            if value is not None and tuple(value.shape) != (batch, height, width):
                raise StereoInputError(
                    f"{name} must have shape (B, H, W) = {(batch, height, width)}, got {tuple(value.shape)}")
        left, top, pad_right = pad_top_right(left, self.pad_multiple)
        right, _, _ = pad_top_right(right, self.pad_multiple)
        if (top or pad_right) and disp is not None:
            raise StereoInputError(
                f"training pairs must have sides that are multiples of {self.pad_multiple}, got "
                f"{height}x{width}; crop them (the ground truth would otherwise be padded)"
            )
        if features is None:
            features = self.compute_features(left, right)
        expected = (left.shape[-2] // self.stride, left.shape[-1] // self.stride)
        if any(tuple(f.shape[-2:]) != expected for f in features):
            raise StereoInputError(
                f"features must be (B, C, {expected[0]}, {expected[1]}) for a {height}x{width} pair padded to "
                f"{tuple(left.shape[-2:])}; got {[tuple(f.shape) for f in features]}"
            )
        tokens = self.tokenizer(torch.cat(list(features), dim=0))  # (2B, C, h, w)
        rows = tokens.permute(0, 2, 3, 1).flatten(0, 1)  # (2B·h, w, C)
        left_rows, right_rows = rows.chunk(2, dim=0)
        token_rows, token_cols = expected
        table = relative_sine_table(token_cols, float(self.stride), self.hidden_dim, device=left.device)
        left_rows, right_rows, raw = self.transformer(left_rows, right_rows, table)
        raw = raw.unflatten(0, (batch, token_rows))  # (B, h, w, w)

        regression = self.regression_head(raw, left, self.sampling, disp, occ_mask, occ_mask_right)
        tokens_out = torch.cat([left_rows, right_rows], dim=-1).unflatten(0, (batch, token_rows)).permute(0, 3, 1, 2)
        size = tuple(left.shape[-2:])
        gamma, alpha, beta = self.activation(
            self.uncertainty_head_1.upsampled(tokens_out, size),
            self.uncertainty_head_2.upsampled(tokens_out, size),
            self.uncertainty_head_3.upsampled(tokens_out, size),
        )
        nig = NIG(regression.pop("disp_pred"), gamma, alpha, beta, validate_values=False)
        nig = nig.map(lambda field: field[:, top : top + height, :width])
        regression["occ_pred"] = regression["occ_pred"][:, top : top + height, :width]
        positions = torch.arange(0, max(size), self.stride, device=left.device)
        regression["sampled_rows"] = positions[:token_rows][None]
        regression["sampled_cols"] = positions[:token_cols][None]
        regression["attn_raw"] = raw
        regression["tokens"] = tokens_out
        return BranchOutput(nig=nig, extras=regression, occlusion=regression["occ_pred"])

    def evidence_at(self, tokens: Tensor, rows: Tensor, cols: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(γ, α, β), each (P,), of the evidential heads at token positions ``rows``/``cols`` (P,) of the
        final tokens (1, 2·hidden_dim, h, w) (``extras["tokens"]``); the full-resolution maps are these
        values repeated over each token's ``stride``×``stride`` pixels."""
        logits = [head(tokens)[0, 0, rows, cols] for head in
                  (self.uncertainty_head_1, self.uncertainty_head_2, self.uncertainty_head_3)]
        return self.activation(*logits)
