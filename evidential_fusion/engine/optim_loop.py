"""The one optimiser loop: every training step of the project is taken here, the :class:`~.trainer.Trainer`'s
and each recipe's that trains on cached tensors alike.

    loop = OptimiserLoop(torch.optim.Adam(head.parameters(), lr=1e-3), clip_grad_norm=1.0)
    loop.run(batches, loss_of, stop=100, on_step=log_it)

One step (:meth:`OptimiserLoop.step`):

1. every parameter group's learning rate is set to ``learning_rate_at(step)`` (0-based step index) when
   the loop has that function;
2. the gradients are dropped (``zero_grad(set_to_none=True)``), then for each of ``micro_batches``
   batches ``loss_of(batch)`` gives the loss — a 0-dim tensor, or a mapping with it under
   ``"aggregated"`` (or ``"loss"``) and other 0-dim values, which are kept as metrics
   (:func:`split_objective_output`) — and its gradient is added: of ``loss`` itself with one
   micro-batch, of ``loss / micro_batches`` with more (both inside ``micro_context(index)`` when the loop
   has one, e.g. DDP's ``no_sync`` on all micro-batches but the last);
3. the gradients' total 2-norm is measured and, with ``clip_grad_norm``, clipped to it;
4. the optimiser steps — unless ``skip_non_finite`` and that norm is not finite (the step is then
   skipped: no update, ``updated`` false); the gradients are dropped again;
5. a scheduler steps after every step (``scheduler_interval="step"``) or where the caller ends an epoch
   (:meth:`OptimiserLoop.end_epoch`, ``"epoch"``).

The loop draws nothing from any random generator, so a recipe's random draws (its data order, its
initialisation) happen where and in the order the recipe makes them. :meth:`OptimiserLoop.run` repeats
steps over an iterable of batches and hands each step's :class:`StepOutcome` to ``on_step``, where a
recipe logs it, checkpoints or stops.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from .optim import clip_gradients, group_learning_rates

#: The keys a mapping returned by a loss function may hold its loss under, in the order they are looked for.
LOSS_KEYS = ("aggregated", "loss")

LossFunction = Callable[[Any], "Tensor | Mapping[str, Any]"]
Item = TypeVar("Item")


def split_objective_output(value: Any) -> tuple[Tensor, dict[str, Tensor]]:
    """``(loss, metrics)`` from a loss function's return value: a one-element tensor (no metrics), or a
    mapping with the loss under one of :data:`LOSS_KEYS` and other one-element tensors or numbers
    (the metrics, detached, 0-dim; anything else is left out).

    Example:
        >>> loss, metrics = split_objective_output({"aggregated": torch.tensor(2.0), "epe": 1.5, "note": "x"})
        >>> float(loss), {k: float(v) for k, v in metrics.items()}
        (2.0, {'epe': 1.5})
    """
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"the objective returned a tensor of shape {tuple(value.shape)}; it must be a scalar")
        return value.reshape(()), {}
    if isinstance(value, Mapping):
        key = next((k for k in LOSS_KEYS if k in value), None)
        if key is None:
            raise KeyError(
                f"the objective's result needs the loss under one of {list(LOSS_KEYS)}; it has {list(value)}"
            )
        metrics = {}
        for name, item in value.items():
            if name == key:
                continue
            if isinstance(item, Tensor) and item.numel() == 1:
                metrics[str(name)] = item.detach().reshape(())
            elif isinstance(item, int | float) and not isinstance(item, bool):
                metrics[str(name)] = torch.tensor(float(item))
        return value[key].reshape(()), metrics
    raise TypeError(f"the objective must return a scalar tensor or a mapping, got {type(value).__name__}")


@dataclass
class StepOutcome:
    """What one optimiser step did.

    Attributes:
        step: the steps done after it (1 for the first step).
        values: ``"loss"`` and the loss function's metrics, each a 0-dim float64 tensor, the mean over
            the step's micro-batches (on the device the loss was computed on).
        grad_norm: the gradients' total 2-norm before clipping, 0-dim.
        learning_rates: ``{group name: lr}`` the update used (groups without a name are ``group<i>``).
        updated: whether the optimiser stepped (false only for a step skipped under ``skip_non_finite``).
        started: ``time.perf_counter()`` when the step began (before its first batch was drawn).
    """

    step: int
    values: dict[str, Tensor]
    grad_norm: Tensor
    learning_rates: dict[str, float]
    updated: bool
    started: float

    @property
    def loss(self) -> float:
        """The step's loss as a Python float."""
        return float(self.values["loss"])


class OptimiserLoop:
    """Optimiser steps on losses that a caller computes (see the module docstring for one step).

    Args:
        optimizer: any ``torch.optim.Optimizer``.
        loss_of: ``batch -> loss tensor | mapping`` (see :func:`split_objective_output`).
        parameters: the parameters whose gradients are measured and clipped, in the order their norm is
            summed (default: the optimiser's, group by group).
        clip_grad_norm: the total-norm bound (``None``: measure only).
        learning_rate_at: ``step -> lr`` set on every group before step ``step`` (0-based); the schedule
            of a recipe that computes its rate directly.
        scheduler: an ``LRScheduler`` on ``optimizer``, stepped as ``scheduler_interval`` says.
        scheduler_interval: ``"step"`` (after every step) or ``"epoch"`` (at :meth:`end_epoch`).
        micro_batches: batches whose gradients make one step (gradient accumulation).
        micro_context: ``index -> context manager`` around micro-batch ``index``'s loss and backward.
        skip_non_finite: skip the update of a step whose gradient norm is not finite.
        step: the steps already done (a resumed run's).

    Example:
        >>> weight = nn.Parameter(torch.tensor([4.0]))
        >>> loop = OptimiserLoop(torch.optim.SGD([weight], lr=0.25), lambda target: ((weight - target) ** 2).sum())
        >>> loop.run([torch.tensor([0.0])] * 3)
        3
        >>> weight.detach().tolist(), loop.steps_done
        ([0.5], 3)
    """

    def __init__(
        self,
        optimizer: Optimizer,
        loss_of: LossFunction,
        *,
        parameters: Iterable[nn.Parameter] | None = None,
        clip_grad_norm: float | None = None,
        learning_rate_at: Callable[[int], float] | None = None,
        scheduler: LRScheduler | None = None,
        scheduler_interval: Literal["step", "epoch"] = "step",
        micro_batches: int = 1,
        micro_context: Callable[[int], contextlib.AbstractContextManager] | None = None,
        skip_non_finite: bool = False,
        step: int = 0,
    ) -> None:
        if scheduler_interval not in ("step", "epoch"):
            raise ValueError(f"scheduler_interval must be 'step' or 'epoch', not {scheduler_interval!r}")
        if micro_batches < 1:
            raise ValueError(f"micro_batches must be at least 1, not {micro_batches}")
        self.optimizer = optimizer
        self.loss_of = loss_of
        self.parameters = (list(parameters) if parameters is not None
                           else [p for group in optimizer.param_groups for p in group["params"]])
        self.clip_grad_norm = clip_grad_norm
        self.learning_rate_at = learning_rate_at
        self.scheduler = scheduler
        self.scheduler_interval = scheduler_interval
        self.micro_batches = micro_batches
        self.micro_context = micro_context
        self.skip_non_finite = skip_non_finite
        self.steps_done = step

    def step(self, batches: Iterator[Any]) -> StepOutcome | None:
        """One optimiser step on the next ``micro_batches`` batches of ``batches``; ``None`` (and nothing
        done) when ``batches`` has ended before it. A ``ValueError`` when it ends inside the step."""
        started = time.perf_counter()
        try:
            first = next(batches)
        except StopIteration:
            return None
        if self.learning_rate_at is not None:
            rate = self.learning_rate_at(self.steps_done)
            for group in self.optimizer.param_groups:
                group["lr"] = rate
        self.optimizer.zero_grad(set_to_none=True)
        totals: dict[str, Tensor] = {}
        for micro in range(self.micro_batches):
            batch = first if micro == 0 else self._next_micro_batch(batches, micro)
            context = contextlib.nullcontext() if self.micro_context is None else self.micro_context(micro)
            with context:
                loss, metrics = split_objective_output(self.loss_of(batch))
                scaled = loss.float() if self.micro_batches == 1 else loss.float() / self.micro_batches
                scaled.backward()
            for name, value in {"loss": loss.detach(), **metrics}.items():
                value = value.detach().to(loss.device, torch.float64)
                totals[name] = totals[name] + value if name in totals else value
        grad_norm = clip_gradients(self.parameters, self.clip_grad_norm)
        learning_rates = group_learning_rates(self.optimizer)
        updated = not self.skip_non_finite or bool(torch.isfinite(grad_norm))
        if updated:
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.steps_done += 1
        if self.scheduler is not None and self.scheduler_interval == "step":
            self.scheduler.step()
        values = {name: total / self.micro_batches for name, total in totals.items()}
        return StepOutcome(self.steps_done, values, grad_norm.detach(), learning_rates, updated, started)

    def _next_micro_batch(self, batches: Iterator[Any], micro: int) -> Any:
        try:
            return next(batches)
        except StopIteration:
            self.optimizer.zero_grad(set_to_none=True)
            raise ValueError(f"the batches ended inside step {self.steps_done + 1}, after micro-batch {micro} of "
                             f"{self.micro_batches}") from None

    def end_epoch(self) -> None:
        """The caller's epoch ended: step a scheduler of ``scheduler_interval="epoch"``."""
        if self.scheduler is not None and self.scheduler_interval == "epoch":
            self.scheduler.step()

    def run(self, batches: Iterable[Any], stop: int | None = None,
            on_step: Callable[[StepOutcome], None] | None = None) -> int:
        """Steps on ``batches`` until ``steps_done`` reaches ``stop`` (``None``: until the batches end),
        ``on_step(outcome)`` after each; returns ``steps_done``. Batches that end before ``stop`` are a
        ``ValueError``; the batches after ``stop`` are never drawn."""
        iterator = iter(batches)
        while stop is None or self.steps_done < stop:
            outcome = self.step(iterator)
            if outcome is None:
                if stop is None:
                    break
                raise ValueError(f"the batches ended after step {self.steps_done}, before step {stop}")
            if on_step is not None:
                on_step(outcome)
        return self.steps_done


def shuffled_epochs(items: Sequence[Item], epochs: int, seed: int) -> Iterator[Item]:
    """``items`` ``epochs`` times over, each epoch in its own order: the permutations of
    ``numpy.random.default_rng(seed)``, one drawn as each epoch begins (the batches of a recipe that
    trains on a list of cached examples, one per step).

    Example:
        >>> list(shuffled_epochs("abc", 2, seed=0))
        ['c', 'a', 'b', 'c', 'b', 'a']
    """
    order = np.random.default_rng(seed)
    for _ in range(epochs):
        for index in order.permutation(len(items)):
            yield items[index]


class EpochMeans:
    """An ``on_step`` for :meth:`OptimiserLoop.run` that, every ``steps_per_epoch`` steps, keeps the epoch's
    record ``{"epoch", "loss" (the mean of its steps' losses), "time_s"}`` in :attr:`history` and says
    ``message.format(epoch=..., epochs=epochs, loss=...)`` to ``log``.

    Example:
        >>> means = EpochMeans(2, 1, "epoch {epoch}/{epochs}: loss {loss:.1f}")
        >>> for step, loss in enumerate((3.0, 1.0), 1):
        ...     means(StepOutcome(step, {"loss": torch.tensor(loss)}, torch.tensor(0.0), {}, True, 0.0))
        epoch 1/1: loss 2.0
        >>> means.history[0]["loss"]
        2.0
    """

    def __init__(self, steps_per_epoch: int, epochs: int, message: str, log: Callable[[str], None] = print) -> None:
        self.steps_per_epoch, self.epochs, self.message, self.log = steps_per_epoch, epochs, message, log
        self.history: list[dict[str, float]] = []
        self._losses: list[float] = []
        self._started = time.time()

    def __call__(self, outcome: StepOutcome) -> None:
        self._losses.append(outcome.loss)
        if outcome.step % self.steps_per_epoch:
            return
        epoch = outcome.step // self.steps_per_epoch
        mean = float(np.mean(self._losses))
        self.history.append({"epoch": epoch, "loss": mean, "time_s": round(time.time() - self._started, 1)})
        self.log(self.message.format(epoch=epoch, epochs=self.epochs, loss=mean))
        self._losses, self._started = [], time.time()
