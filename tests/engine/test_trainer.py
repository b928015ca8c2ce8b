"""The training loop on a tiny evidential model: it learns, resumes bit-exactly, accumulates, skips bad steps."""

from __future__ import annotations

import math

import pytest
import torch
from engine_toys import (
    ToyObjective,
    augmentation,
    build_model,
    eval_batch,
    fused_epe,
    parameter_snapshot,
    train_dataset,
)

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.engine import (
    BatchObjective,
    TrainConfig,
    Trainer,
    list_checkpoints,
    load_training_state,
    read_jsonl,
    train,
)

TIMING_KEYS = ("time_s", "samples_per_s")


def _comparable(records):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


def _assert_same_tensors(a, b, what):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), what
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), what
        for key in a:
            _assert_same_tensors(a[key], b[key], f"{what}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), what
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_tensors(x, y, f"{what}[{i}]")
    else:
        assert a == b, what


# ----------------------------------------------------------------------------- 1. it learns
def test_short_run_lowers_loss_and_epe():
    model = build_model(seed=0, direct=False)
    held_out = eval_batch()
    epe_before = fused_epe(model, held_out)
    config = TrainConfig(epochs=10, max_steps=40, batch_size=2, lr=1e-2, progress=False, seed=0)
    result = train(model, ToyObjective(), train_dataset(32), config, transform=augmentation())

    losses = [r["loss"] for r in result.history]
    assert len(losses) == 40 and result.step == 40
    assert all(math.isfinite(v) for v in losses)
    first, last = sum(losses[:8]) / 8, sum(losses[-8:]) / 8
    assert last < 0.7 * first, (first, last)  # measured: 14.3 → 7.9
    epe_after = fused_epe(model, held_out)
    assert epe_after < 0.75 * epe_before, (epe_before, epe_after)  # measured: 4.26 → 2.51 px
    train_epe = [r["epe"] for r in result.history]
    assert sum(train_epe[-8:]) < sum(train_epe[:8])


# ----------------------------------------------------------------------------- 2. exact resume
class SimulatedKillError(RuntimeError):
    pass


class SimulatedKillErroringObjective(ToyObjective):
    """Raises on its ``crash_at``-th call, as if the process were killed mid-step."""

    def __init__(self, crash_at: int) -> None:
        super().__init__(stochastic=True)
        self.calls = 0
        self.crash_at = crash_at

    def __call__(self, output, batch):
        self.calls += 1
        if self.calls == self.crash_at:
            raise SimulatedKillError(f"simulated kill at objective call {self.calls}")
        return super().__call__(output, batch)


def _resume_config(output_dir) -> TrainConfig:
    # 16 samples, global batch 2×2 = 4: 4 steps per epoch; the LR halves after epochs 1 and 2, so the
    # checkpoint at step 6 sits mid-epoch with a decayed LR, shuffled order and random augmentation.
    return TrainConfig(epochs=3, max_steps=10, batch_size=2, grad_accum_steps=2, lr=3e-3, lr_milestones=(1, 2),
                       checkpoint_every=6, output_dir=str(output_dir), progress=False, seed=7)


def _run(output_dir, objective, resume=None, model_seed=0):
    model = build_model(seed=model_seed, dropout=0.2)
    trainer = Trainer(model, objective, train_dataset(16), _resume_config(output_dir), transform=augmentation())
    return trainer, trainer.fit(resume=resume)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    """The uninterrupted 10-step reference run (shared by the resume tests)."""
    output_dir = tmp_path_factory.mktemp("straight")
    trainer, _ = _run(output_dir, ToyObjective(stochastic=True))
    return trainer, output_dir


def test_resume_from_mid_run_checkpoint_is_bit_identical(tmp_path, straight_run):
    reference, straight_dir = straight_run

    crashed = tmp_path / "crashed"
    with pytest.raises(SimulatedKillError):
        # 2 objective calls per step: call 16 is the second micro-batch of step 8 (checkpoint at step 6).
        _run(crashed, SimulatedKillErroringObjective(crash_at=16))
    assert [p.name for p in list_checkpoints(crashed)] == ["step_00000006.pt"]
    assert max(r["step"] for r in read_jsonl(crashed / "log.jsonl")) == 7

    # A fresh process: other initial weights (overwritten by the checkpoint), fresh objective and RNGs.
    resumed, result = _run(crashed, ToyObjective(stochastic=True), resume=list_checkpoints(crashed)[0], model_seed=5)
    assert result.step == 10 and result.epoch == 2

    _assert_same_tensors(parameter_snapshot(reference.model), parameter_snapshot(resumed.model), "model")
    _assert_same_tensors(reference.optimizer.state_dict(), resumed.optimizer.state_dict(), "optimizer")
    assert reference.scheduler.state_dict() == resumed.scheduler.state_dict()
    straight_log = _comparable(read_jsonl(straight_dir / "log.jsonl"))
    assert [r["step"] for r in straight_log] == list(range(1, 11))
    assert _comparable(read_jsonl(crashed / "log.jsonl")) == straight_log
    # The LR really decayed inside this run: 3e-3 in epoch 0, 1.5e-3 in epoch 1, 7.5e-4 in epoch 2.
    assert [r["lr/default"] for r in straight_log] == [3e-3] * 4 + [1.5e-3] * 4 + [7.5e-4] * 2


def test_resume_depends_on_the_restored_rng_state(tmp_path, straight_run):
    """Negative control: the same checkpoint with someone else's RNG state does not reproduce the run,
    so the bit-identity above really relies on restoring the RNG streams (dropout, NumPy, Python)."""
    reference, straight_dir = straight_run
    payload = load_training_state(list_checkpoints(straight_dir)[0])
    other = load_training_state(list_checkpoints(straight_dir)[-1])
    payload["rng"] = other["rng"]
    tampered = tmp_path / "tampered.pt"
    torch.save(payload, tampered)
    resumed, _ = _run(tmp_path / "tampered_run", ToyObjective(stochastic=True), resume=tampered)
    differs = [not torch.equal(a, b) for a, b in zip(reference.model.parameters(), resumed.model.parameters())]
    assert any(differs)


def test_resume_latest_continues_and_finished_run_is_a_no_op(tmp_path):
    config = TrainConfig(epochs=1, max_steps=4, batch_size=2, lr=1e-3, checkpoint_every=2, output_dir=str(tmp_path),
                         progress=False)
    first = Trainer(build_model(), ToyObjective(), train_dataset(8), config)
    first.fit(resume="latest")  # nothing to resume: a fresh start
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000002.pt", "step_00000004.pt"]
    again = Trainer(build_model(seed=3), ToyObjective(), train_dataset(8), config)
    result = again.fit(resume="latest")
    assert result.step == 4 and result.history == []
    _assert_same_tensors(parameter_snapshot(first.model), parameter_snapshot(again.model), "model")


def test_a_corrupt_latest_checkpoint_names_the_newest_intact_one(tmp_path):
    config = TrainConfig(epochs=1, max_steps=4, batch_size=2, lr=1e-3, checkpoint_every=2, output_dir=str(tmp_path),
                         progress=False)
    Trainer(build_model(), ToyObjective(), train_dataset(8), config).fit()
    older, newest = list_checkpoints(tmp_path)
    newest.write_bytes(newest.read_bytes()[:100])  # truncated, as by a full disk
    again = Trainer(build_model(), ToyObjective(), train_dataset(8), config)
    with pytest.raises(CheckpointError, match=f"newest intact checkpoint is {older}: resume from it"):
        again.fit(resume="latest")


def test_resume_rejects_a_checkpoint_of_another_model(tmp_path):
    config = TrainConfig(epochs=1, max_steps=2, batch_size=2, output_dir=str(tmp_path), progress=False)
    Trainer(build_model(direct=False), ToyObjective(), train_dataset(8), config).fit()
    other = Trainer(build_model(direct=True), ToyObjective(), train_dataset(8), config.replace(output_dir=None))
    with pytest.raises(CheckpointError, match="direct"):
        other.fit(resume=list_checkpoints(tmp_path)[-1])


# ----------------------------------------------------------------------------- accumulation, bf16, bad steps
def test_gradient_accumulation_matches_one_big_batch():
    """batch 4 in one go and 2 micro-batches of 2 see the same samples: same updates up to rounding."""
    results = []
    for batch_size, accum in ((4, 1), (2, 2)):
        model = build_model(seed=1)
        config = TrainConfig(epochs=1, max_steps=3, batch_size=batch_size, grad_accum_steps=accum, lr=1e-3,
                             progress=False)
        train(model, ToyObjective(), train_dataset(12), config, transform=augmentation())
        results.append(parameter_snapshot(model))
    for name in results[0]:
        torch.testing.assert_close(results[0][name], results[1][name], rtol=0, atol=1e-6, msg=name)


def test_bf16_autocast_trains_with_finite_float32_losses():
    model = build_model(seed=0)
    conv_dtypes = []
    model.volume.features[0].register_forward_hook(lambda module, args, out: conv_dtypes.append(out.dtype))
    loss_dtypes = []

    def objective(output, batch):
        losses = ToyObjective()(output, batch)
        loss_dtypes.append(losses["aggregated"].dtype)
        return losses

    config = TrainConfig(epochs=1, max_steps=2, batch_size=2, bf16=True, progress=False)
    before = parameter_snapshot(model)
    result = train(model, objective, train_dataset(4), config)
    assert set(conv_dtypes) == {torch.bfloat16}  # the network really ran under bf16 autocast
    assert set(loss_dtypes) == {torch.float32}  # the evidential loss stays float32
    assert all(math.isfinite(r["loss"]) for r in result.history)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert any(not torch.equal(before[n], v) for n, v in model.state_dict().items())
    assert not torch.is_autocast_enabled("cpu")


def test_non_finite_gradient_skips_the_update():
    model = build_model(seed=0)
    calls = {"n": 0}

    def objective(output, batch):
        calls["n"] += 1
        losses = ToyObjective()(output, batch)
        if calls["n"] == 2:
            losses["aggregated"] = losses["aggregated"] * float("nan")
        return losses

    config = TrainConfig(epochs=1, max_steps=3, batch_size=2, progress=False)
    trainer = Trainer(model, objective, train_dataset(6), config)
    snapshots = []
    trainer.optimizer.register_step_pre_hook(lambda optimizer, args, kwargs: snapshots.append(trainer.progress.step))
    with pytest.warns(UserWarning, match="update is skipped"):
        result = trainer.fit()
    assert snapshots == [0, 2]  # the optimiser ran for steps 1 and 3 only
    assert [r.get("skipped", 0) for r in result.history] == [0, 1, 0]


def test_objective_may_return_a_scalar_and_custom_inputs():
    model = build_model(seed=0, direct=False)

    def objective(output, batch):
        return (output.disparity - batch["disparity"]).abs().mean()

    def inputs(batch):
        return (batch["left"], batch["right"]), {}

    result = train(model, objective, train_dataset(4),
                   TrainConfig(epochs=2, batch_size=2, lr=1e-3, progress=False), model_inputs=inputs)
    assert result.step == 4 and set(result.history[0]) >= {"loss", "grad_norm", "lr/default", "epoch"}


def test_objective_results_are_checked():
    model = build_model(seed=0, direct=False)
    config = TrainConfig(epochs=1, max_steps=1, batch_size=2, progress=False)
    with pytest.raises(KeyError, match="aggregated"):
        train(model, lambda out, batch: {"l1": out.disparity.mean()}, train_dataset(2), config)
    with pytest.raises(ValueError, match="scalar"):
        train(model, lambda out, batch: out.disparity, train_dataset(2), config)


def test_dataset_smaller_than_a_global_batch_is_refused():
    with pytest.raises(ValueError, match="fewer than one global batch"):
        Trainer(build_model(), ToyObjective(), train_dataset(3), TrainConfig(batch_size=2, grad_accum_steps=2))


def test_batch_objective_passes_the_ground_truth_positionally():
    seen = []

    def loss(output, disp, occ_mask, occ_mask_right):
        seen.append((disp, occ_mask, occ_mask_right))
        return {"aggregated": output.disparity.mean() * 0 + disp.mean()}

    model = build_model(seed=0, direct=False)
    result = train(model, BatchObjective(loss), train_dataset(2),
                   TrainConfig(epochs=1, batch_size=2, progress=False))
    disp, occ, occ_right = seen[0]
    assert disp.shape == occ.shape == occ_right.shape == (2, 40, 80) and occ.dtype == torch.bool
    assert result.history[0]["loss"] == pytest.approx(disp.mean().item())
    only_disp = BatchObjective(lambda out, d: d.sum(), keys=("disparity",))
    assert only_disp(None, {"disparity": torch.ones(2)}).item() == 2.0


def test_deterministic_option_switches_pytorch_to_deterministic_kernels():
    was = torch.are_deterministic_algorithms_enabled()
    try:
        Trainer(build_model(), ToyObjective(), train_dataset(2), TrainConfig(batch_size=1, deterministic=True))
        assert torch.are_deterministic_algorithms_enabled()
    finally:
        torch.use_deterministic_algorithms(was)
