"""Heads that turn network features or cost volumes into NIG parameters.

* :class:`NIGActivation`: logits → (γ, α, β) with softplus and a small floor added after it.
* :class:`NIGHead`: a 2-D convolutional head on a feature map (B, C, H, W) → NIG of (B, H, W).
* :class:`CostVolumeNIGHead`: the "trustworthy regression" of Lou et al. 2023 on a 4-channel cost volume
  (B, 4, D, h, w) → NIG of (B, H, W), computed in row chunks so that the full-resolution
  4×D×H×W volume never exists at once.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .nig import NIG

DEFAULT_MIN_EVIDENCE = 1e-6


def _check_count(name: str, value: int, low: int) -> None:
    """Refuse a layer size that is not a whole number >= ``low`` (torch would build an empty layer)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"NIGHead's {name} must be a whole number >= {low}, got {value!r}")


def _compute_dtype(x: Tensor) -> torch.dtype:
    """float32 for half/bfloat16 inputs (evidential maths is done in at least float32)."""
    return torch.float32 if x.dtype in (torch.float16, torch.bfloat16) else x.dtype


class NIGActivation(nn.Module):
    """Map unconstrained logits to valid NIG evidence parameters.

    γ = softplus(l_γ) + ε,  α = 1 + softplus(l_α) + ε,  β = softplus(l_β) + ε,

    with ε = ``min_evidence`` added *after* the activation, so γ, β > 0 and α > 1 even where softplus
    underflows (float32 softplus(x) is exactly 0 for x < −104). Half/bf16 logits are upcast to float32.

    Shape:
        each logit (*S) → each parameter (*S).

    Example:
        >>> gamma, alpha, beta = NIGActivation()(torch.tensor([-200.0, 0.0]), torch.zeros(2), torch.zeros(2))
        >>> bool((gamma > 0).all()), alpha
        (True, tensor([1.6931, 1.6931]))
    """

    def __init__(self, min_evidence: float = DEFAULT_MIN_EVIDENCE) -> None:
        super().__init__()
        if not min_evidence >= 0:
            raise ValueError(f"min_evidence must be >= 0, got {min_evidence}")
        self.min_evidence = float(min_evidence)

    def forward(self, gamma_logit: Tensor, alpha_logit: Tensor, beta_logit: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        eps = self.min_evidence
        dtype = _compute_dtype(gamma_logit)
        gamma = F.softplus(gamma_logit.to(dtype)) + eps
        alpha = F.softplus(alpha_logit.to(dtype)) + 1 + eps
        beta = F.softplus(beta_logit.to(dtype)) + eps
        return gamma, alpha, beta

    def extra_repr(self) -> str:
        return f"min_evidence={self.min_evidence:g}"


class NIGHead(nn.Module):
    """2-D convolutional NIG head: features (B, C, H, W) → NIG with fields (B, H, W).

    ``num_layers`` blocks of 3×3 conv + ReLU with ``hidden_channels`` (0 layers = a single
    1×1 projection), then a 1×1 conv to 4 logits (δ, γ, α, β), or to 3 logits (γ, α, β) when
    ``predict_delta=False``: then ``forward`` takes the disparity δ (B, H, W) from elsewhere (e.g. an
    optimal-transport regression), as a transformer branch's uncertainty head does.
    ``in_channels`` and (with layers) ``hidden_channels`` are at least 1, ``num_layers`` at least 0;
    anything else is a ``ValueError``.

    Shape:
        features (B, C, H, W) [, delta (B, H, W)] → NIG with fields (B, H, W).

    Example:
        >>> head = NIGHead(in_channels=16)
        >>> nig = head(torch.randn(2, 16, 8, 12))
        >>> nig.shape, bool((nig.alpha > 1).all())
        (torch.Size([2, 8, 12]), True)
        >>> given = NIGHead(in_channels=16, predict_delta=False)(torch.randn(2, 16, 8, 12), torch.zeros(2, 8, 12))
        >>> bool((given.delta == 0).all())
        True
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int = 64,
        num_layers: int = 2,
        predict_delta: bool = True,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
    ) -> None:
        super().__init__()
        _check_count("in_channels", in_channels, 1)
        _check_count("num_layers", num_layers, 0)
        if num_layers:
            _check_count("hidden_channels", hidden_channels, 1)
        layers: list[nn.Module] = []
        channels = in_channels
        for _ in range(num_layers):
            layers += [nn.Conv2d(channels, hidden_channels, 3, padding=1), nn.ReLU(inplace=True)]
            channels = hidden_channels
        self.body = nn.Sequential(*layers)
        self.predict_delta = predict_delta
        self.out = nn.Conv2d(channels, 4 if predict_delta else 3, 1)
        self.activation = NIGActivation(min_evidence)

    def forward(self, features: Tensor, delta: Tensor | None = None) -> NIG:
        """features (B, C, H, W) [, delta (B, H, W)] → NIG of (B, H, W)."""
        if features.dim() != 4:
            raise ValueError(f"NIGHead expects features of shape (B, C, H, W), got {tuple(features.shape)}")
        logits = self.out(self.body(features))
        if self.predict_delta:
            if delta is not None:
                raise ValueError("this NIGHead predicts delta itself; build it with predict_delta=False to pass one")
            delta, logits = logits[:, 0].to(_compute_dtype(logits)), logits[:, 1:]
        elif delta is None:
            raise ValueError("NIGHead(predict_delta=False) needs the disparity: call head(features, delta)")
        gamma, alpha, beta = self.activation(logits[:, 0], logits[:, 1], logits[:, 2])
        return NIG(delta, gamma, alpha, beta, validate_values=False)  # the activation keeps the domain


def linear_resize_indices(
    in_size: int, out_size: int, device: torch.device
) -> tuple[Tensor, Tensor, Tensor]:
    """Source indices (i0, i1) and the weight λ of i1 for 1-D linear resizing with align_corners=True.

    Output position j samples the input at s = j·(in−1)/(out−1); value = (1−λ)·x[i0] + λ·x[i1],
    i0 = ⌊s⌋, i1 = min(i0+1, in−1), λ = s − i0 (the convention of ``F.interpolate``).
    Returns int64 (out,), int64 (out,), float64 (out,).
    """
    if out_size == 1 or in_size == 1:
        zeros = torch.zeros(out_size, dtype=torch.int64, device=device)
        return zeros, zeros, torch.zeros(out_size, dtype=torch.float64, device=device)
    scale = (in_size - 1) / (out_size - 1)
    source = torch.arange(out_size, dtype=torch.float64, device=device) * scale
    i0 = source.floor().long().clamp_max(in_size - 1)
    i1 = (i0 + 1).clamp_max(in_size - 1)
    return i0, i1, source - i0


def _resize_axis(x: Tensor, dim: int, index: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """Linear resize of ``x`` along ``dim`` with precomputed (i0, i1, λ)."""
    i0, i1, lam = index
    shape = [1] * x.dim()
    shape[dim] = -1
    lam = lam.to(x.dtype).view(shape)
    return x.index_select(dim, i0) * (1 - lam) + x.index_select(dim, i1) * lam


class CostVolumeNIGHead(nn.Module):
    """Trustworthy regression (Lou et al. 2023) on a cost volume: (B, 4, D, h, w) → NIG of (B, H, W).

    The four channels are (V_δ, V_γ, V_α, V_β). The volume is resized (trilinear, align_corners=True)
    to (``max_disp``, H, W); then p = softmax_k(V_δ), δ = Σ_k k·p_k and logit_i = Σ_k V_i,k·p_k for
    i ∈ {γ, α, β}, and :class:`NIGActivation` gives (γ, α, β).

    Cost: only V_δ is resized along disparity. Because the disparity resize is linear,
    Σ_k V_i,k p_k = Σ_d V_i,d q_d with q = Rᵀp (R the K×D resize matrix), so V_γ, V_α, V_β stay at the
    coarse D. Work is done in chunks of output rows holding at most ``chunk_elements`` values of the
    resized V_δ, so no dense 4×max_disp×H×W buffer is ever allocated. Two equivalent evaluations
    (equal to the dense one up to float rounding):

    * with autograd recording (training): gather-lerp resizes and einsum readouts, whose rounding the
      shipped default model's logged training curve was produced with;
    * otherwise (inference): per chunk, rows by a gather-lerp, columns by the 1-D linear kernel, then
      pixel-major GEMMs (R, then [k; Rᵀ] giving δ and q at once) around a softmax along contiguous
      memory, faster at inference (benchmarks/HISTORY.md).

    Args:
        max_disp: the disparity range of the regression, K (required: it is the network's own range,
            e.g. its cost volume's at full resolution, so the core assumes none).
        min_evidence: the floor of the evidence (see :class:`NIGActivation`).
        chunk_elements: at most this many values of the resized V_δ at once.

    Shape:
        volume (B, 4, D, h, w), output_size (H, W) (default (h, w)) → NIG with fields (B, H, W);
        δ ∈ [0, max_disp − 1].

    Example:
        >>> head = CostVolumeNIGHead(max_disp=40)
        >>> nig = head(torch.randn(1, 4, 10, 8, 10), output_size=(32, 40))
        >>> nig.shape, bool(((nig.delta >= 0) & (nig.delta <= 39)).all())
        (torch.Size([1, 32, 40]), True)
        >>> volume = torch.randn(1, 4, 10, 8, 10)
        >>> dense = dense_cost_volume_regression(volume, 40, (32, 40))  # the paper's memory-hungry form
        >>> torch.allclose(head(volume, (32, 40)).delta, dense.delta, atol=1e-4)
        True
    """

    def __init__(
        self,
        max_disp: int,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
        chunk_elements: int = 1 << 21,
    ) -> None:
        super().__init__()
        if max_disp < 1:
            raise ValueError(f"max_disp must be >= 1, got {max_disp}")
        if chunk_elements < 1:
            raise ValueError(f"chunk_elements must be >= 1, got {chunk_elements}")
        self.max_disp = int(max_disp)
        self.chunk_elements = int(chunk_elements)
        self.activation = NIGActivation(min_evidence)

    def forward(self, volume: Tensor, output_size: tuple[int, int] | None = None) -> NIG:
        """volume (B, 4, D, h, w); output_size (H, W) or None for (h, w) → NIG with fields (B, H, W)."""
        if volume.dim() != 5 or volume.shape[1] != 4:
            raise ValueError(
                "CostVolumeNIGHead expects a 4-channel cost volume (B, 4, D, h, w) holding "
                f"(cost, gamma, alpha, beta) logits; got shape {tuple(volume.shape)}"
            )
        height, width = volume.shape[-2:]
        out_size = (height, width) if output_size is None else (int(output_size[0]), int(output_size[1]))
        volume = volume.to(_compute_dtype(volume))
        if torch.is_grad_enabled() and volume.requires_grad:
            delta, logit = self._regress_differentiable(volume, out_size)
        else:
            delta, logit = self._regress_inference(volume, out_size)
        gamma, alpha, beta = self.activation(logit[:, 0], logit[:, 1], logit[:, 2])
        return NIG(delta, gamma, alpha, beta, validate_values=False)  # the activation keeps the domain

    def _row_chunks(self, volume: Tensor, out_h: int, out_w: int) -> Iterator[tuple[int, Tensor]]:
        """Consecutive groups of output rows: (r, the volume resized to those r rows (B, C, D, r, w))."""
        batch, height = volume.shape[0], volume.shape[3]
        step = max(1, self.chunk_elements // max(1, batch * self.max_disp * out_w))
        h_index = linear_resize_indices(height, out_h, volume.device) if out_h != height else None
        for start in range(0, out_h, step):
            stop = min(out_h, start + step)
            if h_index is None:
                yield stop - start, volume[:, :, :, start:stop]
            else:
                yield stop - start, _resize_axis(volume, 3, tuple(t[start:stop] for t in h_index))

    def _regress_differentiable(self, volume: Tensor, out_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """(B, 4, D, h, w) → δ (B, H, W) and logits (B, 3, H, W), gather-lerp and einsum form."""
        depth, width = volume.shape[2], volume.shape[4]
        out_h, out_w = out_size
        device = volume.device
        d_index = linear_resize_indices(depth, self.max_disp, device)
        if out_w != width:
            volume = _resize_axis(volume, 4, linear_resize_indices(width, out_w, device))  # (B, 4, D, h, W)
        disparities = torch.arange(self.max_disp, dtype=volume.dtype, device=device)
        deltas, logits = [], []
        for _, chunk in self._row_chunks(volume, out_h, out_w):  # (B, 4, D, r, W)
            cost = _resize_axis(chunk[:, 0], 1, d_index) if self.max_disp != depth else chunk[:, 0]
            prob = torch.softmax(cost, dim=1)  # (B, K, r, W)
            deltas.append(torch.einsum("bkhw,k->bhw", prob, disparities))
            coarse_prob = _project_back(prob, d_index, depth) if self.max_disp != depth else prob
            logits.append(torch.einsum("bcdhw,bdhw->bchw", chunk[:, 1:], coarse_prob))
        return torch.cat(deltas, dim=1), torch.cat(logits, dim=2)

    def _regress_inference(self, volume: Tensor, out_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """(B, 4, D, h, w) → δ (B, H, W) and logits (B, 3, H, W), GEMM form (no autograd)."""
        batch, _, depth, _, width = volume.shape
        out_h, out_w = out_size
        device = volume.device
        # Along disparity everything is a matrix product: the resize is R (K×D), and δ and the
        # projection q = Rᵀp are the rows of one (1+D)×K matrix [k; Rᵀ] applied to p.
        index = linear_resize_indices(depth, self.max_disp, device)
        resize = _resize_matrix(index, depth, self.max_disp, volume.dtype)  # (K, D)
        readout = torch.cat((torch.arange(self.max_disp, dtype=volume.dtype, device=device)[None], resize.t()))
        deltas, logits = [], []
        for rows, chunk in self._row_chunks(volume, out_h, out_w):  # (B, 4, D, r, w)
            if out_w != width:  # the fast 1-D kernel along the last axis
                flat = chunk.reshape(batch * 4 * depth, rows, width)
                chunk = F.interpolate(flat, size=out_w, mode="linear", align_corners=True)
            delta, logit = self._readout(chunk.reshape(batch, 4, depth, -1), index, resize, readout)  # r·W px
            deltas.append(delta.unflatten(-1, (rows, out_w)))
            logits.append(logit.unflatten(-1, (rows, out_w)))
        return torch.cat(deltas, dim=1), torch.cat(logits, dim=2)

    def _readout(
        self, chunk: Tensor, index: tuple[Tensor, Tensor, Tensor], resize: Tensor, readout: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Inference readout of P pixels: chunk (B, 4, D, P) → δ (B, P) and logits (B, 3, P). The
        disparity resize comes as its (i0, i1, λ) ``index``, as the matrix R (K, D) and as [k; Rᵀ]
        (1 + D, K); this form uses the matrices, a subclass may compute the same faster."""
        cost = chunk[:, 0].transpose(1, 2)  # pixel-major (B, P, D): the softmax runs along memory
        cost = torch.matmul(cost, resize.t()) if self.max_disp != chunk.shape[2] else cost
        prob = torch.softmax(cost, dim=-1)
        read = torch.matmul(readout, prob.transpose(1, 2))  # (B, 1 + D, P): δ, then q
        return read[:, 0], (chunk[:, 1:] * read[:, None, 1:]).sum(2)

    def extra_repr(self) -> str:
        return f"max_disp={self.max_disp}, chunk_elements={self.chunk_elements}"


def _project_back(prob: Tensor, index: tuple[Tensor, Tensor, Tensor], coarse: int) -> Tensor:
    """q = Rᵀp along dim 1: the transpose of :func:`_resize_axis` (B, K, r, W) → (B, D, r, W)."""
    i0, i1, lam = index
    lam = lam.to(prob.dtype).view(1, -1, 1, 1)
    shape = (prob.shape[0], coarse, *prob.shape[2:])
    out = prob.new_zeros(shape).index_add(1, i0, prob * (1 - lam))
    return out.index_add(1, i1, prob * lam)


def _resize_matrix(index: tuple[Tensor, Tensor, Tensor], in_size: int, out_size: int, dtype: torch.dtype) -> Tensor:
    """The (out, in) matrix R of 1-D linear resizing with precomputed (i0, i1, λ): (R x)[j] =
    (1−λ_j)·x[i0_j] + λ_j·x[i1_j] (equal indices add up)."""
    i0, i1, lam = index
    matrix = torch.zeros(out_size, in_size, dtype=torch.float64, device=lam.device)
    rows = torch.arange(out_size, device=lam.device)
    matrix.index_put_((rows, i0), 1 - lam, accumulate=True)
    matrix.index_put_((rows, i1), lam, accumulate=True)
    return matrix.to(dtype)


def dense_cost_volume_regression(
    volume: Tensor, max_disp: int, output_size: tuple[int, int], min_evidence: float = DEFAULT_MIN_EVIDENCE
) -> NIG:
    """Reference (dense, memory-hungry) form of :class:`CostVolumeNIGHead`, as the paper writes it:
    ``F.interpolate`` of the whole 4-channel volume, then softmax and expectations. For tests and
    for readers; (B, 4, D, h, w) → NIG of (B, H, W)."""
    full = F.interpolate(volume, size=(max_disp, *output_size), mode="trilinear", align_corners=True)
    prob = torch.softmax(full[:, 0], dim=1)
    disparities = torch.arange(max_disp, dtype=full.dtype, device=full.device).view(1, -1, 1, 1)
    delta = (prob * disparities).sum(1)
    logit = (full[:, 1:] * prob.unsqueeze(1)).sum(2)
    gamma, alpha, beta = NIGActivation(min_evidence)(logit[:, 0], logit[:, 1], logit[:, 2])
    return NIG(delta, gamma, alpha, beta, validate_values=False)
