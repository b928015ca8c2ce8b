"""A write killed mid-way leaves a hidden temporary file (``.NAME.XXXXXXXX.tmp``) beside its target;
the next atomic write into that folder removes such files once they are older than a concurrent
writer could be, and nothing else (issue 28, defect 7)."""

from __future__ import annotations

import os
import time

import torch

from evidential_fusion.checkpoint import STALE_TEMPORARY_AGE_S, save_atomic
from evidential_fusion.engine.output_files import write_files_atomically


def _age(path, seconds: float) -> None:
    then = time.time() - seconds
    os.utime(path, (then, then))


def _leftovers(folder):
    """A killed write's temporary (old), a live writer's (fresh), and files that only look alike."""
    stale = folder / ".step_00000004.pt.k3j_9x2a.tmp"
    fresh = folder / ".step_00000005.pt.ab12cd34.tmp"
    mine = [folder / ".notes.tmp", folder / "step.abcdefgh.tmp", folder / ".log.jsonl.tmp"]
    for path in (stale, fresh, *mine):
        path.write_bytes(b"partial")
    for path in (stale, *mine):
        _age(path, STALE_TEMPORARY_AGE_S + 60)
    return stale, fresh, mine


def test_a_checkpoint_write_removes_stale_temporaries_only(tmp_path):
    stale, fresh, others = _leftovers(tmp_path)
    save_atomic({"x": torch.zeros(1)}, tmp_path / "step_00000006.pt")
    assert not stale.exists()
    assert fresh.exists() and all(path.exists() for path in others)
    assert (tmp_path / "step_00000006.pt").is_file()


def test_a_prediction_write_removes_stale_temporaries_only(tmp_path):
    stale, fresh, others = _leftovers(tmp_path)
    write_files_atomically({tmp_path / "a_disp.png": b"png"})
    assert not stale.exists() and fresh.exists() and all(path.exists() for path in others)
