"""STTR's transformer: alternating self attention (within each image row) and cross attention
(between the corresponding rows of the left and right image), six of each.

Every image row of every sample is an independent sequence, so the batch never mixes. Features are
(rows, W, C) with rows = B·H' (sample-major); left and right are kept as separate tensors.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .attention import RelativeMultiheadAttention


class SelfAttentionLayer(nn.Module):
    """x + SelfAttn(LayerNorm(x)), applied to left and right rows alike; (rows, W, C) → (rows, W, C)."""

    def __init__(self, hidden_dim: int, num_heads: int) -> None:
        super().__init__()
        self.self_attn = RelativeMultiheadAttention(hidden_dim, num_heads)
        self.norm1 = nn.LayerNorm(hidden_dim)

    def forward(self, feat: Tensor, pos_table: Tensor) -> Tensor:
        normed = self.norm1(feat)
        return feat + self.self_attn(normed, pos_table=pos_table)[0]


class CrossAttentionLayer(nn.Module):
    """Update the right rows from the left ones, then the left rows from the updated right ones.

    The left-image update of the last layer masks right columns j > i (a left pixel cannot match a
    right pixel further right) and returns its raw logits summed over heads, (rows, W, W).
    """

    def __init__(self, hidden_dim: int, num_heads: int) -> None:
        super().__init__()
        self.cross_attn = RelativeMultiheadAttention(hidden_dim, num_heads)
        self.norm1 = nn.LayerNorm(hidden_dim)
        self.norm2 = nn.LayerNorm(hidden_dim)

    def forward(
        self, left: Tensor, right: Tensor, pos_table: Tensor, last: bool = False
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        left_normed = self.norm1(left)
        right_normed = self.norm1(right)
        # right queries see offsets j − i: the flipped table
        right = right + self.cross_attn(right_normed, left_normed, pos_table=pos_table.flip(0))[0]
        update, raw = self.cross_attn(left_normed, self.norm2(right), pos_table=pos_table, causal=last, need_raw=last)
        return left + update, right, raw


class Transformer(nn.Module):
    """``num_layers`` × (self attention on both images, cross attention between them).

    ``norm`` exists for checkpoint compatibility only (the official forward never applies it); its
    parameters are frozen so that optimisers and DistributedDataParallel see no parameter without a
    gradient.
    """

    def __init__(
        self, hidden_dim: int = 128, num_heads: int = 8, num_layers: int = 6, gradient_checkpointing: bool = False
    ) -> None:
        super().__init__()
        self.self_attn_layers = nn.ModuleList([SelfAttentionLayer(hidden_dim, num_heads) for _ in range(num_layers)])
        self.cross_attn_layers = nn.ModuleList([CrossAttentionLayer(hidden_dim, num_heads) for _ in range(num_layers)])
        self.norm = nn.LayerNorm(hidden_dim).requires_grad_(False)
        self.gradient_checkpointing = gradient_checkpointing

    def _run(self, layer: nn.Module, *args):
        if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(layer, *args, use_reentrant=False)
        return layer(*args)

    def forward(self, left: Tensor, right: Tensor, pos_table: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Left/right rows (rows, W, C) and the (2W−1, C) encoding table → updated left and right rows
        and the last layer's raw attention logits (rows, W, W) with −inf above the diagonal."""
        rows = left.shape[0]
        raw = None
        last = len(self.self_attn_layers) - 1
        for index, (self_layer, cross_layer) in enumerate(zip(self.self_attn_layers, self.cross_attn_layers)):
            both = self._run(self_layer, torch.cat([left, right]), pos_table)
            left, right = both[:rows], both[rows:]
            left, right, raw = self._run(cross_layer, left, right, pos_table, index == last)
        assert raw is not None
        return left, right, raw
