"""torchrun detection and a real 2-process gloo run that matches one process with the same global batch.

Measured tolerance: after 6 AdamW steps of the toy model (crossing an epoch boundary and an LR decay),
the parameters of the 2-process gloo run (batch 2 per process) differ from the single-process run with
batch 4 by at most 2.6e-8 (6.3e-8 against batch 2 × 2 accumulation steps): float32 rounding of a
different summation order. The test allows ``PARAM_ATOL = 1e-6``; logged losses agree to 5e-8 relative
(checked at 1e-6).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from engine_toys import ToyObjective, augmentation, build_model, ddp_config, train_dataset

from evidential_fusion.engine import Trainer, detect_launch, list_checkpoints, load_training_state, read_jsonl
from evidential_fusion.engine.distributed import setup_distributed, unwrap_model, wrap_model

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
WORKER = HERE / "ddp_worker.py"
TORCHRUN_TIMEOUT_S = 150
PARAM_ATOL = 1e-6


def test_detect_launch_reads_torchrun_environment():
    assert detect_launch({}) == detect_launch({"RANK": "", "WORLD_SIZE": ""})
    info = detect_launch({"RANK": "1", "WORLD_SIZE": "4", "LOCAL_RANK": "1"})
    assert (info.rank, info.world_size, info.local_rank, info.distributed) == (1, 4, 1, True)
    assert not detect_launch({}).distributed
    with pytest.raises(ValueError, match="not an integer"):
        detect_launch({"WORLD_SIZE": "two"})
    with pytest.raises(ValueError, match="inconsistent"):
        detect_launch({"RANK": "2", "WORLD_SIZE": "2"})


def test_single_process_needs_no_process_group(monkeypatch):
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    context = setup_distributed("cpu")
    assert (context.rank, context.world_size, context.backend, context.is_main) == (0, 1, None, True)
    model = torch.nn.Linear(2, 2)
    assert wrap_model(model, context) is model and unwrap_model(model) is model


def _torchrun(output_dir: Path, nproc: int, batch_size: int) -> str:
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               str(WORKER), str(output_dir), str(batch_size)]
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True)
    try:
        output, _ = process.communicate(timeout=TORCHRUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)  # the launcher and its workers share this new session
        output, _ = process.communicate()
        pytest.fail(f"torchrun did not finish within {TORCHRUN_TIMEOUT_S} s:\n{output[-3000:]}")
    assert process.returncode == 0, output[-3000:]
    return output


def _single_process(output_dir: Path, batch_size: int, grad_accum_steps: int):
    model = build_model(seed=1)
    config = ddp_config(output_dir, batch_size, grad_accum_steps)
    trainer = Trainer(model, ToyObjective(), train_dataset(16), config, transform=augmentation())
    trainer.fit()
    return model.state_dict(), read_jsonl(output_dir / "log.jsonl")


@pytest.mark.slow  # 13 s: torchrun, two processes
def test_torchrun_two_gloo_processes_match_one_process_with_the_same_global_batch(tmp_path):
    _torchrun(tmp_path / "ddp", nproc=2, batch_size=2)
    checkpoints = list_checkpoints(tmp_path / "ddp")
    assert [p.name for p in checkpoints] == ["step_00000006.pt"]
    payload = load_training_state(checkpoints[0])
    assert payload["world_size"] == 2 and len(payload["rng"]) == 2
    assert payload["progress"] == {"step": 6, "epoch": 1, "step_in_epoch": 2}
    ddp_state = payload["model"]
    ddp_log = read_jsonl(tmp_path / "ddp" / "log.jsonl")

    state, log = _single_process(tmp_path / "single", batch_size=4, grad_accum_steps=1)
    assert state.keys() == ddp_state.keys()
    worst = max((state[k] - ddp_state[k]).abs().max().item() for k in state)
    assert worst <= PARAM_ATOL, f"max |Δθ| = {worst:.3g}"
    initial = build_model(seed=1).state_dict()
    assert max((state[k] - initial[k]).abs().max().item() for k in state) > 1e-3  # it did train
    assert [r["step"] for r in log] == [r["step"] for r in ddp_log] == list(range(1, 7))
    assert [r["lr/default"] for r in ddp_log] == [1e-3] * 4 + [5e-4] * 2  # LR decayed after epoch 0
    for mine, theirs in zip(log, ddp_log):
        assert mine["lr/default"] == theirs["lr/default"]
        for key in ("loss", "fused", "epe"):
            assert mine[key] == pytest.approx(theirs[key], rel=1e-6, abs=1e-7), (mine["step"], key)
