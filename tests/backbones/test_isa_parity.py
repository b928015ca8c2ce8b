"""Official parity on the CPU kernels of another instruction set than this machine's.

oneDNN and PyTorch pick their kernels by CPU (AVX-512 here, AVX2 on many CI machines), and their float
rounding differs between kernels. STTR's disparity mode is a discrete choice that an ulp can flip, so
an arithmetic that matches the official fixtures on one instruction set need not on another (a
recomposed in-place batch norm once passed on AVX-512 and failed on AVX2). The parity
tests are rerun in a fresh process capped at AVX2, where both libraries read the cap at start-up. Each
of them runs on the project's fused C kernels and on their PyTorch forms (the ``kernel_mode`` fixture:
the forms a machine without a C compiler, or with ``EVIDENTIAL_FUSION_NATIVE=0``, runs must match the
official outputs as the kernels do), in the suite's own process and in this rerun alike.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PARITY_TESTS = (
    "tests/backbones/test_elfnet.py::test_official_outputs_with_and_without_ground_truth",
    "tests/backbones/test_sttr.py::test_official_parity_with_and_without_ground_truth",
)


def rerun_parity(environment: dict[str, str]) -> subprocess.CompletedProcess:
    """The parity tests in a fresh process with ``environment`` over this one's."""
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", *PARITY_TESTS],
        cwd=ROOT, env={**os.environ, **environment}, capture_output=True, text=True, timeout=600,
    )


@pytest.mark.slow  # 98 s on a busy 2-core box: the parity tests on the kernels and on the PyTorch forms
def test_official_parity_holds_on_avx2_kernels():
    capped = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"} if platform.machine() in (
        "x86_64", "AMD64") else {}
    done = rerun_parity(capped)
    assert done.returncode == 0, done.stdout[-3000:]
