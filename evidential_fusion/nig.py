"""The Normal-Inverse-Gamma (NIG) distribution over a disparity, its Student-t predictive, and the
decomposition of its uncertainty.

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

As a :class:`torch.distributions.Distribution`, :class:`NIG` is the distribution of the *observation*
y with (μ, σ²) integrated out: ``log_prob(y)`` is the Student-t log-density above (so the evidential
NLL of the losses is ``-nig.log_prob(y)``), ``mean`` is δ, ``variance`` is Var[y] = β(1+γ)/(γ(α−1)),
and ``sample``/``rsample`` draw y by ancestral sampling (σ², then μ, then y). The NIG in the strict
sense, the prior over the pair (μ, σ²), is reached through :meth:`NIG.prior_log_prob` and
:meth:`NIG.sample_prior`.

The fields may have any (broadcastable) shape; in this project a disparity map's NIG has fields of shape
``(B, H, W)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import FrozenInstanceError, dataclass, field
from typing import Any, ClassVar, NamedTuple

import torch
from torch import Tensor, nn
from torch.distributions import Chi2, Distribution, Gamma, constraints
from torch.distributions import StudentT as _TorchStudentT
from torch.distributions.utils import broadcast_all

from .pytree_nodes import register_node
from .shapes import broadcast_shape
from .special import log_gamma_ratio, standard_t_cdf, standard_t_icdf

FIELDS = ("delta", "gamma", "alpha", "beta")
_NO_SHAPE = torch.Size()


class NIGValidationError(ValueError):
    """NIG parameters outside their domain (γ>0, α>1, β>0, finite) or of incompatible shapes."""


_validate_values_by_default = True


def set_nig_validation(enabled: bool) -> None:
    """Switch the checks that :class:`NIG` and :class:`StudentTPredictive` run by default on or off for
    the whole process: parameter values at construction, and samples given to ``log_prob``/``cdf``
    (the shape check always runs). It is the default of their ``validate_args``; torch's own
    ``Distribution.set_default_validate_args`` does not affect them."""
    global _validate_values_by_default
    _validate_values_by_default = bool(enabled)


@contextmanager
def nig_validation(enabled: bool) -> Iterator[None]:
    """Run a block with the default checks of :class:`NIG` (see :func:`set_nig_validation`) on or off,
    then restore."""
    previous = _validate_values_by_default
    set_nig_validation(enabled)
    try:
        yield
    finally:
        set_nig_validation(previous)


def _resolve_validation(validate_values: bool | None, validate_args: bool | None) -> bool | None:
    """One switch under two names (ours and torch's); the one given, None when neither is."""
    if validate_values is not None and validate_args is not None and bool(validate_values) != bool(validate_args):
        raise ValueError(
            f"validate_values={validate_values} and validate_args={validate_args} disagree; they name one "
            "switch (validate_args is torch's name for it): pass one of them"
        )
    return validate_values if validate_values is not None else validate_args


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for half/bfloat16 (evidential maths runs in at least float32), else ``dtype``."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _marginal_log_density(delta: Tensor, gamma: Tensor, alpha: Tensor, beta: Tensor, value: Tensor) -> Tensor:
    """log St(y; δ, β(1+γ)/(γα), 2α) in the cancellation-free form (computed in the fields' dtype):

    −[½log(π/γ) + ½log(Ω + γe²) + α·log1p(γe²/Ω) + log Γ(α) − log Γ(α+½)],  Ω = 2β(1+γ), e = y − δ,

    algebraically equal to minus the evidential NLL of Amini et al. (Lou et al. 2023, eq. 3),
    ½log(π/γ) − α log Ω + (α+½) log((y−δ)²γ + Ω) + log Γ(α) − log Γ(α+½).
    """
    omega = 2 * beta * (1 + gamma)
    weighted_sq_error = gamma * (value - delta) ** 2
    nll = (
        0.5 * (math.log(math.pi) - torch.log(gamma))
        + 0.5 * torch.log(omega + weighted_sq_error)
        + alpha * torch.log1p(weighted_sq_error / omega)
        + log_gamma_ratio(alpha)
    )
    return -nll


@dataclass(init=False, eq=False, repr=False)
class NIG(Distribution):
    r"""NIG(δ, γ, α, β) per element, as the distribution of the observation y (module docstring).

    The four tensors broadcast to one shape, the distribution's ``batch_shape`` (``event_shape`` is
    ``()``). As a :class:`torch.distributions.Distribution`:

    * ``log_prob(y)`` = log St(y; δ, β(1+γ)/(γα), 2α), the marginal likelihood (model evidence) of y;
      ``-log_prob`` is the evidential NLL (:func:`~evidential_fusion.losses.nig_nll`). It is computed
      in float32 for half/bfloat16 fields (float64 stays float64).
    * ``mean`` = ``mode`` = δ; ``variance`` = Var[y] = E[σ²] + Var[μ] = β(1+γ)/(γ(α−1)), the total
      uncertainty; ``stddev`` its square root; ``entropy()``, ``cdf``, ``icdf`` those of the predictive.
    * ``sample``/``rsample`` draw y ancestrally: σ² ~ Γ⁻¹(α, β), μ ~ N(δ, σ²/γ), y ~ N(μ, σ²), which is
      a draw from the Student-t predictive; ``rsample`` is reparameterised (implicit gamma gradients).
      :meth:`sample_prior` returns the pair (μ, σ²) instead and :meth:`prior_log_prob` its density.

    Validation: construction always checks that the fields are floating tensors that broadcast to one
    shape (no device work). ``validate_args`` (torch's name) and ``validate_values`` (this package's)
    are one switch: when on, construction also checks the values (finite, γ>0, α>1, β>0: one pass and
    one host sync per field, raising :class:`NIGValidationError`) and ``log_prob``/``cdf`` check their
    argument as torch distributions do (``ValueError``). Left at None, the switch follows the package
    default (:func:`set_nig_validation`, :func:`nig_validation`; on unless switched off). The heads
    and ⊕ of this package pass ``validate_values=False`` on their hot paths.

    A NIG is immutable (assigning an attribute raises ``dataclasses.FrozenInstanceError``) and compares
    by identity; it is a dataclass over (delta, gamma, alpha, beta), so ``dataclasses.replace`` and
    tools that look for tensors in dataclasses (DDP's ``find_unused_parameters``) see its fields.

    Shape:
        delta, gamma, alpha, beta: broadcastable to one shape S (e.g. (B, H, W)); ``mean``,
        ``variance``, ``log_prob(y)``: S (or the broadcast of S with y's shape).

    Example:
        >>> nig = NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([5.0]), torch.tensor([8.0]))
        >>> nig.aleatoric, nig.epistemic, nig.variance
        (tensor([2.]), tensor([1.]), tensor([3.]))
        >>> isinstance(nig, torch.distributions.Distribution), nig.batch_shape
        (True, torch.Size([1]))
        >>> nig.log_prob(torch.tensor([3.0]))
        tensor([-1.3816])
        >>> NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([0.5]), torch.tensor([8.0]))
        Traceback (most recent call last):
        ...
        evidential_fusion.nig.NIGValidationError: NIG field alpha must be > 1 everywhere; min is 0.5. ...
    """

    delta: Tensor
    gamma: Tensor
    alpha: Tensor
    beta: Tensor
    validate_values: bool | None = field(default=None, kw_only=True)

    arg_constraints: ClassVar[dict[str, constraints.Constraint]] = {
        "delta": constraints.real,
        "gamma": constraints.positive,
        "alpha": constraints.greater_than(1.0),
        "beta": constraints.positive,
    }
    support: ClassVar[constraints.Constraint] = constraints.real
    has_rsample: ClassVar[bool] = True

    def __init__(
        self,
        delta: Tensor,
        gamma: Tensor,
        alpha: Tensor,
        beta: Tensor,
        *,
        validate_values: bool | None = None,
        validate_args: bool | None = None,
    ) -> None:
        requested = _resolve_validation(validate_values, validate_args)
        state = self.__dict__
        state.update(delta=delta, gamma=gamma, alpha=alpha, beta=beta, validate_values=requested)
        check = _validate_values_by_default if requested is None else bool(requested)
        super().__init__(self._check_shapes(), validate_args=False)  # our own checks below, with our messages
        state["_validate_args"] = check
        if check:
            self._check_values()
        state["_sealed"] = True

    def __setattr__(self, name: str, value: Any) -> None:
        if self.__dict__.get("_sealed", False):
            raise FrozenInstanceError(f"cannot assign to field {name!r}: a NIG is immutable (use map or replace)")
        super().__setattr__(name, value)

    def __delattr__(self, name: str) -> None:
        raise FrozenInstanceError(f"cannot delete field {name!r}: a NIG is immutable")

    @classmethod
    def _trusted(cls, fields: Sequence[Tensor], validate_args: bool) -> NIG:
        """A NIG of fields known to be valid (no value check) that keeps ``validate_args`` for samples."""
        nig = cls(*fields, validate_values=False)
        nig.__dict__.update(_validate_args=validate_args, validate_values=validate_args)
        return nig

    # ------------------------------------------------------------------ checks
    def validate(self) -> NIG:
        """Raise :class:`NIGValidationError` naming the first problem; return ``self`` when valid."""
        self._check_shapes()
        self._check_values()
        return self

    def _check_shapes(self) -> torch.Size:
        """The broadcast shape of the fields, after checking that they are floating tensors."""
        for name, value in zip(FIELDS, self.as_tuple()):
            if not isinstance(value, Tensor):
                raise NIGValidationError(f"NIG field {name} must be a torch.Tensor, got {type(value).__name__}")
            if not torch.is_floating_point(value):
                raise NIGValidationError(f"NIG field {name} must be a floating tensor, got {value.dtype}")
        try:
            return broadcast_shape(*(f.shape for f in self.as_tuple()))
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
        """The broadcast shape of the fields (= ``batch_shape``)."""
        return self._batch_shape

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
        """Total predictive variance Var[y] = aleatoric + epistemic = β(1+γ)/(γ(α−1)), shape S."""
        return (self.aleatoric + self.epistemic).expand(self._batch_shape)

    @property
    def evidence(self) -> Tensor:
        """Total evidence Φ = 2γ+α (Amini et al.)."""
        return 2 * self.gamma + self.alpha

    @property
    def mean(self) -> Tensor:
        """E[y] = E[μ] = δ, shape S."""
        return self.delta.expand(self._batch_shape)

    @property
    def mode(self) -> Tensor:
        """The mode of y's (symmetric, unimodal) Student-t: δ, shape S."""
        return self.mean

    def predictive(self) -> StudentTPredictive:
        """The marginal distribution of y: St(δ, β(1+γ)/(γα), 2α), validating samples as this NIG does."""
        scale_sq = self.beta * (1 + self.gamma) / (self.gamma * self.alpha)
        return StudentTPredictive._trusted(self.delta, torch.sqrt(scale_sq), 2 * self.alpha, self._validate_args)

    # ------------------------------------------------------------ distribution
    def log_prob(self, value: Tensor) -> Tensor:
        """log p(y) = log St(y; δ, β(1+γ)/(γα), 2α) (float32 at least); shapes broadcast."""
        value = torch.as_tensor(value, device=self.device)
        if self._validate_args:
            self._validate_sample(value)
        dtype = _compute_dtype(self.delta.dtype)
        delta, gamma, alpha, beta = (f.to(dtype) for f in self.as_tuple())
        return _marginal_log_density(delta, gamma, alpha, beta, value.to(dtype))

    def cdf(self, value: Tensor) -> Tensor:
        """P(Y ≤ value) under the predictive (see :meth:`StudentTPredictive.cdf`)."""
        return self.predictive().cdf(value)

    def icdf(self, value: Tensor | float) -> Tensor:
        """The predictive's quantile function (see :meth:`StudentTPredictive.icdf`)."""
        return self.predictive().icdf(value)

    def entropy(self) -> Tensor:
        """Differential entropy of y (that of the Student-t predictive), in nats."""
        return self.predictive().entropy()

    def expand(self, batch_shape: torch.Size | Sequence[int], _instance: NIG | None = None) -> NIG:
        """The same NIG broadcast to ``batch_shape`` (views, no copy, no value check)."""
        batch_shape = torch.Size(batch_shape)
        return NIG._trusted([f.expand(batch_shape) for f in self.as_tuple()], self._validate_args)

    def rsample(self, sample_shape: torch.Size | Sequence[int] = _NO_SHAPE) -> Tensor:
        """Reparameterised draws of y, shape ``sample_shape + S``, in the fields' dtype."""
        mu, variance = self._rsample_prior(sample_shape)
        return (mu + torch.sqrt(variance) * torch.randn_like(mu)).to(self.dtype)

    def sample_prior(self, sample_shape: torch.Size | Sequence[int] = _NO_SHAPE) -> tuple[Tensor, Tensor]:
        """Draws of the pair (μ, σ²) from the NIG prior (no gradient), each ``sample_shape + S``:
        σ² ~ Γ⁻¹(α, β) (i.e. 1/σ² ~ Gamma(α, rate β)), then μ ~ N(δ, σ²/γ)."""
        with torch.no_grad():
            mu, variance = self._rsample_prior(sample_shape)
        return mu.to(self.dtype), variance.to(self.dtype)

    def _rsample_prior(self, sample_shape: torch.Size | Sequence[int]) -> tuple[Tensor, Tensor]:
        shape = self._extended_shape(torch.Size(sample_shape))
        dtype = _compute_dtype(self.dtype)
        delta, gamma, alpha, beta = (f.to(dtype).expand(shape) for f in self.as_tuple())
        variance = Gamma(alpha, beta, validate_args=False).rsample().reciprocal()
        mu = delta + torch.sqrt(variance / gamma) * torch.randn_like(delta)
        return mu, variance

    def prior_log_prob(self, mu: Tensor, variance: Tensor) -> Tensor:
        """log NIG(μ, σ²; δ, γ, α, β) = log N(μ; δ, σ²/γ) + log Γ⁻¹(σ²; α, β), the joint density of the
        pair (at least float32); shapes broadcast. σ² must be > 0."""
        dtype = _compute_dtype(self.dtype)
        delta, gamma, alpha, beta = (f.to(dtype) for f in self.as_tuple())
        mu, variance = mu.to(dtype), variance.to(dtype)
        log_variance = torch.log(variance)
        normal = -0.5 * (math.log(2 * math.pi) + log_variance - torch.log(gamma)) - gamma * (mu - delta) ** 2 / (
            2 * variance
        )
        inverse_gamma = alpha * torch.log(beta) - torch.lgamma(alpha) - (alpha + 1) * log_variance - beta / variance
        return normal + inverse_gamma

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

    def replace(self, **changes: Tensor) -> NIG:
        """A copy with some fields replaced (``dataclasses.replace``), e.g. ``nig.replace(delta=refined)``;
        the new values are checked as the switch of this NIG says."""
        unknown = set(changes) - set(FIELDS)
        if unknown:
            raise TypeError(f"NIG.replace takes only the fields {FIELDS}, got {sorted(unknown)}")
        fields = [changes.get(name, value) for name, value in zip(FIELDS, self.as_tuple())]
        return NIG(*fields, validate_values=self._validate_args)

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


# δ, γ, α, β are its pytree children (torch.export, tree_map); rebuilt without a value check, keeping the
# switch for samples (a NIG of fields derived from valid ones is valid).
register_node(NIG, FIELDS, lambda fields, validate_args: NIG._trusted(fields, validate_args),
              context=lambda nig: nig._validate_args)


class StudentTPredictive(_TorchStudentT):
    """Location-scale Student-t St(loc, scale², dof), element-wise: the predictive of a :class:`NIG`.

    A :class:`torch.distributions.StudentT` (``df`` is ``dof``) that adds the ``cdf`` and ``icdf``
    torch lacks, computed by scipy (``scipy.special.stdtr``/``stdtrit``, float64 on the CPU, no
    gradient; see :func:`standard_t_cdf`, :func:`standard_t_icdf`); and :meth:`interval`. Note
    the argument order (loc, scale, dof), not torch's (df, loc, scale). ``validate_args=None``
    follows the package switch (:func:`set_nig_validation`), as for :class:`NIG`. ``log_prob`` is
    torch's, in the input dtype; ``mean`` and ``variance`` are computed without host syncs
    (``variance`` is +inf for 1 < dof ≤ 2, NaN for dof ≤ 1).

    Shape:
        loc, scale, dof: broadcastable to S; ``cdf(y)``, ``log_prob(y)``: broadcast of S and y;
        ``icdf(p)``: S (p a float or broadcastable to S).

    Example:
        >>> t = StudentTPredictive(torch.tensor([0.0]), torch.tensor([1.0]), torch.tensor([4.0]))
        >>> t.cdf(torch.tensor([1.0]))
        tensor([0.8130])
        >>> t.icdf(0.975)
        tensor([2.7764])
        >>> t.variance
        tensor([2.])
    """

    def __init__(self, loc: Tensor | float, scale: Tensor | float, dof: Tensor | float,
                 validate_args: bool | None = None) -> None:
        self.loc, self.scale, self.df = broadcast_all(loc, scale, dof)
        check = _validate_values_by_default if validate_args is None else bool(validate_args)
        Distribution.__init__(self, self.df.shape, validate_args=check)

    @classmethod
    def _trusted(cls, loc: Tensor, scale: Tensor, dof: Tensor, validate_args: bool) -> StudentTPredictive:
        """Parameters known to be valid (no check) from a NIG, keeping its switch for samples."""
        new = cls.__new__(cls)
        new.loc, new.scale, new.df = torch.broadcast_tensors(loc, scale, dof)
        Distribution.__init__(new, new.df.shape, validate_args=False)
        new._validate_args = validate_args
        return new

    @property
    def dof(self) -> Tensor:
        """Degrees of freedom ν (torch's ``df``)."""
        return self.df

    @property
    def _chi2(self) -> Chi2:  # what torch's rsample draws from; built only when sampling
        return Chi2(self.df, validate_args=False)

    def expand(self, batch_shape: torch.Size | Sequence[int], _instance: Any = None) -> StudentTPredictive:
        new = self._get_checked_instance(StudentTPredictive, _instance)
        batch_shape = torch.Size(batch_shape)
        new.loc, new.scale, new.df = (t.expand(batch_shape) for t in (self.loc, self.scale, self.df))
        Distribution.__init__(new, batch_shape, validate_args=False)
        new._validate_args = self._validate_args
        return new

    @property
    def mean(self) -> Tensor:
        """loc where dof > 1, NaN otherwise."""
        return torch.where(self.df > 1, self.loc, torch.full_like(self.loc, math.nan))

    @property
    def variance(self) -> Tensor:
        """scale²·dof/(dof−2) where dof > 2; +inf for 1 < dof ≤ 2; NaN for dof ≤ 1."""
        var = self.scale**2 * self.df / (self.df - 2)
        undefined = torch.where(self.df > 1, torch.full_like(var, math.inf), torch.full_like(var, math.nan))
        return torch.where(self.df > 2, var, undefined)

    def cdf(self, value: Tensor) -> Tensor:
        """P(Y ≤ value) = stdtr(ν, (value − loc)/scale) (scipy, float64, no gradient), in the promoted
        dtype of loc and value, on loc's device."""
        value = torch.as_tensor(value, device=self.loc.device)
        if self._validate_args:
            self._validate_sample(value)
        z = (value.double() - self.loc.double()) / self.scale.double()
        return standard_t_cdf(z, self.df).to(torch.promote_types(self.loc.dtype, value.dtype))

    def icdf(self, value: Tensor | float) -> Tensor:
        """Quantile function: the y with P(Y ≤ y) = value (scipy's stdtrit, float64, no gradient); shape
        S, loc's dtype. ``value`` must lie in [0, 1] (ValueError otherwise); 0 and 1 give −inf and +inf."""
        shape = broadcast_shape(self.loc.shape, torch.as_tensor(value).shape)
        p = torch.as_tensor(value, dtype=torch.float64, device=self.loc.device).expand(shape)
        z = standard_t_icdf(p, self.df.expand(shape))
        return (self.loc + self.scale * z.to(self.loc.dtype)).to(self.loc.dtype)

    def interval(self, level: float) -> tuple[Tensor, Tensor]:
        """Central interval holding probability ``level`` (e.g. 0.9): (lower, upper)."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"interval level must be in (0, 1), got {level}")
        return self.icdf((1 - level) / 2), self.icdf((1 + level) / 2)


# --------------------------------------------------------------------------- uncertainty decomposition
class Uncertainty(NamedTuple):
    """The uncertainty of a NIG, each of shape S (the NIG's shape), float32 at least.

    * ``aleatoric``: E[σ²] = β/(α−1), the noise in the data (px²);
    * ``epistemic``: Var[μ] = β/(γ(α−1)), the model's doubt about the mean (px²);
    * ``total``: Var[y] = aleatoric + epistemic = β(1+γ)/(γ(α−1)) (px²);
    * ``std``: √total, the predictive standard deviation (px);
    * ``evidence``: Φ = 2γ+α, the total evidence (dimensionless).
    """

    aleatoric: Tensor
    epistemic: Tensor
    total: Tensor
    std: Tensor
    evidence: Tensor


def uncertainty_decomposition(nig: NIG) -> Uncertainty:
    r"""Split a NIG's predictive variance into its aleatoric and epistemic parts (Amini et al. 2020):

    .. math::
        \underbrace{\mathrm{Var}[y]}_{\text{total}} = \underbrace{E[\sigma^2]}_{\beta/(\alpha-1)}
        + \underbrace{\mathrm{Var}[\mu]}_{\beta/(\gamma(\alpha-1))},\qquad \Phi = 2\gamma + \alpha.

    Half/bfloat16 fields are computed in float32 (float64 stays float64).

    Shape:
        nig: fields broadcastable to S; every output: S.

    Example:
        >>> nig = NIG(torch.tensor([3.0]), torch.tensor([2.0]), torch.tensor([5.0]), torch.tensor([8.0]))
        >>> u = uncertainty_decomposition(nig)
        >>> u.aleatoric, u.epistemic, u.total, u.std, u.evidence
        (tensor([2.]), tensor([1.]), tensor([3.]), tensor([1.7321]), tensor([9.]))
    """
    if not isinstance(nig, NIG):
        raise TypeError(f"uncertainty_decomposition takes a NIG, got {type(nig).__name__}")
    dtype = _compute_dtype(nig.dtype)
    source = nig if all(f.dtype == dtype for f in nig.as_tuple()) else nig.to(dtype)
    shape = source.shape
    aleatoric = source.aleatoric
    epistemic = source.epistemic
    total = aleatoric + epistemic
    return Uncertainty(
        aleatoric=aleatoric.expand(shape),
        epistemic=epistemic.expand(shape),
        total=total.expand(shape),
        std=torch.sqrt(total).expand(shape),
        evidence=source.evidence.expand(shape),
    )


class UncertaintyDecomposition(nn.Module):
    """``nn.Module`` form of :func:`uncertainty_decomposition`: NIG → :class:`Uncertainty`
    (aleatoric, epistemic, total variance, predictive std, evidence), e.g. after a head in
    ``nn.Sequential``. It has no parameters.

    Shape:
        input: a NIG with fields broadcastable to S; output: an :class:`Uncertainty` of S-shaped tensors.

    Example:
        >>> from evidential_fusion.heads import NIGHead
        >>> model = nn.Sequential(NIGHead(in_channels=8), UncertaintyDecomposition())
        >>> out = model(torch.randn(2, 8, 5, 6))
        >>> out.total.shape, bool((out.total > out.aleatoric).all())
        (torch.Size([2, 5, 6]), True)
    """

    def forward(self, nig: NIG) -> Uncertainty:
        return uncertainty_decomposition(nig)
