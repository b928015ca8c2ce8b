"""TrainConfig round trips and checks; parameter groups from prefix rules; clipping; the LR schedule steps."""

from __future__ import annotations

import json
import math

import pytest
import torch
from engine_toys import ToyObjective, build_model, train_dataset
from torch import nn

from evidential_fusion.engine import (
    ParamGroupRule,
    TrainConfig,
    build_optimizer,
    build_param_groups,
    clip_gradients,
    list_recipes,
    load_recipe,
    train,
)
from evidential_fusion.engine.optim import describe_param_groups


class FakeELFNet(nn.Module):
    """Module names of the ELFNet composition (EvidentialFusion with 'pcwnet' and 'sttr' branches)."""

    def __init__(self) -> None:
        super().__init__()
        self.pcwnet = nn.ModuleDict({"feature_extraction": nn.Linear(2, 3), "refinenet3": nn.Linear(3, 1)})
        self.sttr = nn.ModuleDict({
            "backbone": nn.Linear(2, 2),
            "tokenizer": nn.Linear(2, 2),
            "transformer": nn.Linear(2, 2),
            "regression_head": nn.Linear(2, 1),
            "uncertainty_head_1": nn.Linear(2, 1),
        })
        self.frozen = nn.Linear(1, 1)
        self.frozen.requires_grad_(False)


def _names(model, group):
    ids = {id(p) for p in group["params"]}
    return sorted(n for n, p in model.named_parameters() if id(p) in ids)


def test_defaults_are_the_official_recipe_numbers():
    config = TrainConfig()
    assert (config.lr, config.weight_decay, config.clip_grad_norm) == (2e-4, 1e-4, 0.1)
    assert (config.lr_milestones, config.lr_gamma, config.scheduler_interval, config.epochs) == ((4, 8, 10, 12), 0.5,
                                                                                                 "epoch", 16)


def test_elfnet_recipe_gives_the_official_learning_rates():
    assert "elfnet" in list_recipes()
    config = load_recipe("elfnet", output_dir="runs/x")
    assert config.output_dir == "runs/x"
    model = FakeELFNet()
    optimizer = build_optimizer(model, config)
    assert isinstance(optimizer, torch.optim.AdamW)
    groups = {g["name"]: g for g in optimizer.param_groups}
    assert {name: g["lr"] for name, g in groups.items()} == {"default": 2e-4, "pcwnet": 2e-3, "sttr_regression": 4e-4}
    assert all(g["weight_decay"] == 1e-4 for g in groups.values())
    assert _names(model, groups["pcwnet"]) == [f"pcwnet.{m}.{p}" for m in ("feature_extraction", "refinenet3")
                                               for p in ("bias", "weight")]
    assert _names(model, groups["sttr_regression"]) == ["sttr.regression_head.bias", "sttr.regression_head.weight"]
    default = _names(model, groups["default"])
    shared_rate = ("sttr.backbone", "sttr.tokenizer", "sttr.transformer", "sttr.uncertainty")
    assert all(n.startswith(shared_rate) for n in default)
    assert len(default) == 8  # frozen parameters are left out
    assert sum(row["parameters"] for row in describe_param_groups(optimizer)) == sum(
        p.numel() for p in model.parameters() if p.requires_grad)


def test_first_matching_rule_wins_and_unmatched_rules_warn():
    model = FakeELFNet()
    rules = (ParamGroupRule("head", ("sttr.regression_head.",), lr=1.0, weight_decay=0.0),
             ParamGroupRule("sttr", "sttr.", lr=0.5),
             ParamGroupRule("nothing", ("no_such_module.",), lr=3.0))
    with pytest.warns(UserWarning, match="'nothing'"):
        groups = build_param_groups(model, rules, lr=0.1, weight_decay=0.01)
    by_name = {g["name"]: g for g in groups}
    assert list(by_name) == ["default", "head", "sttr"]
    assert (by_name["head"]["lr"], by_name["head"]["weight_decay"]) == (1.0, 0.0)
    assert (by_name["sttr"]["lr"], by_name["sttr"]["weight_decay"]) == (0.5, 0.01)
    assert "sttr.regression_head.weight" not in _names(model, by_name["sttr"])


def test_config_round_trips_through_json(tmp_path):
    config = TrainConfig(batch_size=3, param_groups=({"name": "a", "prefixes": ["x."], "lr": 1e-3},), bf16=True)
    path = config.to_json(tmp_path / "c.json")
    assert TrainConfig.from_json(path) == config
    assert json.loads(path.read_text())["param_groups"] == [{"name": "a", "prefixes": ["x."], "lr": 1e-3,
                                                              "weight_decay": None}]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"batch_size": 0}, "batch_size"),
        ({"grad_accum_steps": 1.5}, "grad_accum_steps"),
        ({"lr": -1.0}, "lr"),
        ({"lr": math.nan}, "lr"),
        ({"clip_grad_norm": 0.0}, "clip_grad_norm"),
        ({"lr_milestones": (8, 4)}, "lr_milestones"),
        ({"scheduler_interval": "batch"}, "scheduler_interval"),
        ({"seed": -1}, "seed"),
        ({"param_groups": ({"name": "a", "prefixes": ()},)}, "prefixes"),
        ({"param_groups": ({"name": "a", "prefixes": "x"}, {"name": "a", "prefixes": "y"})}, "repeated"),
    ],
)
def test_invalid_configs_are_refused_by_name(changes, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**changes)


def test_unknown_keys_and_recipes_are_named():
    with pytest.raises(ValueError, match="learning_rate"):
        TrainConfig.from_dict({"learning_rate": 1.0})
    with pytest.raises(ValueError, match="elfnet"):
        load_recipe("elfnett")


def test_clip_gradients_measures_and_clips_the_total_norm():
    a, b = nn.Parameter(torch.zeros(3)), nn.Parameter(torch.zeros(2))
    a.grad, b.grad = torch.tensor([3.0, 0.0, 0.0]), torch.tensor([0.0, 4.0])
    norm = clip_gradients([a, b], max_norm=0.1)
    assert norm.item() == pytest.approx(5.0)
    clipped = torch.cat([a.grad, b.grad]).norm().item()
    assert clipped == pytest.approx(0.1, rel=1e-5)
    assert clip_gradients([a, b], None).item() == pytest.approx(clipped, rel=1e-6)


def test_multistep_schedule_really_decays_at_the_epoch_milestones():
    """Official milestones (4, 8, 10, 12) with one step per epoch: lr ×0.5 after each of those epochs."""
    model = build_model(seed=0, direct=False)
    config = TrainConfig(epochs=14, batch_size=2, lr=1e-3, progress=False)  # 2 samples: 1 step per epoch
    result = train(model, ToyObjective(), train_dataset(2), config)
    lrs = [r["lr/default"] for r in result.history]
    expected = [1e-3 * 0.5 ** sum(epoch >= m for m in (4, 8, 10, 12)) for epoch in range(14)]
    assert lrs == pytest.approx(expected, rel=1e-12)
    assert [r["epoch"] for r in result.history] == list(range(14))


def test_step_interval_schedule_counts_optimizer_steps():
    model = build_model(seed=0, direct=False)
    config = TrainConfig(epochs=1, batch_size=1, lr=1.0e-3, lr_milestones=(2, 3), scheduler_interval="step",
                         progress=False)
    result = train(model, ToyObjective(), train_dataset(4), config)
    assert [r["lr/default"] for r in result.history] == pytest.approx([1e-3, 1e-3, 5e-4, 2.5e-4])
