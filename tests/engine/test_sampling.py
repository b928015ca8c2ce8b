"""Data order, sharding and per-sample seeding: deterministic, disjoint, independent of workers and ranks."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from engine_toys import augmentation, train_dataset
from torch.utils.data import Dataset

from evidential_fusion.engine import BatchPlan, EpochDataset, epoch_permutation
from evidential_fusion.engine.sampling import epoch_loader, isolated_rngs


class GlobalRandomDataset(Dataset):
    """Items drawn from the *global* RNGs, as careless dataset code does."""

    def __len__(self) -> int:
        return 10

    def __getitem__(self, index: int) -> dict:
        return {"x": torch.rand(3), "np": torch.tensor(np.random.random_sample(2)), "py": torch.tensor(random.random())}


def test_epoch_permutation_is_a_fixed_permutation_per_seed_and_epoch():
    first = epoch_permutation(50, seed=1, epoch=0)
    assert sorted(first) == list(range(50)) and first != list(range(50))
    assert epoch_permutation(50, seed=1, epoch=0) == first
    assert epoch_permutation(50, seed=1, epoch=1) != first
    assert epoch_permutation(50, seed=2, epoch=0) != first
    assert epoch_permutation(5, seed=1, epoch=3, shuffle=False) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize(("world", "accum"), [(1, 1), (2, 1), (3, 2), (4, 1)])
def test_ranks_hold_disjoint_shards_whose_union_is_the_single_process_global_batch(world, accum):
    length, batch = 50, 2
    single = BatchPlan(length, batch * world * accum, 1, 1, 0, seed=5)
    plans = [BatchPlan(length, batch, accum, world, rank, seed=5) for rank in range(world)]
    assert all(p.steps_per_epoch == single.steps_per_epoch == length // (batch * world * accum) for p in plans)
    for epoch in (0, 1):
        reference = single.epoch_micro_batches(epoch)
        shards = [p.epoch_micro_batches(epoch) for p in plans]
        for step, global_batch in enumerate(reference):
            pieces = [idx for shard in shards for micro in shard[step * accum:(step + 1) * accum] for idx in micro]
            assert sorted(pieces) == sorted(global_batch)
            assert len(set(pieces)) == len(pieces)
    resumed = plans[-1].epoch_micro_batches(1, start_step=2)
    assert resumed == plans[-1].epoch_micro_batches(1)[2 * accum:]


def test_isolated_rngs_seed_and_then_restore_the_global_streams():
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    expected = (torch.rand(2), np.random.random_sample(), random.random())
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    with isolated_rngs(123):
        inside = (torch.rand(1), np.random.random_sample(), random.random())
    with isolated_rngs(123):
        again = (torch.rand(1), np.random.random_sample(), random.random())
    assert torch.equal(inside[0], again[0]) and inside[1:] == again[1:]
    after = (torch.rand(2), np.random.random_sample(), random.random())
    assert torch.equal(after[0], expected[0]) and after[1:] == expected[1:]


def test_items_depend_only_on_seed_epoch_and_index():
    view = EpochDataset(GlobalRandomDataset(), seed=3, epoch=0)
    torch.manual_seed(99)
    a = view[4]
    torch.rand(100)  # whatever happened before does not matter
    b = view[4]
    assert all(torch.equal(a[k], b[k]) for k in a)
    c = EpochDataset(GlobalRandomDataset(), seed=3, epoch=1)[4]
    assert not torch.equal(a["x"], c["x"])


def test_augmentation_changes_between_epochs_but_is_reproducible():
    data = train_dataset(4)
    transform = augmentation()
    epoch0 = EpochDataset(data, seed=0, epoch=0, transform=transform)
    epoch1 = EpochDataset(data, seed=0, epoch=1, transform=transform)
    assert np.array_equal(epoch0[2].left, EpochDataset(data, 0, 0, transform)[2].left)
    assert epoch0[2].left.shape == (32, 64, 3)
    assert not np.array_equal(epoch0[2].left, epoch1[2].left)


def test_loader_with_workers_yields_the_same_batches_and_leaves_global_rng_alone():
    plan = BatchPlan(10, batch_size=2, seed=4)
    torch.manual_seed(0)
    reference_draw = torch.rand(1)
    torch.manual_seed(0)
    in_process = list(epoch_loader(GlobalRandomDataset(), plan, epoch=2, start_step=1))
    assert torch.equal(torch.rand(1), reference_draw)  # building and iterating drew nothing globally
    with_workers = list(epoch_loader(GlobalRandomDataset(), plan, epoch=2, start_step=1, num_workers=2))
    assert len(in_process) == len(with_workers) == 4
    for x, y in zip(in_process, with_workers):
        assert all(torch.equal(x[k], y[k]) for k in x)


def test_too_small_dataset_is_explained():
    with pytest.raises(ValueError, match=r"fewer than one global batch of 8 \(batch_size 2 × grad_accum_steps 2 × 2"):
        BatchPlan(7, batch_size=2, grad_accum_steps=2, world_size=2)
