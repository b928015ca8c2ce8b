"""Optimiser, learning-rate schedule and gradient clipping built from a :class:`TrainConfig`.

Parameter groups come from name-prefix rules (data, see :class:`ParamGroupRule`): each trainable
parameter joins the group of the first rule whose prefix its qualified name starts with, else the
``default`` group. Every group carries its ``name`` so logs and checkpoints can say which is which.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.optim import AdamW, Optimizer
from torch.optim.lr_scheduler import MultiStepLR

from .config import ParamGroupRule, TrainConfig

DEFAULT_GROUP = "default"


def build_param_groups(
    model: nn.Module,
    rules: Sequence[ParamGroupRule],
    lr: float,
    weight_decay: float,
) -> list[dict[str, Any]]:
    """Split ``model``'s trainable parameters into named groups by the first matching rule.

    Returns optimiser group dicts ``{"name", "params", "lr", "weight_decay"}`` in rule order with the
    ``default`` group first; empty groups are left out. A rule that matches nothing raises a warning
    (a misspelt prefix would otherwise silently train at the wrong rate).
    """
    buckets: dict[str, list[nn.Parameter]] = {DEFAULT_GROUP: [], **{rule.name: [] for rule in rules}}
    for name, parameter in model.named_parameters():
        if not parameter.requires_grad:
            continue
        rule = next((r for r in rules if r.matches(name)), None)
        buckets[DEFAULT_GROUP if rule is None else rule.name].append(parameter)
    settings = {DEFAULT_GROUP: (lr, weight_decay)}
    for rule in rules:
        settings[rule.name] = (
            lr if rule.lr is None else rule.lr,
            weight_decay if rule.weight_decay is None else rule.weight_decay,
        )
        if not buckets[rule.name]:
            warnings.warn(
                f"parameter group rule {rule.name!r} (prefixes {list(rule.prefixes)}) matches no trainable "
                f"parameter of {type(model).__name__}",
                stacklevel=2,
            )
    groups = []
    for group_name, params in buckets.items():
        if params:
            group_lr, group_wd = settings[group_name]
            groups.append({"name": group_name, "params": params, "lr": group_lr, "weight_decay": group_wd})
    if not groups:
        raise ValueError(f"{type(model).__name__} has no trainable parameters")
    return groups


def build_optimizer(model: nn.Module, config: TrainConfig) -> AdamW:
    """AdamW over :func:`build_param_groups` with the config's base lr, weight decay, betas and eps."""
    groups = build_param_groups(model, config.param_groups, config.lr, config.weight_decay)
    return AdamW(groups, lr=config.lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay)


def build_scheduler(optimizer: Optimizer, config: TrainConfig) -> MultiStepLR:
    """MultiStepLR multiplying every group's lr by ``lr_gamma`` at each of ``lr_milestones``.

    The trainer steps it once per epoch (``scheduler_interval="epoch"``) or once per optimiser step.
    """
    return MultiStepLR(optimizer, milestones=list(config.lr_milestones), gamma=config.lr_gamma)


def clip_gradients(parameters: Iterable[nn.Parameter], max_norm: float | None) -> Tensor:
    """Clip the total gradient 2-norm to ``max_norm`` (``None``: only measure); return the norm before.

    Returns a 0-dim float32 tensor on the parameters' device (0 when no parameter has a gradient).
    """
    grads = [p for p in parameters if p.grad is not None]
    if not grads:
        return torch.zeros(())
    if max_norm is None:
        return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in grads]))
    return torch.nn.utils.clip_grad_norm_(grads, max_norm)


def group_learning_rates(optimizer: Optimizer) -> dict[str, float]:
    """``{group name: current lr}`` (unnamed groups are called ``group<i>``)."""
    return {str(g.get("name", f"group{i}")): float(g["lr"]) for i, g in enumerate(optimizer.param_groups)}


def describe_param_groups(optimizer: Optimizer) -> list[dict[str, Any]]:
    """One row per group: name, lr, weight decay, number of tensors and of scalars."""
    return [
        {
            "name": str(g.get("name", f"group{i}")),
            "lr": float(g["lr"]),
            "weight_decay": float(g["weight_decay"]),
            "tensors": len(g["params"]),
            "parameters": sum(p.numel() for p in g["params"]),
        }
        for i, g in enumerate(optimizer.param_groups)
    ]
