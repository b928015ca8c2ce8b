"""Multi-head attention along image rows with STTR's relative positional terms.

For one row (a sequence of W feature vectors), head h, query column i and key column j the logit is

    a[i, j] = q_i·k_j + q_i·k^r[i, j] + k_j·q^r[i, j],

where q = s·(W_q x + b_q), k = W_k y + b_k, s = head_dim^-½, and the positional vectors are the same
projections of the encoding of the offset between i and j: q^r[i, j] = s·(W_q e_ij + b_q),
k^r[i, j] = W_k e_ij + b_k. They depend on i and j only through that offset, so they are projected once
per distinct offset (2W−1 of them) instead of once per pair, and the two positional terms are
read out of the products ``q @ k^r_tableᵀ`` and ``k @ q^r_tableᵀ`` by a skewed view (the "relative
shift"), never gathering a (W, W, C) encoding. Without autograd the products are taken for bands of
b query (key) positions, each against only the W+b−1 offsets those positions use, not all 2W−1.

The positional terms are an exact additive bias (not a q/k augmentation: that would need the
trigonometric expansion of the encoding, 129 extra dimensions per side and head, and would change
the float32 rounding of the official encoding). So the softmax and the value product run in
``F.scaled_dot_product_attention``; only the one call whose raw logits are wanted (the last cross
attention) forms them explicitly. Every step works on all heads at once ((heads, rows, W, ·) batches):
a few large kernels, which also keeps a busy 2-core CPU efficient.

Float32 inference on the CPU runs all of this (positional terms, softmax, value product) as one fused
kernel per (head, row) sequence (:func:`evidential_fusion_backbones.common.native.row_attention`), without forming the
bias; the code below is its reference and the path for CUDA, half precision and autograd.

Layout: sequences are batch-first, (rows, W, C); heads are split heads-first, (heads, rows, W, d).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..common import native

# Rows are processed in chunks whose (heads, rows, W, 2W−1) positional products hold at most this many
# elements (float32: 16 MiB): it bounds the memory of large images, and on CPU it measured faster than
# both smaller chunks (more small kernels) and whole-tensor products (less cache reuse).
CHUNK_ELEMENTS = 1 << 22


def skew_to_pairs(by_offset: Tensor, width: int | None = None) -> Tensor:
    """Relative shift of a band of query (or key) rows: (..., b, W+b−1) indexed [r, u] → (..., b, W)
    indexed [r, j] = by_offset[r, b−1−r+j], where ``width`` is W (default: b, i.e. the full
    (..., W, 2W−1) → (..., W, W) shift).

    Implemented with a flatten, a slice and a view (no gather): element (r, j) sits at flat position
    r·(W+b−2) + j after dropping the first b−1 elements.
    """
    rows = by_offset.shape[-2]
    width = rows if width is None else width
    span = width + rows - 2
    if span == 0:  # one query, one key: the single offset is the pair
        return by_offset
    flat = by_offset.flatten(-2)[..., rows - 1 : rows - 1 + rows * span]
    return flat.unflatten(-1, (rows, span))[..., :width]


def _band_bounds(width: int) -> list[tuple[int, int]]:
    """Blocks [start, stop) of query (key) positions: a block of b positions needs W+b−1 of the 2W−1
    offsets, so four blocks do 62 % of the full product's work (one block when W is small)."""
    blocks = 4 if width >= 32 else 1
    step = -(-width // blocks)
    return [(start, min(start + step, width)) for start in range(0, width, step)]


def relative_position_bias(q: Tensor, k: Tensor, q_table: Tensor, k_table: Tensor) -> Tensor:
    """The two positional logit terms for all pairs.

    Args:
        q, k: (heads, rows, W, d), q already scaled.
        q_table, k_table: (2W−1, heads, d) projected encodings; the pair (i, j) uses row W−1−i+j
            (q_table already scaled).
    Returns:
        (heads, rows, W, W): q_i·k_table[W−1−i+j] + k_j·q_table[W−1−i+j].
    """
    heads, rows, width, dim = q.shape

    def by_offset(x: Tensor, table: Tensor) -> Tensor:
        """(heads, rows, b, d) × (n, heads, d) → (heads, rows, b, n), one matmul per head."""
        band = x.shape[2]
        return torch.bmm(x.reshape(heads, rows * band, dim), table.permute(1, 2, 0)).view(heads, rows, band, -1)

    reversed_q_table = q_table.flip(0)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, q_table, k_table)):
        # Under autograd the whole products in one expression: the bands' slice writes and in-place
        # sums made the training step slower (measured), whatever they saved in the forward.
        key_term = skew_to_pairs(by_offset(k, reversed_q_table))
        return skew_to_pairs(by_offset(q, k_table)) + key_term.transpose(-1, -2)
    # Positions start..stop−1 (queries, or keys) use the offsets W−stop .. 2W−2−start.
    bands = [(slice(start, stop), slice(width - stop, 2 * width - 1 - start)) for start, stop in _band_bounds(width)]
    bias = q.new_empty(heads, rows, width, width)
    for positions, offsets in bands:
        bias[:, :, positions] = skew_to_pairs(by_offset(q[:, :, positions], k_table[offsets]), width)
    for positions, offsets in bands:  # after every row is written: these sums go down whole columns
        # With the table reversed, key j's products are indexed [j, W−1+i−j]: the same shift gives
        # them as [j, i], added to the columns of these keys.
        key_term = skew_to_pairs(by_offset(k[:, :, positions], reversed_q_table[offsets]), width)
        bias[:, :, :, positions] += key_term.transpose(-1, -2)
    return bias


def causal_mask(width: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """(W, W) additive mask: 0 on and below the diagonal, −inf above it (key j > query i)."""
    return torch.full((width, width), float("-inf"), device=device, dtype=dtype).triu(1)


class RelativeMultiheadAttention(nn.Module):
    """Row-wise multi-head attention with relative positions, in ``nn.MultiheadAttention``'s layout.

    Parameters: ``in_proj_weight`` (3C, C) and ``in_proj_bias`` (3C) stacking the q, k, v projections;
    ``out_proj`` (C → C).
    """

    def __init__(self, embed_dim: int, num_heads: int) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.scaling = float(self.head_dim) ** -0.5
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.MultiheadAttention``'s initialisation (Xavier in-projection, zero biases)."""
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)

    def _projection(self, part: slice) -> tuple[Tensor, Tensor]:
        """Weight and bias rows of ``part`` of the in-projection, with the q rows pre-scaled by s.

        (Scaling the q weights instead of the q output is exact when s is a power of two, as for the
        default head_dim 16, and otherwise differs only by rounding.)
        """
        scale = torch.ones(3 * self.embed_dim, 1, device=self.in_proj_weight.device, dtype=self.in_proj_weight.dtype)
        scale[: self.embed_dim] = self.scaling
        return (self.in_proj_weight * scale)[part], (self.in_proj_bias * scale[:, 0])[part]

    def _project(self, query: Tensor, key: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """(rows, W, C) inputs → q (scaled), k, v, each (heads, rows, W, d) (views)."""
        c = self.embed_dim
        if key is None:
            qkv = F.linear(query, *self._projection(slice(None)))
            q, k, v = qkv.unflatten(-1, (3, self.num_heads, self.head_dim)).unbind(-3)
        else:
            q = F.linear(query, *self._projection(slice(0, c))).unflatten(-1, (self.num_heads, self.head_dim))
            kv = F.linear(key, *self._projection(slice(c, None)))
            k, v = kv.unflatten(-1, (2, self.num_heads, self.head_dim)).unbind(-3)
        return q.permute(2, 0, 1, 3), k.permute(2, 0, 1, 3), v.permute(2, 0, 1, 3)

    def _project_table(self, table: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """(2W−1, C) encodings → q^r (scaled) and k^r tables, each (2W−1, heads, d)."""
        projected = F.linear(table.to(dtype), *self._projection(slice(0, 2 * self.embed_dim)))
        q_rel, k_rel = projected.unflatten(-1, (2, self.num_heads, self.head_dim)).unbind(-3)
        return q_rel, k_rel

    def forward(
        self,
        query: Tensor,
        key: Tensor | None = None,
        pos_table: Tensor | None = None,
        causal: bool = False,
        need_raw: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """Attend along rows.

        Args:
            query: (rows, W, C).
            key: (rows, W, C) keys and values for cross attention; ``None`` for self attention.
            pos_table: (2W−1, C) relative encoding table, row W−1−i+j for the pair (i, j), or ``None``.
            causal: mask keys j > i with −inf (added to the logits).
            need_raw: also return the raw logits summed over heads.
        Returns:
            (rows, W, C) output after ``out_proj``, and (rows, W, W) raw logits or ``None``.
        """
        q, k, v = self._project(query, key)
        tables = None if pos_table is None else self._project_table(pos_table, q.dtype)
        if not need_raw:
            fused = native.row_attention(q, k, v, tables, causal)  # float32 CPU inference: one fused pass
            if fused is not None:
                return self.out_proj(fused.flatten(-2)), None
        heads, rows, width, _ = q.shape
        mask = causal_mask(width, q.device, q.dtype) if causal else None
        rows_per_chunk = max(1, CHUNK_ELEMENTS // (heads * width * (2 * width - 1)))
        outputs, raws = [], []
        for start in range(0, rows, rows_per_chunk):
            part = slice(start, start + rows_per_chunk)
            out, raw = self._attend(q[:, part], k[:, part], v[:, part], tables, mask, need_raw)
            outputs.append(out)
            raws.append(raw)
        out = torch.cat(outputs, dim=1) if len(outputs) > 1 else outputs[0]  # (heads, rows, W, d)
        out = self.out_proj(out.permute(1, 2, 0, 3).flatten(-2))
        if not need_raw:
            return out, None
        return out, torch.cat(raws) if len(raws) > 1 else raws[0]

    @staticmethod
    def _attend(
        q: Tensor, k: Tensor, v: Tensor, tables: tuple[Tensor, Tensor] | None, mask: Tensor | None, need_raw: bool
    ) -> tuple[Tensor, Tensor | None]:
        """Attention of one chunk of rows: q, k, v (heads, r, W, d) → (heads, r, W, d) and, when
        ``need_raw``, the raw logits summed over heads (r, W, W)."""
        bias = None if tables is None else relative_position_bias(q, k, *tables)
        if mask is not None:
            bias = mask if bias is None else bias.add_(mask)
        if not need_raw:
            return F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=1.0), None
        logits = torch.matmul(q, k.transpose(-1, -2))
        if bias is not None:
            logits += bias
        return torch.matmul(torch.softmax(logits, dim=-1), v), logits.sum(dim=0)
