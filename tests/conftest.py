"""Test-session settings shared by every test folder."""

import os

# OpenMP threads that spin while waiting cost a lot on small, shared CI machines (measured here: a
# small training step 22-27 s with spinning vs 1.1-1.3 s passive on a loaded 2-core box). Set before
# torch is imported; numerics are unaffected.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

_FAILED = pytest.StashKey[bool]()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    report = yield
    if report.failed:
        item.stash[_FAILED] = True
    return report


@pytest.fixture
def tmp_path(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Path]:
    """pytest's ``tmp_path``, emptied as soon as its test has passed (a failed test's folder stays for
    inspection). The suite writes about 1 GB of checkpoints and images in all; kept until the session
    ends, that filled a CI machine's disk and turned every later test into an error."""
    yield tmp_path
    if not request.node.stash.get(_FAILED, False):
        shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.fixture(scope="session")
def motorcycle_png_pair(tmp_path_factory):
    """The bundled Motorcycle pair written as im0.png / im1.png: (left path, right path, sample)."""
    from evidential_fusion.data import load_sample, write_rgb

    folder = tmp_path_factory.mktemp("motorcycle")
    sample = load_sample("motorcycle")
    write_rgb(folder / "im0.png", sample.left)
    write_rgb(folder / "im1.png", sample.right)
    return folder / "im0.png", folder / "im1.png", sample


#: The two ways a float32 CPU forward of an adapter runs: the fused C kernels, and the PyTorch forms that
#: replace them where they are switched off (``EVIDENTIAL_FUSION_NATIVE=0``) or cannot be built (no C compiler).
KERNEL_MODES = ("fused_kernels", "pytorch_forms")


@pytest.fixture(params=KERNEL_MODES)
def kernel_mode(request: pytest.FixtureRequest) -> Iterator[str]:
    """Run a test once on the adapters' fused C kernels and once on their PyTorch forms (issue 25: the
    official parity holds on both in one run). Where the kernels are not in use (switched off, no
    compiler) the ``fused_kernels`` run would repeat the other one, and skips, saying why. (Here rather
    than in ``tests/backbones/conftest.py``: a second ``conftest`` module clashes with this one under
    ``--doctest-modules``.)"""
    from evidential_fusion_backbones.common import native  # the adapters' package: imported by the tests that ask

    if request.param == "pytorch_forms":
        with native.switched_off():
            yield request.param
        return
    if not native.available():
        pytest.skip(f"the fused kernels are not in use here ({native.unavailable_reason()}); "
                    "the pytorch_forms run covers this test")
    yield request.param
