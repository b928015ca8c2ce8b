"""The Normal-Inverse-Gamma (NIG) distribution over a disparity and its Student-t predictive.

Notation (used throughout the package, defined here once). Each pixel's disparity ``y`` is modelled as

    y ~ N(μ, σ²),   μ ~ N(δ, σ²/γ),   σ² ~ Γ⁻¹(α, β)

so that the four NIG parameters are

* ``delta`` (δ ∈ ℝ): the predicted disparity, E[μ];
* ``gamma`` (γ > 0): the "virtual observation" count of the mean (called ν or λ elsewhere);
* ``alpha`` (α > 1): the shape of the inverse-gamma prior on the noise variance;
* ``beta``  (β > 0): its scale.

From them: aleatoric uncertainty E[σ²] = β/(α−1), epistemic uncertainty Var[μ] = β/(γ(α−1)), total
evidence Φ = 2γ+α, and the marginal (predictive) distribution of y, a Student-t
St(loc=δ, scale²=β(1+γ)/(γα), dof=2α).

The fields may have any (broadcastable) shape; in this project a disparity map's NIG has fields of shape
``(B, H, W)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import Tensor

FIELDS = ("delta", "gamma", "alpha", "beta")


class NIGValidationError(ValueError):
    """NIG parameters outside their domain (γ>0, α>1, β>0, finite) or of incompatible shapes."""


_validate_values_by_default = True


def set_nig_validation(enabled: bool) -> None:
    """Switch the value checks that :class:`NIG` runs at construction on or off for the whole process
    (the shape check always runs)."""
    global _validate_values_by_default
    _validate_values_by_default = bool(enabled)


@contextmanager
def nig_validation(enabled: bool) -> Iterator[None]:
    """Run a block with the construction-time value checks of :class:`NIG` on or off, then restore."""
    previous = _validate_values_by_default
    set_nig_validation(enabled)
    try:
        yield
    finally:
        set_nig_validation(previous)


@dataclass(frozen=True)
class NIG:
    """Per-element NIG(δ, γ, α, β) parameters; all four tensors broadcast to one shape.

    Construction always checks that the fields are floating tensors that broadcast to one shape (no
    device work), and by default also their values (finite, γ>0, α>1, β>0: one pass and one host sync
    per field). ``validate_values=False`` skips the value checks for values known to be valid, as the
    heads and ⊕ of this package do on their hot paths; :func:`nig_validation` switches the default.

    Example:
        >>> nig = NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([5.0]), torch.tensor([8.0]))
        >>> nig.aleatoric, nig.epistemic
        (tensor([2.]), tensor([1.]))
        >>> NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([0.5]), torch.tensor([8.0]))
        Traceback (most recent call last):
        ...
        evidential_fusion.nig.NIGValidationError: NIG field alpha must be > 1 everywhere; min is 0.5. ...
    """

    delta: Tensor
    gamma: Tensor
    alpha: Tensor
    beta: Tensor
    validate_values: bool | None = field(default=None, repr=False, compare=False, kw_only=True)

    def __post_init__(self) -> None:
        self._check_shapes()
        check = _validate_values_by_default if self.validate_values is None else self.validate_values
        if check:
            self._check_values()

    # ------------------------------------------------------------------ checks
    def validate(self) -> NIG:
        """Raise :class:`NIGValidationError` naming the first problem; return ``self`` when valid."""
        self._check_shapes()
        self._check_values()
        return self

    def _check_shapes(self) -> None:
        for name, value in zip(FIELDS, self.as_tuple()):
            if not isinstance(value, Tensor):
                raise NIGValidationError(f"NIG field {name} must be a torch.Tensor, got {type(value).__name__}")
            if not torch.is_floating_point(value):
                raise NIGValidationError(f"NIG field {name} must be a floating tensor, got {value.dtype}")
        try:
            torch.broadcast_shapes(*(f.shape for f in self.as_tuple()))
        except RuntimeError:
            shapes = ", ".join(f"{n}={tuple(f.shape)}" for n, f in zip(FIELDS, self.as_tuple()))
            raise NIGValidationError(f"NIG fields do not broadcast to one shape ({shapes})") from None

    def _check_values(self) -> None:
        for name, value in zip(FIELDS, self.as_tuple()):
            bad = ~torch.isfinite(value)
            if bad.any():
                raise NIGValidationError(
                    f"NIG field {name} has {int(bad.sum())} non-finite value(s); check the network "
                    "inputs and the head's activation"
                )
        for name, value, low in (("gamma", self.gamma, 0.0), ("alpha", self.alpha, 1.0), ("beta", self.beta, 0.0)):
            if value.numel() and not bool((value > low).all()):
                raise NIGValidationError(
                    f"NIG field {name} must be > {low:g} everywhere; min is {float(value.detach().min()):.4g}. "
                    "Use NIGActivation (softplus + floor) to produce valid parameters"
                )

    # ----------------------------------------------------------------- moments
    @property
    def shape(self) -> torch.Size:
        return torch.broadcast_shapes(*(f.shape for f in self.as_tuple()))

    @property
    def device(self) -> torch.device:
        return self.delta.device

    @property
    def dtype(self) -> torch.dtype:
        return self.delta.dtype

    @property
    def disparity(self) -> Tensor:
        """E[μ] = δ."""
        return self.delta

    @property
    def aleatoric(self) -> Tensor:
        """Aleatoric uncertainty E[σ²] = β/(α−1) (a variance, in px²)."""
        return self.beta / (self.alpha - 1)

    @property
    def epistemic(self) -> Tensor:
        """Epistemic uncertainty Var[μ] = β/(γ(α−1)) (a variance, in px²)."""
        return self.beta / (self.alpha - 1) / self.gamma

    @property
    def variance(self) -> Tensor:
        """Total predictive variance Var[y] = aleatoric + epistemic = β(1+γ)/(γ(α−1))."""
        return self.aleatoric + self.epistemic

    @property
    def evidence(self) -> Tensor:
        """Total evidence Φ = 2γ+α (Amini et al.)."""
        return 2 * self.gamma + self.alpha

    def predictive(self) -> StudentT:
        """The marginal distribution of y: St(δ, β(1+γ)/(γα), 2α)."""
        scale_sq = self.beta * (1 + self.gamma) / (self.gamma * self.alpha)
        return StudentT(loc=self.delta, scale=torch.sqrt(scale_sq), dof=2 * self.alpha)

    # ---------------------------------------------------------------- plumbing
    def as_tuple(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(δ, γ, α, β)."""
        return (self.delta, self.gamma, self.alpha, self.beta)

    def __iter__(self) -> Iterator[Tensor]:
        return iter(self.as_tuple())

    def map(self, fn: Callable[[Tensor], Tensor], validate_values: bool | None = False) -> NIG:
        """Apply ``fn`` to each of the four fields (e.g. interpolation, cropping, casting). The result is
        shape-checked; its values only when ``validate_values`` says so (a crop or cast keeps them valid)."""
        return NIG(*(fn(f) for f in self.as_tuple()), validate_values=validate_values)

    def to(self, *args, **kwargs) -> NIG:
        """``Tensor.to`` on every field."""
        return self.map(lambda f: f.to(*args, **kwargs))

    def float(self) -> NIG:
        return self.map(lambda f: f.float())

    def detach(self) -> NIG:
        return self.map(Tensor.detach)

    def __getitem__(self, index) -> NIG:
        """Index or crop all fields alike (fields are broadcast first so that the index means the same)."""
        shape = self.shape
        return self.map(lambda f: f.expand(shape)[index])

    def to_tensor(self, dim: int = 1) -> Tensor:
        """Stack (δ, γ, α, β) into one tensor along a new dimension ``dim`` (default: channels)."""
        shape = self.shape
        return torch.stack([f.expand(shape) for f in self.as_tuple()], dim=dim)

    @classmethod
    def from_tensor(cls, tensor: Tensor, dim: int = 1, validate_values: bool | None = None) -> NIG:
        """Inverse of :meth:`to_tensor`: ``tensor`` has size 4 along ``dim`` in the order δ, γ, α, β."""
        if tensor.shape[dim] != 4:
            raise NIGValidationError(
                f"expected 4 entries (delta, gamma, alpha, beta) along dim {dim}, got shape {tuple(tensor.shape)}"
            )
        return cls(*tensor.unbind(dim), validate_values=validate_values)

    @classmethod
    def stack(cls, nigs: Sequence[NIG], dim: int = 0) -> NIG:
        """Stack several NIGs field by field along a new dimension."""
        return cls(*(torch.stack([n.as_tuple()[i].expand(n.shape) for n in nigs], dim) for i in range(4)),
                   validate_values=False)

    @classmethod
    def cat(cls, nigs: Sequence[NIG], dim: int = 0) -> NIG:
        """Concatenate several NIGs field by field along an existing dimension."""
        return cls(*(torch.cat([n.as_tuple()[i].expand(n.shape) for n in nigs], dim) for i in range(4)),
                   validate_values=False)


@dataclass(frozen=True)
class StudentT:
    """Location-scale Student-t distribution St(loc, scale², dof), element-wise.

    ``log_prob`` and ``cdf`` are computed in the input dtype (use float32 or float64); ``cdf`` and
    ``icdf`` use the regularised incomplete beta function of torch's special functions where it exists,
    and otherwise an accurate series/bisection evaluated in float64.
    """

    loc: Tensor
    scale: Tensor
    dof: Tensor

    def log_prob(self, value: Tensor) -> Tensor:
        """log p(value); shapes broadcast."""
        nu = self.dof
        z = (value - self.loc) / self.scale
        return (
            torch.lgamma((nu + 1) / 2)
            - torch.lgamma(nu / 2)
            - 0.5 * torch.log(nu * math.pi)
            - torch.log(self.scale)
            - (nu + 1) / 2 * torch.log1p(z * z / nu)
        )

    @property
    def variance(self) -> Tensor:
        """scale²·dof/(dof−2) where dof > 2, +inf otherwise."""
        var = self.scale**2 * self.dof / (self.dof - 2)
        return torch.where(self.dof > 2, var, torch.full_like(var, math.inf))

    def cdf(self, value: Tensor) -> Tensor:
        """P(Y ≤ value), via the regularised incomplete beta function I_x(ν/2, ½), x = ν/(ν+z²)."""
        z = ((value - self.loc) / self.scale).double()
        nu = self.dof.double().expand_as(z) if self.dof.dim() else self.dof.double().expand(z.shape)
        x = nu / (nu + z * z)
        tail = 0.5 * _betainc(nu / 2, torch.full_like(nu, 0.5), x)
        out = torch.where(z > 0, 1 - tail, tail)
        return out.to(torch.promote_types(self.loc.dtype, value.dtype))

    def icdf(self, probability: Tensor | float) -> Tensor:
        """Quantile function: the y with P(Y ≤ y) = probability, for probability in (0, 1)."""
        shape = torch.broadcast_shapes(self.loc.shape, self.scale.shape, self.dof.shape)
        p = torch.as_tensor(probability, dtype=torch.float64, device=self.loc.device).expand(shape)
        nu = self.dof.double().expand(shape)
        z = _student_t_standard_quantile(p, nu)
        return (self.loc + self.scale * z.to(self.loc.dtype)).to(self.loc.dtype)

    def interval(self, level: float) -> tuple[Tensor, Tensor]:
        """Central interval holding probability ``level`` (e.g. 0.9): (lower, upper)."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"interval level must be in (0, 1), got {level}")
        return self.icdf((1 - level) / 2), self.icdf((1 + level) / 2)


# --------------------------------------------------------------------------- special functions
def _betainc(a: Tensor, b: Tensor, x: Tensor) -> Tensor:
    """Regularised incomplete beta I_x(a, b) in float64, element-wise (broadcasting).

    Lentz's modified continued fraction, using the symmetry I_x(a,b) = 1 − I_{1−x}(b,a) so that the
    fraction converges fast; only the elements that have not converged yet are iterated further.
    """
    a, b, x = torch.broadcast_tensors(a.double(), b.double(), x.double().clamp(0.0, 1.0))
    shape = x.shape
    a, b, x = a.reshape(-1), b.reshape(-1), x.reshape(-1)
    swap = x > (a + 1) / (a + b + 2)
    aa = torch.where(swap, b, a)
    bb = torch.where(swap, a, b)
    xx = torch.where(swap, 1 - x, x)
    log_front = (
        torch.lgamma(aa + bb) - torch.lgamma(aa) - torch.lgamma(bb)
        + aa * torch.log(xx.clamp_min(1e-300)) + bb * torch.log1p(-xx)
    )
    fraction = _lentz_fraction(aa, bb, xx)
    result = torch.where(xx <= 0, torch.zeros_like(xx), torch.exp(log_front) * fraction / aa)
    return torch.where(swap, 1 - result, result).reshape(shape)


def _lentz_fraction(a: Tensor, b: Tensor, x: Tensor, max_terms: int = 400, tol: float = 1e-15) -> Tensor:
    """The continued fraction of I_x(a, b) (flat float64 tensors), iterating only unconverged elements."""
    tiny = 1e-300

    def guard(t: Tensor) -> Tensor:
        return torch.where(t.abs() < tiny, torch.full_like(t, tiny), t)

    out = torch.empty_like(x)
    active = torch.arange(x.numel(), device=x.device)
    c = torch.ones_like(x)
    d = 1 / guard(1 - (a + b) * x / (a + 1))
    h = d.clone()
    for m in range(1, max_terms + 1):
        m2 = 2 * m
        num = m * (b - m) * x / ((a + m2 - 1) * (a + m2))
        d = 1 / guard(1 + num * d)
        c = guard(1 + num / c)
        h = h * d * c
        num = -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1))
        d = 1 / guard(1 + num * d)
        c = guard(1 + num / c)
        step = d * c
        h = h * step
        done = (step - 1).abs() < tol
        if bool(done.any()):
            out[active[done]] = h[done]
            keep = ~done
            if not bool(keep.any()):
                return out
            active, a, b, x, c, d, h = (t[keep] for t in (active, a, b, x, c, d, h))
    out[active] = h
    return out


def _student_t_standard_quantile(p: Tensor, nu: Tensor) -> Tensor:
    """Standard Student-t quantile (float64) by bisection on the CDF followed by Newton polishing."""
    upper_half = p >= 0.5
    q = torch.where(upper_half, 1 - p, p)  # lower-tail probability in (0, 0.5]
    # Solve 0.5·I_x(ν/2, ½) = q for x in (0, 1], then z = -sqrt(ν(1−x)/x) (lower tail).
    lo = torch.zeros_like(q)
    hi = torch.ones_like(q)
    half = torch.full_like(q, 0.5)
    for _ in range(60):
        mid = (lo + hi) / 2
        val = 0.5 * _betainc(nu / 2, half, mid)
        go_up = val < q
        lo = torch.where(go_up, mid, lo)
        hi = torch.where(go_up, hi, mid)
    x = (lo + hi) / 2
    z = -torch.sqrt(nu * (1 - x) / x.clamp_min(1e-300))
    # Newton steps on F(z) - q with the exact density, for full float64 accuracy.
    for _ in range(3):
        x = nu / (nu + z * z)
        f = 0.5 * _betainc(nu / 2, half, x) - q
        logpdf = (
            torch.lgamma((nu + 1) / 2) - torch.lgamma(nu / 2) - 0.5 * torch.log(nu * math.pi)
            - (nu + 1) / 2 * torch.log1p(z * z / nu)
        )
        z = z - f / torch.exp(logpdf)
    return torch.where(upper_half, -z, z)
