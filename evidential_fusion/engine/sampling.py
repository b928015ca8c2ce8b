"""Deterministic data order, sharding and per-sample randomness: what makes resume and torchrun exact.

* **Order.** Epoch ``e`` visits the dataset in a permutation fixed by ``(seed, e)`` (identity when not
  shuffling). Optimiser step ``s`` of the epoch takes the global batch at positions ``[s·G, (s+1)·G)``
  of it, ``G = batch_size × grad_accum_steps × world_size``; a trailing partial global batch is dropped,
  so every process runs the same number of steps.
* **Sharding.** Inside a global batch, micro-batch ``a`` of rank ``r`` is the block of ``batch_size``
  positions starting at ``(a·world_size + r)·batch_size``: ranks hold disjoint samples and the union over
  ranks and micro-batches is the global batch, the same samples a single process would see with the
  same global batch (like ``DistributedSampler``, but sharded per step rather than per epoch).
* **Randomness.** Item ``i`` of epoch ``e`` is loaded with the global Python/NumPy/PyTorch RNGs seeded
  from ``(seed, e, i)`` and restored afterwards, and a ``transform(sample, rng)`` gets its own
  ``numpy.random.Generator`` of ``(seed, e, i)``. So a sample and its augmentation depend on nothing
  but the seed, the epoch and its index — not on worker count, process count, or where a run resumed —
  and loading never disturbs the training process's RNG streams.

A data position is therefore two integers, ``(epoch, step_in_epoch)``.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, default_collate

_ORDER_STREAM, _LOAD_STREAM, _TRANSFORM_STREAM = 0, 1, 2

SampleTransform = Callable[[Any, np.random.Generator], Any]
Collate = Callable[[list[Any]], Any]


def derive_seed(*words: int) -> int:
    """A 63-bit seed mixing non-negative integers (NumPy ``SeedSequence``; same on every machine)."""
    state = np.random.SeedSequence([int(w) for w in words]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))


def epoch_permutation(length: int, seed: int, epoch: int, shuffle: bool = True) -> list[int]:
    """The order of dataset indices in ``epoch`` (a fixed function of its arguments)."""
    if not shuffle:
        return list(range(length))
    generator = torch.Generator().manual_seed(derive_seed(seed, epoch, _ORDER_STREAM))
    return torch.randperm(length, generator=generator).tolist()


@dataclass(frozen=True)
class BatchPlan:
    """Which dataset indices each process's micro-batches hold (see the module docstring)."""

    dataset_length: int
    batch_size: int
    grad_accum_steps: int = 1
    world_size: int = 1
    rank: int = 0
    seed: int = 0
    shuffle: bool = True

    def __post_init__(self) -> None:
        if self.steps_per_epoch < 1:
            raise ValueError(
                f"the dataset has {self.dataset_length} samples, fewer than one global batch of "
                f"{self.global_batch_size} (batch_size {self.batch_size} × grad_accum_steps "
                f"{self.grad_accum_steps} × {self.world_size} process(es)); use a smaller batch or more data"
            )

    @property
    def global_batch_size(self) -> int:
        return self.batch_size * self.grad_accum_steps * self.world_size

    @property
    def steps_per_epoch(self) -> int:
        return self.dataset_length // self.global_batch_size

    def micro_batch(self, order: Sequence[int], step: int, micro: int) -> list[int]:
        """Indices of this rank's micro-batch ``micro`` of step ``step`` (within the epoch's ``order``)."""
        start = step * self.global_batch_size + (micro * self.world_size + self.rank) * self.batch_size
        return [int(i) for i in order[start : start + self.batch_size]]

    def epoch_micro_batches(self, epoch: int, start_step: int = 0) -> list[list[int]]:
        """This rank's micro-batches for steps ``start_step …`` of ``epoch``, in training order."""
        order = epoch_permutation(self.dataset_length, self.seed, epoch, self.shuffle)
        return [
            self.micro_batch(order, step, micro)
            for step in range(start_step, self.steps_per_epoch)
            for micro in range(self.grad_accum_steps)
        ]


@contextmanager
def isolated_rngs(seed: int) -> Iterator[None]:
    """Seed Python's, NumPy's and PyTorch's (CPU) global RNGs from ``seed``; restore them on exit."""
    python_state = random.getstate()
    numpy_state = np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)
        try:
            yield
        finally:
            random.setstate(python_state)
            np.random.set_state(numpy_state)


class EpochDataset(Dataset):
    """``dataset`` as seen in one epoch: items loaded under per-item seeds, then ``transform`` ed.

    ``transform(sample, rng)`` (the :mod:`evidential_fusion.data` transform protocol) receives a
    ``numpy.random.Generator`` seeded from ``(seed, epoch, index)``, so augmentations change from epoch
    to epoch yet are reproducible.
    """

    def __init__(self, dataset: Dataset, seed: int, epoch: int, transform: SampleTransform | None = None) -> None:
        self.dataset = dataset
        self.seed = int(seed)
        self.epoch = int(epoch)
        self.transform = transform

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Any:
        with isolated_rngs(derive_seed(self.seed, self.epoch, index, _LOAD_STREAM)):
            item = self.dataset[index]
        if self.transform is not None:
            rng = np.random.default_rng([self.seed, self.epoch, int(index), _TRANSFORM_STREAM])
            item = self.transform(item, rng)
        return item


def collate_samples(items: list[Any], mean: Sequence[float] | None = None,
                    std: Sequence[float] | None = None) -> Any:
    """Batch a list of items: :class:`~evidential_fusion.data.sample.StereoSample` s with
    ``collate_stereo`` (images normalised with ``mean``/``std``, default the contract module's;
    ``disparity``, masks, ``meta``), anything else with ``torch.utils.data.default_collate``.

    Example:
        >>> import torch
        >>> collate_samples([{"x": torch.ones(2)}, {"x": torch.zeros(2)}])["x"].shape
        torch.Size([2, 2])
    """
    from evidential_fusion.contract import DEFAULT_MEAN, DEFAULT_STD
    from evidential_fusion.data.sample import StereoSample, collate_stereo

    if items and isinstance(items[0], StereoSample):
        return collate_stereo(items, mean=mean or DEFAULT_MEAN, std=std or DEFAULT_STD)
    return default_collate(items)


def epoch_loader(
    dataset: Dataset,
    plan: BatchPlan,
    epoch: int,
    start_step: int = 0,
    transform: SampleTransform | None = None,
    collate_fn: Collate | None = None,
    num_workers: int = 0,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader yielding this rank's micro-batches of ``epoch`` from step ``start_step`` on.

    It draws nothing from the global RNGs (its own generator seeds worker processes), so creating it
    mid-epoch on resume leaves the training RNG streams exactly where an uninterrupted run has them.
    """
    view = EpochDataset(dataset, plan.seed, epoch, transform)
    generator = torch.Generator().manual_seed(derive_seed(plan.seed, epoch, start_step, plan.rank, _LOAD_STREAM))
    return DataLoader(
        view,
        batch_sampler=plan.epoch_micro_batches(epoch, start_step),
        collate_fn=collate_fn or collate_samples,
        num_workers=num_workers,
        pin_memory=pin_memory,
        generator=generator,
    )
