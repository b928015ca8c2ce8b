"""The MoNIG ⊕ operator: evidence-weighted fusion of several NIG predictions.

MoNIG, the mixture of Normal-Inverse-Gamma distributions, is Ma et al., "Trustworthy Multimodal
Regression with Mixture of Normal-inverse Gamma Distributions" (NeurIPS 2021); the evidential stereo
fusion of Lou et al. (ICCV 2023, eq. 9) uses it to fuse its branches.

For two sources, NIG(δ1,γ1,α1,β1) ⊕ NIG(δ2,γ2,α2,β2) = NIG(δ,γ,α,β) with

    γ = γ1+γ2,   δ = (γ1δ1+γ2δ2)/γ,   α = α1+α2+½,   β = β1+β2+½γ1(δ1−δ)²+½γ2(δ2−δ)².

⊕ is commutative and associative, so M sources fold in closed form:

    γ = Σγi,   δ = Σγiδi/γ,   α = Σαi + (M−1)/2,   β = Σβi + ½Σγi(δi−δ)².

Extensions (both off by default, where the formula above holds exactly):

* ``masks``: a source whose mask is False at an element is left out there; M then counts the sources
  present at that element. An element where no source is present gets the documented *empty* result
  (δ = mean of the sources' δ, γ = the floor, α = 1 + floor... see :func:`moe_nig`).
* ``weights``: source i contributes its evidence scaled by wᵢ ≥ 0 (γi→wᵢγi, αi−½ … see :func:`moe_nig`).

Underflow safety: when all γ are 0 at an element (softplus underflow in the official code gave 0/0 = NaN
there), δ falls back to the unweighted mean of the present sources' δ; values and gradients stay finite.

Precision: ⊕ computes in float32 whatever the sources' precision (float16 overflows at γ·δ > 65504,
e.g. γ = 400, δ = 200), so float16/bfloat16 sources give a float32 result; float64 stays float64.
Weights must be finite and ≥ 0 and masks boolean; anything else is refused with a ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .nig import NIG
from .shapes import broadcast_shape


def _as_weight(index: int, weight: float | Tensor, like: Tensor) -> Tensor:
    """Source ``index``'s weight as a tensor like ``like``, refused unless finite and ≥ 0 everywhere."""
    value = torch.as_tensor(weight, dtype=like.dtype, device=like.device)
    if not bool((torch.isfinite(value) & (value >= 0)).all()):
        low = float(value.min()) if value.numel() else math.nan
        raise ValueError(f"MoNIG weight of source {index} must be finite and >= 0 everywhere (min {low:g}); "
                         "a weight scales that source's evidence: use 0 to remove it, 1 to keep it as it is")
    return value


def _as_mask(index: int, mask: Tensor | None) -> Tensor | None:
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        kind = mask.dtype if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"MoNIG mask of source {index} must be a boolean tensor (True = present), got {kind}; "
                         "convert it, e.g. mask > 0.5")
    return mask


def _check_shapes(nigs: Sequence[NIG], masks: Sequence[Tensor | None] | None,
                  weights: Sequence[float | Tensor] | None) -> None:
    """Refuse sources, masks and tensor weights that do not broadcast to one shape, naming each shape
    (instead of torch's error from deep inside the arithmetic)."""
    shapes = [(f"source {i}", tuple(nig.shape)) for i, nig in enumerate(nigs)]
    for kind, values in (("mask", masks), ("weight", weights)):
        shapes += [(f"{kind} of source {i}", tuple(v.shape)) for i, v in enumerate(values or ())
                   if isinstance(v, Tensor)]
    try:
        broadcast_shape(*(shape for _, shape in shapes))
    except RuntimeError:
        listed = ", ".join(f"{name} {shape}" for name, shape in shapes)
        raise ValueError(f"MoNIG's inputs do not broadcast to one shape: {listed}; give sources (and masks, "
                         "weights) of one shape, or shapes that broadcast (e.g. (B, H, W) and (1, H, W))") from None


def _compute_precision(nig: NIG) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The fields in float32 (float64 kept), so that γ·δ and γ(δi−δ)² cannot overflow half precision."""
    return tuple(f.float() if f.dtype in (torch.float16, torch.bfloat16) else f for f in nig.as_tuple())


def moe_nig(
    nigs: Sequence[NIG],
    masks: Sequence[Tensor | None] | None = None,
    weights: Sequence[float | Tensor] | None = None,
) -> NIG:
    """Fuse M ≥ 1 NIGs with ⊕ (order-independent), element-wise with broadcasting.

    Args:
        nigs: the sources; fields broadcast to one shape S.
        masks: optional per-source boolean tensors broadcastable to S (None = present everywhere).
            Where source i is masked out it contributes nothing, and the ½ term of α counts only the
            sources present there: α = Σ_present αi + (M_present − 1)/2.
        weights: optional per-source non-negative scalars or tensors broadcastable to S. A weight wᵢ
            scales the source's evidence: it enters as NIG(δi, wᵢγi, wᵢ(αi−1)+1, wᵢβi), i.e. wᵢ = 1 is
            the source itself and wᵢ → 0 removes its evidence (but not its presence in the α count).

    Raises:
        TypeError: ``nigs`` is a single NIG, not a sequence of them (``[nig]`` fuses one source).
        ValueError: no source, or sources/masks/weights whose shapes do not broadcast (each named).

    Returns:
        The fused NIG. At an element where no source is present: δ = unweighted mean of all δi,
        γ = 0, α = 1, β = 0 — an explicitly "no evidence" result (not a valid NIG; callers that mask every
        source should check ``gamma > 0``).

    Shape:
        each source's fields broadcastable to S; masks and tensor weights broadcastable to S; output: S.
        Half/bfloat16 sources give a float32 result.

    Example:
        >>> a = NIG(torch.tensor([10.0]), torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([1.0]))
        >>> b = NIG(torch.tensor([14.0]), torch.tensor([1.0]), torch.tensor([3.0]), torch.tensor([2.0]))
        >>> fused = moe_nig([a, b])  # γ = 3+1, δ = (3·10 + 1·14)/4, α = 2+3+½, β = 1+2+½(3·1² + 1·3²)
        >>> fused.delta, fused.gamma, fused.alpha, fused.beta
        (tensor([11.]), tensor([4.]), tensor([5.5000]), tensor([9.]))
        >>> moe_nig([a, b], masks=[None, torch.tensor([False])]).delta  # b left out: a alone
        tensor([10.])
    """
    if isinstance(nigs, NIG) or not isinstance(nigs, Sequence):
        raise TypeError(f"MoNIG fuses a list (or other sequence) of NIGs, got {type(nigs).__name__}; pass one, "
                        "e.g. MoNIG()([nig_a, nig_b]) (a single source is MoNIG()([nig]), which returns it)")
    if len(nigs) == 0:
        raise ValueError("moe_nig needs at least one NIG")
    if masks is not None and len(masks) != len(nigs):
        raise ValueError(f"got {len(masks)} masks for {len(nigs)} NIGs; pass one mask (or None) per source")
    if weights is not None and len(weights) != len(nigs):
        raise ValueError(f"got {len(weights)} weights for {len(nigs)} NIGs; pass one weight per source")

    sources: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]] = []
    for i, nig in enumerate(nigs):
        if not isinstance(nig, NIG):
            raise TypeError(f"MoNIG source {i} must be a NIG, got {type(nig).__name__}")
        delta, gamma, alpha, beta = _compute_precision(nig)
        if weights is not None:
            w = _as_weight(i, weights[i], gamma)
            gamma, alpha, beta = w * gamma, w * (alpha - 1) + 1, w * beta
        mask = None if masks is None else _as_mask(i, masks[i])
        sources.append((delta, gamma, alpha, beta, mask))
    _check_shapes(nigs, masks, weights)

    if masks is None and weights is None and len(nigs) == 2:
        return _fuse_pair(*sources[0][:4], *sources[1][:4])

    gamma_sum = delta_num = alpha_sum = beta_sum = count = None
    for delta, gamma, alpha, beta, mask in sources:
        present = None if mask is None else mask.to(gamma.dtype)
        g = gamma if present is None else gamma * present
        a = alpha if present is None else alpha * present
        b = beta if present is None else beta * present
        c = torch.ones((), dtype=gamma.dtype, device=gamma.device) if present is None else present
        gamma_sum = g if gamma_sum is None else gamma_sum + g
        delta_num = g * delta if delta_num is None else delta_num + g * delta
        alpha_sum = a if alpha_sum is None else alpha_sum + a
        beta_sum = b if beta_sum is None else beta_sum + b
        count = c if count is None else count + c

    fallback = _mean_delta(sources)
    delta = _safe_ratio(delta_num, gamma_sum, fallback)
    spread = None
    for d_i, gamma, _, _, mask in sources:
        term = gamma * (d_i - delta) ** 2
        if mask is not None:
            term = term * mask.to(gamma.dtype)
        spread = term if spread is None else spread + term
    alpha = alpha_sum + 0.5 * (count - 1)
    beta = beta_sum + 0.5 * spread
    if masks is not None:
        nobody = count == 0
        alpha = torch.where(nobody, torch.ones_like(alpha), alpha)
    return NIG(delta, gamma_sum, alpha, beta, validate_values=False)  # valid sources give a valid result


def _fuse_pair(d1: Tensor, g1: Tensor, a1: Tensor, b1: Tensor, d2: Tensor, g2: Tensor, a2: Tensor, b2: Tensor) -> NIG:
    """The paper's binary ⊕ in its own order of operations (the official code's arithmetic)."""
    gamma = g1 + g2
    delta = _safe_ratio(g1 * d1 + d2 * g2, gamma, 0.5 * (d1 + d2))
    alpha = a1 + a2 + 0.5
    beta = b1 + b2 + 0.5 * (g1 * (d1 - delta) ** 2 + g2 * (d2 - delta) ** 2)
    return NIG(delta, gamma, alpha, beta, validate_values=False)


def _mean_delta(sources: Sequence[tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]]) -> Tensor:
    """Unweighted mean of the present sources' δ (all sources where none is present)."""
    total = count = None
    plain = None
    for delta, _, _, _, mask in sources:
        plain = delta if plain is None else plain + delta
        m = torch.ones((), dtype=delta.dtype, device=delta.device) if mask is None else mask.to(delta.dtype)
        total = delta * m if total is None else total + delta * m
        count = m if count is None else count + m
    plain = plain / len(sources)
    return torch.where(count > 0, total / count.clamp_min(1), plain)


def _safe_ratio(numerator: Tensor, denominator: Tensor, fallback: Tensor) -> Tensor:
    """numerator/denominator where denominator > 0, else ``fallback``; finite gradients on both sides."""
    ok = denominator > 0
    safe_den = torch.where(ok, denominator, torch.ones_like(denominator))
    return torch.where(ok, numerator / safe_den, fallback)


class MoNIG(nn.Module):
    """``nn.Module`` form of :func:`moe_nig`: ``MoNIG()([nig_a, nig_b, nig_c], masks=..., weights=...)``.

    It takes a list (or other sequence) of NIGs, never a bare NIG: ``MoNIG()(nig)`` is a
    ``TypeError`` saying so, since a single source is most likely a forgotten list (``[nig]`` fuses one).

    ``weights`` given to the constructor are used when a call passes none (e.g. fixed source trust).

    Shape:
        as :func:`moe_nig`: sources broadcastable to S → NIG of S.

    Example:
        >>> sources = [NIG(torch.full((2, 3), d), torch.ones(2, 3), torch.full((2, 3), 2.0), torch.ones(2, 3))
        ...            for d in (4.0, 6.0, 8.0)]
        >>> fused = MoNIG()(sources)  # M = 3: α = Σαi + (M−1)/2
        >>> fused.shape, fused.delta[0, 0], fused.alpha[0, 0]
        (torch.Size([2, 3]), tensor(6.), tensor(7.))
        >>> MoNIG(weights=[1.0, 0.0, 0.0])(sources).delta[0, 0]  # zero weight: no evidence from 6 and 8
        tensor(4.)
    """

    def __init__(self, weights: Sequence[float] | None = None) -> None:
        super().__init__()
        self.weights = None if weights is None else [float(w) for w in weights]
        if self.weights is not None:
            for i, w in enumerate(self.weights):
                _as_weight(i, w, torch.zeros(()))

    def forward(
        self,
        nigs: Sequence[NIG],
        masks: Sequence[Tensor | None] | None = None,
        weights: Sequence[float | Tensor] | None = None,
    ) -> NIG:
        return moe_nig(nigs, masks=masks, weights=self.weights if weights is None else weights)

    def extra_repr(self) -> str:
        return "" if self.weights is None else f"weights={self.weights}"
