"""The objective a composition trains with when it declares none of its own: the evidential loss on
every branch and on the fused NIG, against the batch's ``disparity``.

A composition (any model) may instead declare ``training_objective(preset=None)`` returning a callable
``objective(output, batch)`` in the trainer's protocol (a scalar loss, or a mapping with ``"loss"`` and
scalar metrics), and name its presets in ``objective_presets``; :func:`objective_for` picks that first.

Example:
    >>> import torch
    >>> from evidential_fusion import NIG, BranchOutput, FusionOutput
    >>> nig = NIG(torch.zeros(1, 2, 2), torch.ones(1, 2, 2), torch.full((1, 2, 2), 2.0), torch.ones(1, 2, 2))
    >>> output = FusionOutput(fused=nig, branches={"a": BranchOutput(nig)})
    >>> batch = {"disparity": torch.ones(1, 2, 2), "valid": torch.ones(1, 2, 2, dtype=torch.bool)}
    >>> result = GenericEvidentialObjective(tau=0.5)(output, batch)
    >>> sorted(result), float(result["epe"])
    (['epe', 'loss', 'loss/a', 'loss/fused'], 1.0)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from ..contract import objective_presets, training_objective
from ..losses import EvidentialLoss


class GenericEvidentialObjective:
    """Σ over branches of ``EvidentialLoss(τ)`` + ``fused_weight`` × the fused one.

    The target is ``batch["disparity"]`` (B, H, W); the scored pixels are ``batch["valid"]`` where present,
    finite, and (with ``max_disparity``) below it. Returns ``{"loss": ..., metrics}``: each term
    (``loss/<branch>``, ``loss/fused``) and the fused end-point error ``epe``.
    """

    def __init__(self, tau: float = 0.5, fused_weight: float = 1.0, max_disparity: float | None = None) -> None:
        self.loss = EvidentialLoss(tau=tau)
        self.fused_weight, self.max_disparity = fused_weight, max_disparity

    def __call__(self, output: Any, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        target = batch["disparity"].float()
        valid = torch.isfinite(target)
        if batch.get("valid") is not None:
            valid = valid & batch["valid"].bool()
        if self.max_disparity is not None:
            valid = valid & (target < self.max_disparity)
        metrics: dict[str, Tensor] = {}
        total = torch.zeros((), device=target.device)
        for name, branch in output.branches.items():
            metrics[f"loss/{name}"] = term = self.loss(branch.nig, target, valid)
            total = total + term
        metrics["loss/fused"] = fused = self.loss(output.fused, target, valid)
        error = (output.fused.delta.float() - target).abs()
        metrics["epe"] = torch.where(valid, error, torch.zeros_like(error)).sum() / valid.sum().clamp_min(1)
        return {"loss": total + self.fused_weight * fused, **{k: v.detach() for k, v in metrics.items()}}

    def __repr__(self) -> str:
        return f"GenericEvidentialObjective(tau={self.loss.tau}, fused_weight={self.fused_weight})"


def objective_for(model: nn.Module, preset: str | None = None,
                  **generic: Any) -> Callable[[Any, Mapping[str, Any]], Any]:
    """The model's declared ``training_objective(preset)``, else :class:`GenericEvidentialObjective(**generic)`.

    Raises:
        ValueError: ``preset`` is not one of the model's ``objective_presets`` (or it declares none).
    """
    declared = training_objective(model)
    presets = objective_presets(model)
    if preset is not None and preset not in presets:
        offered = f"its presets are {', '.join(presets)}" if presets else "it declares no loss presets"
        raise ValueError(f"unknown loss preset {preset!r} for this model; {offered}")
    if declared is None:
        return GenericEvidentialObjective(**generic)
    return declared(preset) if preset is not None else declared()
