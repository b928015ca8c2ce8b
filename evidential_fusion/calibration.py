"""Post-hoc calibration of evidential outputs: quantile recalibration of the Student-t predictive.

Each output of a composition (every branch's NIG and the fused NIG) predicts, per pixel, the Student-t
St(δ, β(1+γ)/(γα), 2α) with CDF F. Its probability integral transform u = F(y) should be uniform on
held-out data; it is not (intervals too narrow or too wide, tails too light). Quantile recalibration
(Kuleshov, Fenner & Ermon, ICML 2018) learns one monotone map R: [0, 1] → [0, 1] per output so that
R(u) is uniform on held-out data, and reports the recalibrated predictive

    F_cal(y) = R(F(y)),   p_cal(y) = R'(F(y))·p(y),   quantile_cal(q) = F⁻¹(R⁻¹(q)).

R is piecewise linear (:class:`QuantileRecalibration`): at knots x_k — a fixed grid dense near 0 and 1
(where the tails live) together with the held-out PIT quantiles at k/K (equal-mass knots, so that an
overconfident model's pile-up of PITs near 0 or 1 is resolved) — it takes the empirical CDF of the
held-out PIT values, blended with the identity by a small ε so that it is strictly increasing
(invertible, with a positive density everywhere).

Two families of R (:data:`FAMILIES`; the map's ``family`` buffer says which one it is):

* ``"quantile"`` — R is the (blended) empirical CDF of u itself: it can widen, narrow, skew and
  *shift* the predictive, so it also learns a systematic bias of the held-out data (e.g. a network
  that overestimates the disparity on the calibration scenes);
* ``"symmetric"`` — R is fitted to the two-sided tail probability τ = 2·min(u, 1 − u): with S the
  (blended) empirical CDF of τ, R(u) = S(2u)/2 for u ≤ ½ and R(u) = 1 − S(2 − 2u)/2 above, so that
  R(1 − u) = 1 − R(u) and R(½) = ½. It rescales the width of every central interval (the coverage
  of the central interval of level p becomes 1 − S(1 − p)) but cannot learn a shift: the median stays
  at δ. Its central intervals are those the quantile family gives on the symmetrised data (u and
  1 − u pooled), which is what transfers when the bias of the held-out data is not the bias of the
  images the model will see.

What calibration changes and what it does not:

* the NIG of every output is left as it is: δ (the disparity), the aleatoric and epistemic maps and
  so every ranking of pixels by uncertainty (sparsification, AUSE, AURG, correlations) are those of
  the raw model; the fused NIG is the ⊕ of the raw branches;
* what changes are the *probabilities*: interval bounds, coverage, PIT and the predictive density
  (NLL), through :meth:`OutputCalibration.predictive`, i.e. ``FusionOutput.predictive(name)``.

:class:`OutputCalibration` holds one map per output as buffers, so it lives in the model's state dict
(``calibration.branches.<name>.knots`` …); an :class:`~evidential_fusion.compose.EvidentialFusion`
whose ``calibration`` is set (and ``enabled``) attaches it to every :class:`FusionOutput`. Fitting:
:func:`fit_quantile_recalibration` for one output, :mod:`evidential_fusion.engine.calibrate` for a
whole composition on held-out data.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from .contract import calibration_of
from .nig import NIG, StudentTPredictive

FUSED = "fused"
CALIBRATION_PREFIX = "calibration."
DEFAULT_KNOTS = 129
DEFAULT_QUANTILE_KNOTS = 128
DEFAULT_BLEND = 1e-3
FAMILIES = ("quantile", "symmetric")  # the code stored in a map's ``family`` buffer is the index
DEFAULT_FAMILY = "quantile"
_TAIL_LOGIT = 10.0  # the outermost inner knots sit at sigmoid(±10): 4.5e-5 from 0 and 1
_BUFFERS = ("knots", "values")
_FAMILY = "family"
_SYMMETRY_TOLERANCE = 1e-12


def default_knots(num_knots: int = DEFAULT_KNOTS) -> Tensor:
    """(num_knots,) float64 knots in [0, 1]: 0, sigmoid of a uniform grid on [−10, 10], 1.

    Example:
        >>> knots = default_knots(5)
        >>> knots[0].item(), knots[2].item(), knots[-1].item()
        (0.0, 0.5, 1.0)
    """
    if num_knots < 3:
        raise ValueError(f"num_knots must be >= 3, got {num_knots}")
    inner = torch.sigmoid(torch.linspace(-_TAIL_LOGIT, _TAIL_LOGIT, num_knots - 2, dtype=torch.float64))
    return torch.cat([torch.zeros(1, dtype=torch.float64), inner, torch.ones(1, dtype=torch.float64)])


class QuantileRecalibration(nn.Module):
    """A strictly increasing piecewise-linear map R of [0, 1] onto [0, 1] (of PIT values).

    Args:
        knots: (K,) increasing, from 0 to 1.
        values: (K,) R at the knots, strictly increasing, from 0 to 1.
        family: which family of :data:`FAMILIES` the map belongs to; ``"symmetric"`` requires
            R(1 − u) = 1 − R(u) at the knots (knots and values mirrored about ½, to 1e-12).
        store_family: keep ``family`` in the state dict (True). A map rebuilt from a state dict
            written before the field existed (``knots`` and ``values`` only: the quantile family) gets
            False, so that the state dict it gives back is the one it was read from.

    Buffers ``knots`` and ``values`` (float64, so that R is exact near 0 and 1 where the tails
    live) and ``family`` (a 0-d int64 tensor, the index in :data:`FAMILIES`). Inputs of any shape;
    computed and returned in float64.

    Example:
        >>> import torch
        >>> f64 = dict(dtype=torch.float64)
        >>> r = QuantileRecalibration(torch.tensor([0.0, 0.5, 1.0], **f64), torch.tensor([0.0, 0.8, 1.0], **f64))
        >>> r(torch.tensor([0.25, 0.75], **f64)).tolist(), r.inverse(torch.tensor([0.4], **f64)).tolist()
        ([0.4, 0.9], [0.25])
        >>> round(r.log_slope(torch.tensor([0.1], **f64)).exp().item(), 12)
        1.6
        >>> r.family_name, sorted(r.state_dict())
        ('quantile', ['family', 'knots', 'values'])
    """

    def __init__(self, knots: Tensor, values: Tensor, family: str = DEFAULT_FAMILY, *,
                 store_family: bool = True) -> None:
        super().__init__()
        knots, values = torch.as_tensor(knots, dtype=torch.float64), torch.as_tensor(values, dtype=torch.float64)
        if knots.dim() != 1 or knots.shape != values.shape or knots.numel() < 2:
            raise ValueError(f"knots and values must be 1-D of one length >= 2, got {tuple(knots.shape)} and "
                             f"{tuple(values.shape)}")
        for name, t in (("knots", knots), ("values", values)):
            if not bool((t[1:] > t[:-1]).all()) or float(t[0]) != 0.0 or float(t[-1]) != 1.0:
                raise ValueError(f"{name} must increase strictly from 0 to 1")
        if family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
        if family == "symmetric" and not _is_point_symmetric(knots, values):
            raise ValueError("a symmetric map needs R(1 - u) = 1 - R(u): knots and values mirrored about 1/2")
        if not store_family and family != DEFAULT_FAMILY:
            raise ValueError(f"only the {DEFAULT_FAMILY!r} family may be stored without its family field")
        self.register_buffer("knots", knots)
        self.register_buffer("values", values)
        self.register_buffer(_FAMILY, torch.tensor(FAMILIES.index(family), dtype=torch.int64),
                             persistent=store_family)

    @property
    def family_name(self) -> str:
        """``"quantile"`` or ``"symmetric"`` (see :data:`FAMILIES`)."""
        return FAMILIES[int(self.family)]

    def clone_map(self) -> QuantileRecalibration:
        """An independent copy (same knots, values, family and state-dict keys)."""
        return QuantileRecalibration(self.knots.clone(), self.values.clone(), self.family_name,
                                     store_family=_FAMILY not in self._non_persistent_buffers_set)

    @property
    def num_knots(self) -> int:
        return int(self.knots.numel())

    def _apply(self, fn: Any, recurse: bool = True) -> QuantileRecalibration:
        """Follow device moves but never a dtype cast: ``model.half()`` would merge the tail knots."""
        kept = dict(self._buffers)
        super()._apply(fn, recurse)
        for name, value in kept.items():
            if value is not None:
                self._buffers[name] = value.to(device=self._buffers[name].device, dtype=value.dtype)
        return self

    @staticmethod
    def _interpolate(x: Tensor, xs: Tensor, ys: Tensor) -> Tensor:
        x = x.to(torch.float64).clamp(0.0, 1.0)
        xs, ys = xs.to(x.device), ys.to(x.device)
        index = (torch.searchsorted(xs, x.reshape(-1), right=True) - 1).clamp(0, xs.numel() - 2).reshape(x.shape)
        x0, x1, y0, y1 = xs[index], xs[index + 1], ys[index], ys[index + 1]
        return y0 + (y1 - y0) * (x - x0) / (x1 - x0)

    def forward(self, u: Tensor) -> Tensor:
        """R(u), u ∈ [0, 1] (clamped)."""
        return self._interpolate(u, self.knots, self.values)

    def inverse(self, q: Tensor | float) -> Tensor:
        """R⁻¹(q), q ∈ [0, 1] (clamped)."""
        return self._interpolate(torch.as_tensor(q, dtype=torch.float64, device=self.knots.device), self.values,
                                 self.knots)

    def log_slope(self, u: Tensor) -> Tensor:
        """log R'(u): the log-slope of the segment holding u (the density factor of the recalibrated
        predictive)."""
        u = u.to(torch.float64).clamp(0.0, 1.0)
        knots, values = self.knots.to(u.device), self.values.to(u.device)
        index = (torch.searchsorted(knots, u.reshape(-1), right=True) - 1).clamp(0, knots.numel() - 2).reshape(u.shape)
        return torch.log((values[index + 1] - values[index]) / (knots[index + 1] - knots[index]))

    def extra_repr(self) -> str:
        return f"num_knots={self.num_knots}, family={self.family_name!r}"


def _is_point_symmetric(knots: Tensor, values: Tensor) -> bool:
    """Whether the piecewise-linear map through (knots, values) satisfies R(1 − u) = 1 − R(u)."""
    return bool(torch.allclose(knots, 1 - knots.flip(0), rtol=0, atol=_SYMMETRY_TOLERANCE)
                and torch.allclose(values, 1 - values.flip(0), rtol=0, atol=_SYMMETRY_TOLERANCE))


def fit_quantile_recalibration(pit: Tensor, num_knots: int = DEFAULT_KNOTS, blend: float = DEFAULT_BLEND,
                               quantile_knots: int = DEFAULT_QUANTILE_KNOTS,
                               family: str = DEFAULT_FAMILY) -> QuantileRecalibration:
    """The map R of held-out PIT values ``pit`` (any shape, in [0, 1]).

    ``family="quantile"``: at the knots x_k — :func:`default_knots` ``(num_knots)`` and the quantiles
    of ``pit`` at j/``quantile_knots`` — R(x_k) = (1 − blend)·ECDF(x_k) + blend·x_k, where ECDF is the
    empirical CDF of ``pit`` (knots closer than float64 can separate are merged).

    ``family="symmetric"``: the same fit S of the two-sided tail probabilities τ = 2·min(u, 1 − u),
    mirrored: R(u) = S(2u)/2 on [0, ½] and 1 − S(2 − 2u)/2 on [½, 1] (knots x_k/2 and 1 − x_k/2).

    ``blend`` > 0 keeps R strictly increasing (so R⁻¹ and log R' exist everywhere): the recalibrated
    density is never below ``blend`` times the raw one.

    Example:
        >>> import torch
        >>> pit = torch.rand(20000, generator=torch.Generator().manual_seed(0)) ** 2  # too many low PITs
        >>> r = fit_quantile_recalibration(pit)
        >>> round(float(r(torch.tensor(0.25))), 2)  # P(u <= 0.25) = P(rand <= 0.5)
        0.5
        >>> s = fit_quantile_recalibration(pit, family="symmetric")  # cannot learn the skew: R(1/2) = 1/2
        >>> s.family_name, float(s(torch.tensor(0.5)))
        ('symmetric', 0.5)
    """
    if not 0.0 < blend < 1.0:
        raise ValueError(f"blend must be in (0, 1), got {blend}")
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    pit = torch.as_tensor(pit).detach().to(torch.float64).reshape(-1).cpu()
    if pit.numel() == 0 or not bool(((pit >= 0) & (pit <= 1)).all()):
        raise ValueError("quantile recalibration needs at least one PIT value, all in [0, 1]")
    if family == "symmetric":
        knots, values = _mirrored(*_fit_ecdf_map(2 * torch.minimum(pit, 1 - pit), num_knots, blend, quantile_knots))
        return QuantileRecalibration(knots, values, family)
    return QuantileRecalibration(*_fit_ecdf_map(pit, num_knots, blend, quantile_knots), family)


def _mirrored(tail_knots: Tensor, tail_values: Tensor) -> tuple[Tensor, Tensor]:
    """(knots, values) of R(u) = S(2u)/2 on [0, ½] and 1 − R(1 − u) above, S given by (tail_knots,
    tail_values) (increasing from 0 to 1). Knots too close to 0 to stay distinct once mirrored next to 1
    in float64 are merged (the knot ½ stands once)."""
    left_k, left_v = tail_knots / 2, tail_values / 2
    right_k, right_v = 1 - left_k, 1 - left_v  # decreasing
    keep = [0]
    for i in range(1, left_k.numel()):
        if right_k[i] < right_k[keep[-1]] and right_v[i] < right_v[keep[-1]]:
            keep.append(i)
    if keep[-1] != left_k.numel() - 1:  # the middle point (1/2, 1/2) always stays
        keep[-1] = left_k.numel() - 1
    index = torch.tensor(keep)
    return (torch.cat([left_k[index], right_k[index].flip(0)[1:]]),
            torch.cat([left_v[index], right_v[index].flip(0)[1:]]))


def _fit_ecdf_map(pit: Tensor, num_knots: int, blend: float, quantile_knots: int) -> tuple[Tensor, Tensor]:
    """(knots, values) of the blended empirical CDF of ``pit`` ((N,) float64 in [0, 1])."""
    ordered = torch.sort(pit).values
    fractions = torch.arange(1, max(quantile_knots, 1), dtype=torch.float64) / max(quantile_knots, 1)
    mass_knots = ordered[(fractions * (ordered.numel() - 1)).round().long()]
    knots = torch.unique(torch.cat([default_knots(num_knots), mass_knots]))  # sorted
    ecdf = torch.searchsorted(ordered, knots, right=True).to(torch.float64) / ordered.numel()
    values = (1 - blend) * ecdf + blend * knots
    values[0], values[-1] = 0.0, 1.0
    keep = [0]
    for k in range(1, knots.numel()):
        if knots[k] > knots[keep[-1]] and values[k] > values[keep[-1]]:
            keep.append(k)
    if keep[-1] != knots.numel() - 1:  # the end point (1, 1) always stays
        keep[-1] = knots.numel() - 1
    index = torch.tensor(keep)
    return knots[index], values[index]


@dataclass(frozen=True)
class RecalibratedStudentT:
    """The Student-t predictive ``base`` after the PIT map ``recalibration`` (element-wise).

    ``cdf(y) = R(F(y))``, ``log_prob(y) = log p(y) + log R'(F(y))``, ``icdf(q) = F⁻¹(R⁻¹(q))``; CDF and
    log-density in float64.

    Example:
        >>> import torch
        >>> base = StudentTPredictive(torch.zeros(1), torch.ones(1), torch.full((1,), 4.0))
        >>> identity = QuantileRecalibration(torch.tensor([0.0, 1.0]), torch.tensor([0.0, 1.0]))
        >>> same = RecalibratedStudentT(base, identity)
        >>> torch.allclose(same.cdf(torch.tensor([0.7])), base.cdf(torch.tensor([0.7])).double())
        True
    """

    base: StudentTPredictive
    recalibration: QuantileRecalibration

    @property
    def loc(self) -> Tensor:
        return self.base.loc

    def cdf(self, value: Tensor) -> Tensor:
        return self.recalibration(self.base.cdf(value))

    def log_prob(self, value: Tensor) -> Tensor:
        value = torch.as_tensor(value)
        return self.base.log_prob(value).double() + self.recalibration.log_slope(self.base.cdf(value))

    def icdf(self, probability: Tensor | float) -> Tensor:
        return self.base.icdf(self.recalibration.inverse(probability).to(torch.float64))

    def interval(self, level: float) -> tuple[Tensor, Tensor]:
        """Central interval of probability ``level`` of the recalibrated predictive: (lower, upper)."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"interval level must be in (0, 1), got {level}")
        return self.icdf((1 - level) / 2), self.icdf((1 + level) / 2)


Predictive = StudentTPredictive | RecalibratedStudentT


class OutputCalibration(nn.Module):
    """The PIT maps of a composition's outputs: ``branches[name]`` and ``fused`` (each optional).

    Args:
        branches: branch name → :class:`QuantileRecalibration` (branches left out stay raw).
        fused: the map of the fused output (None: it stays raw).

    ``enabled`` (a plain attribute, True by default, not saved) switches it off without removing it.
    ``report`` holds a JSON-able record of the fit (not in the state dict; model files keep it in
    their metadata). :meth:`predictive` gives an output's (recalibrated) predictive.

    Example:
        >>> import torch
        >>> r = QuantileRecalibration(torch.tensor([0.0, 0.5, 1.0]), torch.tensor([0.0, 0.8, 1.0]))
        >>> calibration = OutputCalibration({"a": r}, fused=QuantileRecalibration(r.knots, r.values))
        >>> calibration.outputs, sorted(calibration.state_dict())[:3]
        (('a', 'fused'), ['branches.a.family', 'branches.a.knots', 'branches.a.values'])
    """

    def __init__(self, branches: Mapping[str, QuantileRecalibration] | None = None,
                 fused: QuantileRecalibration | None = None) -> None:
        super().__init__()
        self.branches = nn.ModuleDict(dict(branches or {}))
        self.register_module("fused", fused)
        self.enabled = True
        self.report: dict[str, Any] = {}

    @property
    def outputs(self) -> tuple[str, ...]:
        """The calibrated outputs: branch names, then ``"fused"`` when the fused output has a map."""
        return (*self.branches.keys(), *((FUSED,) if self.fused is not None else ()))

    def map_for(self, name: str) -> QuantileRecalibration | None:
        """The map of output ``name`` (a branch name or ``"fused"``), None when it has none."""
        if name == FUSED:
            return self.fused
        return self.branches[name] if name in self.branches else None  # noqa: SIM401 (ModuleDict has no get)

    def predictive(self, name: str, nig: NIG) -> Predictive:
        """The predictive of output ``name`` whose NIG is ``nig``: recalibrated when it has a map."""
        recalibration = self.map_for(name)
        base = nig.predictive()
        return base if recalibration is None else RecalibratedStudentT(base, recalibration)

    def forward(self, output: Any) -> Any:
        """Attach this calibration to a :class:`~evidential_fusion.compose.FusionOutput` (a copy with
        ``calibration`` set; the NIGs are shared, unchanged). A dataclass copy, so that this module
        needs no import of the composition's (which imports this one)."""
        return dataclasses.replace(output, calibration=self)

    def subset(self, names: Sequence[str]) -> OutputCalibration:
        """A calibration with only the maps of ``names`` (e.g. one branch's map, for a new fusion)."""
        unknown = set(names) - set(self.outputs)
        if unknown:
            raise KeyError(f"no calibration for {sorted(unknown)}; calibrated outputs are {list(self.outputs)}")
        copy = {n: m.clone_map() for n in names if (m := self.map_for(n)) is not None}
        return OutputCalibration({n: m for n, m in copy.items() if n != FUSED}, copy.get(FUSED))

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor], prefix: str = "") -> OutputCalibration:
        """Rebuild a calibration from its state-dict entries (keys ``prefix + "branches.<name>.…"`` and
        ``prefix + "fused.…"``; keys without ``prefix`` are ignored). Each map has ``knots``, ``values``
        and ``family``; a map without ``family`` (written before the field existed) is of the quantile
        family and keeps giving a state dict without it."""
        branches: dict[str, dict[str, Tensor]] = {}
        fused: dict[str, Tensor] = {}
        for key, value in state.items():
            if not key.startswith(prefix):
                continue
            parts = key[len(prefix):].split(".")
            if parts[0] == "branches" and len(parts) == 3 and parts[2] in (*_BUFFERS, _FAMILY):
                branches.setdefault(parts[1], {})[parts[2]] = value
            elif parts[0] == FUSED and len(parts) == 2 and parts[1] in (*_BUFFERS, _FAMILY):
                fused[parts[1]] = value
            else:
                raise ValueError(f"unexpected calibration entry {key!r}")
        maps = {name: _map_of(name, values) for name, values in branches.items()}
        return cls(maps, _map_of(FUSED, fused) if fused else None)


def _map_of(name: str, values: Mapping[str, Tensor]) -> QuantileRecalibration:
    missing = sorted(set(_BUFFERS) - set(values))
    if missing:
        raise ValueError(f"calibration of {name!r} lacks {missing}")
    if _FAMILY not in values:
        return QuantileRecalibration(values["knots"], values["values"], DEFAULT_FAMILY, store_family=False)
    code = int(values[_FAMILY])
    if not 0 <= code < len(FAMILIES):
        raise ValueError(f"calibration of {name!r} has an unknown family code {code}; known: {FAMILIES}")
    return QuantileRecalibration(values["knots"], values["values"], FAMILIES[code])


def calibration_from_state_dict(state: Mapping[str, Tensor],
                                prefix: str = CALIBRATION_PREFIX) -> OutputCalibration | None:
    """The :class:`OutputCalibration` stored in a composition's state dict (None when it has none).

    Attach it before loading the rest: ``model.calibration = calibration_from_state_dict(state)``.

    Example:
        >>> state = {"calibration.fused.knots": torch.tensor([0.0, 1.0]),
        ...          "calibration.fused.values": torch.tensor([0.0, 1.0]), "a.weight": torch.zeros(1)}
        >>> calibration_from_state_dict(state).outputs
        ('fused',)
    """
    if not any(key.startswith(prefix) for key in state):
        return None
    return OutputCalibration.from_state_dict(state, prefix)


def set_calibration_enabled(model: nn.Module, enabled: bool) -> bool:
    """Switch a composition's calibration on or off; returns whether ``model`` carries one.

    Example:
        >>> from torch import nn
        >>> set_calibration_enabled(nn.Identity(), False)
        False
    """
    calibration = calibration_of(model)
    if not isinstance(calibration, OutputCalibration):
        return False
    calibration.enabled = bool(enabled)
    return True


@contextmanager
def uncalibrated(model: nn.Module) -> Iterator[nn.Module]:
    """``with uncalibrated(model): ...`` runs ``model`` with its calibration (if any) switched off.

    Example:
        >>> from torch import nn
        >>> with uncalibrated(nn.Identity()) as raw:
        ...     pass
    """
    calibration = calibration_of(model)
    previous = getattr(calibration, "enabled", None)
    set_calibration_enabled(model, False)
    try:
        yield model
    finally:
        if previous is not None:
            calibration.enabled = previous


def interval_maps(output: Any, name: str = FUSED, level: float = 0.9) -> tuple[Tensor, Tensor]:
    """The central predictive interval of probability ``level`` of one output of a
    :class:`~evidential_fusion.compose.FusionOutput` (recalibrated when the output carries a
    calibration): (lower, upper), each (B, H, W) float64 in px. The per-pixel Student-t quantiles come
    from :func:`~evidential_fusion.metrics.calibration.standard_t_quantile` (scipy's ``stdtrit``).

    Example:
        >>> import torch
        >>> from evidential_fusion.compose import BranchOutput, FusionOutput
        >>> nig = NIG(torch.zeros(1, 1, 2), torch.ones(1, 1, 2), torch.full((1, 1, 2), 3.0), torch.ones(1, 1, 2))
        >>> low, high = interval_maps(FusionOutput(nig, {"a": BranchOutput(nig)}), "a", 0.5)
        >>> low.shape, bool((low < 0).all() and (high > 0).all())
        (torch.Size([1, 1, 2]), True)
    """
    from .metrics.calibration import standard_t_quantile

    if not 0.0 < level < 1.0:
        raise ValueError(f"interval level must be in (0, 1), got {level}")
    nig = output.fused if name == FUSED else output.branches[name].nig
    calibration = getattr(output, "calibration", None)
    recalibration = calibration.map_for(name) if calibration is not None else None
    base = nig.map(lambda f: f.double()).predictive()
    bounds = []
    for q in ((1 - level) / 2, (1 + level) / 2):
        q = float(recalibration.inverse(q)) if recalibration is not None else q
        bounds.append(base.loc + base.scale * standard_t_quantile(q, base.dof))
    return bounds[0], bounds[1]
