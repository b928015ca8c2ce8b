"""The one optimiser loop: a step is exactly the hand-written zero_grad/backward/clip/step/schedule, micro-batches
accumulate, a non-finite step is skipped only when asked, and the batches are drawn no further than needed."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from evidential_fusion.engine.optim_loop import EpochMeans, OptimiserLoop, shuffled_epochs


def _model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))


def _batches(count: int, seed: int = 1) -> list[tuple[torch.Tensor, torch.Tensor]]:
    generator = torch.Generator().manual_seed(seed)
    return [(torch.randn(4, 3, generator=generator), torch.randn(4, 1, generator=generator)) for _ in range(count)]


def _loss(model: nn.Module):
    return lambda batch: {"aggregated": ((model(batch[0]) - batch[1]) ** 2).mean(), "abs": (model(batch[0]) - batch[1])
                          .abs().mean()}


def test_a_step_is_the_hand_written_one_bit_for_bit():
    """Adam, a per-step learning rate, clipping and a cosine schedule: the same weights and losses."""
    rate = lambda step: 1e-2 * (step + 1) / 3  # noqa: E731
    by_hand, looped = _model(), _model()
    optimiser = torch.optim.AdamW(by_hand.parameters(), lr=1e-2)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=6)
    losses = []
    for step, batch in enumerate(_batches(6)):
        for group in optimiser.param_groups:
            group["lr"] = rate(step)
        loss = _loss(by_hand)(batch)["aggregated"]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(list(by_hand.parameters()), 0.05)
        optimiser.step()
        schedule.step()
        losses.append(float(loss.detach()))

    optimiser = torch.optim.AdamW(looped.parameters(), lr=1e-2)
    outcomes = []
    loop = OptimiserLoop(optimiser, _loss(looped), clip_grad_norm=0.05, learning_rate_at=rate,
                         scheduler=torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=6))
    assert loop.run(_batches(6), stop=6, on_step=outcomes.append) == 6
    assert [o.loss for o in outcomes] == losses
    assert [o.step for o in outcomes] == list(range(1, 7)) and all(o.updated for o in outcomes)
    assert [o.learning_rates["group0"] for o in outcomes] == [rate(step) for step in range(6)]
    assert set(outcomes[0].values) == {"loss", "abs"} and outcomes[0].grad_norm > 0.05  # it clipped
    for a, b in zip(by_hand.state_dict().values(), looped.state_dict().values()):
        assert torch.equal(a, b)
    assert all(p.grad is None for p in looped.parameters())  # the gradients are dropped after the update


def test_micro_batches_accumulate_the_mean_gradient_inside_their_context():
    by_hand, looped = _model(), _model()
    batches = _batches(4)
    optimiser = torch.optim.SGD(by_hand.parameters(), lr=0.1)
    for first, second in (batches[:2], batches[2:]):
        optimiser.zero_grad()
        for batch in (first, second):
            (_loss(by_hand)(batch)["aggregated"] / 2).backward()
        optimiser.step()
    entered = []

    class Note:
        def __init__(self, index: int) -> None:
            self.index = index

        def __enter__(self) -> None:
            entered.append(self.index)

        def __exit__(self, *exc) -> None:
            return None

    loop = OptimiserLoop(torch.optim.SGD(looped.parameters(), lr=0.1), _loss(looped), micro_batches=2,
                         micro_context=Note)
    outcomes = []
    loop.run(batches, on_step=outcomes.append)
    assert loop.steps_done == 2 and entered == [0, 1, 0, 1]
    for a, b in zip(by_hand.state_dict().values(), looped.state_dict().values()):
        assert torch.equal(a, b)
    losses = [float(_loss(_model())(batch)["aggregated"].detach()) for batch in batches[:2]]
    assert outcomes[0].loss == pytest.approx(sum(losses) / 2)
    with pytest.raises(ValueError, match="inside step 2"):
        OptimiserLoop(torch.optim.SGD(looped.parameters(), lr=0.1), _loss(looped), micro_batches=2).run(batches[:3])


def test_a_non_finite_step_is_skipped_only_when_asked():
    def loss_of(batch):
        return batch * weight.sum()

    for skip in (True, False):
        weight = nn.Parameter(torch.ones(2))
        loop = OptimiserLoop(torch.optim.SGD([weight], lr=0.1), loss_of, skip_non_finite=skip)
        outcomes = []
        loop.run([torch.tensor(float("nan")), torch.tensor(1.0)], on_step=outcomes.append)
        assert [o.updated for o in outcomes] == ([False, True] if skip else [True, True])
        assert not math.isfinite(float(outcomes[0].grad_norm))
        assert torch.isfinite(weight).all() == skip


def test_the_loop_draws_no_batch_past_its_stop_and_refuses_too_few():
    drawn = []

    def batches():
        for index in range(10):
            drawn.append(index)
            yield torch.tensor(float(index))

    weight = nn.Parameter(torch.zeros(()))
    loop = OptimiserLoop(torch.optim.SGD([weight], lr=0.1), lambda x: (weight - x) ** 2, step=2)
    assert loop.run(batches(), stop=5) == 5 and drawn == [0, 1, 2]
    with pytest.raises(ValueError, match="ended after step 6, before step 9"):
        OptimiserLoop(torch.optim.SGD([weight], lr=0.1), lambda x: (weight - x) ** 2, step=5).run([1.0], stop=9)


def test_an_epoch_scheduler_steps_only_where_the_caller_ends_an_epoch():
    weight = nn.Parameter(torch.zeros(()))
    optimiser = torch.optim.SGD([weight], lr=1.0)
    scheduler = torch.optim.lr_scheduler.StepLR(optimiser, step_size=1, gamma=0.5)
    loop = OptimiserLoop(optimiser, lambda x: (weight - x) ** 2, scheduler=scheduler, scheduler_interval="epoch")
    loop.run([torch.tensor(1.0)] * 3)
    assert optimiser.param_groups[0]["lr"] == 1.0
    loop.end_epoch()
    assert optimiser.param_groups[0]["lr"] == 0.5
    with pytest.raises(ValueError, match="scheduler_interval"):
        OptimiserLoop(optimiser, lambda x: x, scheduler_interval="batch")


def test_epoch_means_and_shuffled_epochs_give_each_epoch_its_own_record_and_order():
    said = []
    means = EpochMeans(3, 2, "epoch {epoch}/{epochs} {loss:.2f}", said.append)
    weight = nn.Parameter(torch.zeros(()))
    items = [torch.tensor(float(v)) for v in range(3)]
    seen = []
    loop = OptimiserLoop(torch.optim.SGD([weight], lr=0.0), lambda x: (seen.append(int(x)), (weight + x) ** 2)[1])
    loop.run(shuffled_epochs(items, 2, seed=0), on_step=means)
    assert sorted(seen[:3]) == sorted(seen[3:]) == [0, 1, 2] and seen[:3] != seen[3:]
    assert [r["epoch"] for r in means.history] == [1, 2] and said == ["epoch 1/2 1.67", "epoch 2/2 1.67"]
    assert means.history[0]["loss"] == pytest.approx(5 / 3)
