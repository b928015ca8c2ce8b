"""The fused CPU kernels against their PyTorch forms (float64 references), and their build and fallback."""

import doctest
import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from evidential_fusion.heads import CostVolumeNIGHead
from evidential_fusion_backbones.common import native, regression
from evidential_fusion_backbones.common.layers import mish, mish_
from evidential_fusion_backbones.common.native import build
from evidential_fusion_backbones.common.regression import FusedCostVolumeNIGHead
from evidential_fusion_backbones.sttr.attention import RelativeMultiheadAttention


def test_the_examples_run() -> None:
    result = doctest.testmod(native)
    assert result.attempted >= 6 and result.failed == 0
    result = doctest.testmod(regression)
    assert result.attempted >= 3 and result.failed == 0


def _compiler_works() -> bool:
    compiler = build._compiler()
    return compiler is not None and subprocess.run([compiler, "--version"], capture_output=True).returncode == 0


#: The comparisons of a kernel with its PyTorch form need the kernels in use: where no C compiler works
#: (none installed, or CC=/bin/false), or with EVIDENTIAL_FUSION_NATIVE=0, the PyTorch forms run alone and
#: these have nothing to compare.
#: CI has a compiler, and there test_the_kernels_build_wherever_a_compiler_works makes sure they run.
needs_kernels = pytest.mark.skipif(not native.available(),
                                   reason=f"the kernels are not in use here ({build.unavailable_reason()})")


def test_the_kernels_build_wherever_a_compiler_works() -> None:
    assert native.available() == (_compiler_works() and not build.switched_off_by_environment()), \
        build.unavailable_reason()
    assert (build.unavailable_reason() is None) == native.available()


@needs_kernels
@pytest.mark.parametrize("size", [1, 7, 8, 9, 17, 1000, (1 << 16) + 3])  # tails and a threaded split
def test_native_mish_matches_float64(size: int) -> None:
    x = torch.randn(size, generator=torch.Generator().manual_seed(size)) * 40
    x[: min(size, 4)] = torch.tensor([1.5, 20.0, -80.0, 0.0])[: min(size, 4)]
    x64 = x.double()
    with torch.no_grad():
        ours = x.clone()
        assert native.mish_(ours)
    reference = F.mish(x64)
    significant = reference.abs() > 1e-30
    relative = (ours.double() - reference).abs() / reference.abs().clamp(min=1e-30)
    assert relative[significant].max() < 2e-6
    assert torch.equal(ours[x > 20], x[x > 20])


@needs_kernels
def test_native_mish_agrees_with_the_torch_form_and_propagates_non_finite(monkeypatch) -> None:
    x = torch.randn(3, 5, 33, 17) * 40
    x.view(-1)[:4] = torch.tensor([float("nan"), float("inf"), -float("inf"), -1e-40])
    with torch.no_grad():
        fused = mish(x)
        monkeypatch.setattr(native, "available", lambda: False)
        plain = mish(x)
    finite = torch.isfinite(plain)
    assert torch.equal(finite, torch.isfinite(fused)) and torch.equal(plain[~finite].isnan(), fused[~finite].isnan())
    assert torch.equal(plain[~finite & ~plain.isnan()], fused[~finite & ~fused.isnan()])
    torch.testing.assert_close(fused[finite], plain[finite], rtol=1e-6, atol=1e-30)


def test_native_mish_follows_the_memory_format_and_skips_what_it_cannot_do() -> None:
    x = (torch.randn(2, 4, 3, 6, 5) * 30).contiguous(memory_format=torch.channels_last_3d)
    expected = F.mish(x.double())
    with torch.no_grad():
        assert mish_(x) is x
    assert x.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(x.double(), expected, rtol=2e-6, atol=1e-30)
    strided = torch.randn(6, 8)[:, ::2]
    with torch.no_grad():
        assert not native.mish_(strided)  # not dense
        assert not native.mish_(torch.randn(8, dtype=torch.float64))
    assert not native.mish_(torch.randn(8, requires_grad=True))  # autograd keeps torch's Mish


def _inputs(rows: int, width: int, heads: int, dim: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    attention = RelativeMultiheadAttention(heads * dim, heads).eval()
    query = torch.randn(rows, width, heads * dim, generator=generator)
    key = torch.randn(rows, width, heads * dim, generator=generator)
    table = torch.randn(2 * width - 1, heads * dim, generator=generator)
    with torch.no_grad():
        q, k, v = attention._project(query, key)
        tables = attention._project_table(table, q.dtype)
    return attention, q, k, v, tables


@needs_kernels
@pytest.mark.parametrize("width", [1, 5, 15, 16, 17, 29, 30, 33, 63, 64, 65, 85, 171])
@pytest.mark.parametrize("dim", [12, 16])
@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("with_tables", [False, True])
def test_native_row_attention_matches_the_float64_torch_form(width, dim, causal, with_tables) -> None:
    _, q, k, v, tables = _inputs(3, width, 2, dim)
    tables = tables if with_tables else None
    mask = torch.full((width, width), float("-inf"), dtype=torch.float64).triu(1) if causal else None
    with torch.no_grad():
        fused = native.row_attention(q, k, v, tables, causal)
        as64 = None if tables is None else tuple(t.double() for t in tables)
        reference, _ = RelativeMultiheadAttention._attend(q.double(), k.double(), v.double(), as64, mask, False)
    assert fused is not None and fused.shape == (3, width, 2, dim)
    torch.testing.assert_close(fused.double(), reference.permute(1, 2, 0, 3), rtol=1e-5, atol=2e-6)


@needs_kernels
def test_native_row_attention_treats_every_row_and_head_alone_on_any_thread_count() -> None:
    _, q, k, v, tables = _inputs(6, 40, 4, 16, seed=1)
    threads = torch.get_num_threads()
    with torch.no_grad():
        whole = native.row_attention(q, k, v, tables, False)
        part = native.row_attention(q[:, 2:3], k[:, 2:3], v[:, 2:3], tables, False)
        torch.set_num_threads(1)
        try:
            serial = native.row_attention(q, k, v, tables, False)
        finally:
            torch.set_num_threads(threads)
    assert torch.equal(whole[2:3], part)
    assert torch.equal(whole, serial)


@needs_kernels
def test_attention_module_gives_the_same_output_with_either_kernel(monkeypatch) -> None:
    attention, *_ = _inputs(1, 8, 8, 16)
    query, key, table = torch.randn(4, 57, 128), torch.randn(4, 57, 128), torch.randn(113, 128)
    with torch.no_grad():
        fused, raw = attention(query, key, pos_table=table)
        monkeypatch.setattr(native, "available", lambda: False)
        plain, _ = attention(query, key, pos_table=table)
    assert raw is None
    torch.testing.assert_close(fused, plain, rtol=1e-5, atol=1e-5)


@needs_kernels
def test_switched_off_runs_the_torch_forms_inside_the_block_only() -> None:
    x = torch.randn(100)
    with native.switched_off():
        assert not native.available() and not native.mish_(x.clone())
    assert native.available()


def test_the_kernel_mode_fixture_runs_a_test_on_the_kernels_then_on_the_pytorch_forms(kernel_mode) -> None:
    """What the official-parity tests rely on (``tests/conftest.py``): the kernels are in use in
    the ``fused_kernels`` run (it skips where they are not built) and not in the ``pytorch_forms`` one."""
    assert native.available() == (kernel_mode == "fused_kernels")
    assert native.mish_(torch.randn(100)) == (kernel_mode == "fused_kernels")


def test_native_row_attention_declines_what_it_does_not_cover() -> None:
    _, q, k, v, tables = _inputs(2, 9, 2, 16)
    assert native.row_attention(q.double(), k.double(), v.double(), None, False) is None
    assert native.row_attention(q.requires_grad_(), k, v, tables, False) is None  # autograd
    wide = torch.randn(1, 2, 9, 80)  # head_dim beyond the kernel's 64
    assert native.row_attention(wide, wide, wide, None, False) is None


def test_a_failed_build_falls_back_silently_and_says_why_when_asked(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv("EVIDENTIAL_FUSION_CACHE", str(tmp_path))
    monkeypatch.delenv(build.DISABLE_VARIABLE, raising=False)  # EVIDENTIAL_FUSION_NATIVE=0 would answer first
    monkeypatch.setattr(build, "_compiler", lambda: "false")  # a "compiler" that always fails
    build.library.cache_clear()
    try:
        assert build.library() is None
        assert capsys.readouterr() == ("", "")  # a command's own output (one line for a bad input) is kept
        reason = build.unavailable_reason()
        assert "could not be built" in reason and "false failed" in reason and "PyTorch kernels" in reason
        assert not list((tmp_path / "native").glob("*.so"))  # nothing half-written is left
        monkeypatch.setattr(build, "_compiler", lambda: None)
        build.library.cache_clear()
        assert build.library() is None and "no C compiler" in build.unavailable_reason()
    finally:
        build.library.cache_clear()


@pytest.mark.slow  # 9 s on the AMD kind: three fresh processes and a build
def test_the_switch_turns_them_off_and_a_cache_serves_later_processes(tmp_path) -> None:
    probe = "from evidential_fusion_backbones.common import native; print(native.available())"
    env = {"EVIDENTIAL_FUSION_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}
    off = subprocess.run([sys.executable, "-c", probe], env={**env, "EVIDENTIAL_FUSION_NATIVE": "0"},
                         capture_output=True, text=True, check=True)
    assert off.stdout.strip() == "False" and off.stderr == ""
    first = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    (built,) = (tmp_path / "native").glob("kernels-*.so")
    stamp = built.stat().st_mtime_ns
    second = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert first.stdout.strip() == second.stdout.strip() == "True"
    assert first.stderr == second.stderr == ""  # built silently, then loaded from the cache
    assert [built] == list((tmp_path / "native").glob("kernels-*.so")) and built.stat().st_mtime_ns == stamp


@pytest.mark.slow  # about 4 s each: a build and a rebuild, in fresh processes
@pytest.mark.parametrize("damage", ["truncated", "flipped", "no checksum"])
def test_a_damaged_cached_library_is_rebuilt_not_loaded(tmp_path, damage) -> None:
    """A cached library that does not match the checksum recorded at its build (cut short, a byte
    changed, or no record) is rebuilt; loading a truncated one would end the process with SIGBUS."""
    probe = "from evidential_fusion_backbones.common import native; print(native.available())"
    env = {"EVIDENTIAL_FUSION_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}
    subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    (built,) = (tmp_path / "native").glob("kernels-*.so")
    record = built.with_name(f"{built.name}.sha256")
    whole = built.read_bytes()
    assert record.read_text().split()[0] == hashlib.sha256(whole).hexdigest()
    if damage == "truncated":
        built.write_bytes(whole[:1000])
    elif damage == "flipped":
        built.write_bytes(whole[:4000] + bytes([whole[4000] ^ 0xFF]) + whole[4001:])
    else:
        record.unlink()
    again = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.strip() == "True" and again.stderr == "", again
    assert built.read_bytes() == whole and record.read_text().split()[0] == hashlib.sha256(whole).hexdigest()


@pytest.mark.parametrize(("batch", "depth", "max_disp", "height", "width", "size"),
                         [(1, 48, 192, 8, 16, (32, 64)), (2, 12, 48, 5, 7, (20, 28)), (1, 24, 24, 6, 9, (6, 9)),
                          (1, 12, 48, 3, 3, (3, 5))])
def test_fused_cost_volume_readout_matches_the_float64_core_head(batch, depth, max_disp, height, width, size) -> None:
    """Resized, fewer disparities than wanted, no resize at all, and a chunk narrower than one
    16-pixel block (which the kernel leaves to the core's form)."""
    generator = torch.Generator().manual_seed(7)
    volume = 3 * torch.randn(batch, 4, depth, height, width, generator=generator)
    with torch.no_grad():
        fused = FusedCostVolumeNIGHead(max_disp)(volume, size)
        reference = CostVolumeNIGHead(max_disp)(volume.double(), size)
    for field in ("delta", "gamma", "alpha", "beta"):
        got, want = getattr(fused, field), getattr(reference, field)
        assert got.dtype == torch.float32 and got.shape == (batch, *size)
        torch.testing.assert_close(got.double(), want, rtol=2e-5, atol=2e-5 * max_disp)


def test_fused_readout_propagates_nan_and_steps_aside_for_autograd() -> None:
    volume = torch.randn(1, 4, 12, 4, 8)
    volume[0, 0, 3, 1, 2] = float("nan")  # one pixel's cost: its softmax, and only its own, turns NaN
    with torch.no_grad():
        out = FusedCostVolumeNIGHead(48)(volume, (4, 8))
    assert out.delta[0, 1, 2].isnan() and out.delta.isnan().sum() == 1
    trained = volume.nan_to_num().requires_grad_()
    nig = FusedCostVolumeNIGHead(48)(trained, (16, 32))  # autograd: the core's differentiable form
    (grad,) = torch.autograd.grad(nig.delta.sum(), trained)
    assert grad.abs().sum() > 0
    assert native.disparity_regression(trained.detach().flatten(3).double(), ([0], [0], [0.0])) is None


def test_a_build_removes_what_killed_builds_left(tmp_path) -> None:
    """A killed build leaves a hidden ``.kernels-XXXXXXXX.so`` (and a killed checksum write its
    ``.tmp``); the next build in that folder removes those that no live build could still be writing."""
    import os
    import time

    stale = [tmp_path / ".kernels-k3j_9x2a.so", tmp_path / ".kernels-0.so.sha256.ab12cd34.tmp"]
    fresh, other = tmp_path / ".kernels-zz99yy88.so", tmp_path / "kernels-0.so"
    for path in (*stale, fresh, other):
        path.write_bytes(b"partial")
    for path in (*stale, other):
        then = time.time() - 3600
        os.utime(path, (then, then))
    with pytest.raises(RuntimeError, match="failed"):
        build._compile("false", tmp_path / "kernels-1.so")  # a "compiler" that always fails
    assert not any(path.exists() for path in stale) and fresh.exists() and other.exists()


_RACE_PROBE = """
import pathlib, sys, time
from evidential_fusion_backbones.common.native import build
pathlib.Path(sys.argv[2]).touch()  # imported: ready to race
while not pathlib.Path(sys.argv[1]).exists():
    time.sleep(0.005)
lib = build.library()
print(lib._name if lib is not None else build.unavailable_reason())
"""


@pytest.mark.slow  # about 6 s: two fresh processes and one build
@pytest.mark.skipif(not _compiler_works(), reason="no working C compiler here")
def test_two_processes_that_start_at_once_compile_once_and_load_the_same_library(tmp_path) -> None:
    """Both wait at a start line, then build into one empty cache at once; the wrapper compiler counts
    the compiles (not ``--version``) and takes a second over each, so without the lock both would."""
    import shutil
    import time

    count, wrapper = tmp_path / "compiles.txt", tmp_path / "cc-wrapper"
    wrapper.write_text(f'#!/bin/sh\ncase "$1" in --version) ;; *) echo compile >> "{count}"; sleep 1 ;; esac\n'
                       f'exec "{shutil.which(build._compiler())}" "$@"\n')
    wrapper.chmod(0o755)
    cache, go = tmp_path / "cache", tmp_path / "go"
    env = {"EVIDENTIAL_FUSION_CACHE": str(cache), "PATH": "/usr/bin:/bin", "CC": str(wrapper)}
    ready = [tmp_path / f"ready-{n}" for n in range(2)]
    racers = [subprocess.Popen([sys.executable, "-c", _RACE_PROBE, str(go), str(flag)], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for flag in ready]
    try:
        deadline = time.monotonic() + 120
        while not all(flag.exists() for flag in ready) and time.monotonic() < deadline:
            time.sleep(0.01)
        go.touch()
        results = [racer.communicate(timeout=300) for racer in racers]
    finally:
        for racer in racers:
            racer.kill()
    assert all(racer.returncode == 0 and err == "" for racer, (_, err) in zip(racers, results)), results
    (first, _), (second, _) = results
    (built,) = (cache / "native").glob("kernels-*.so")
    assert first.strip() == second.strip() == str(built)
    assert count.read_text().splitlines() == ["compile"]


def test_an_unknown_cpu_shares_no_build(monkeypatch, tmp_path) -> None:
    """Where /proc/cpuinfo cannot be read (or names no model and flags) the build goes to a folder of
    this process's own, never the shared cache, where another CPU could load a -march=native build."""
    monkeypatch.setenv("EVIDENTIAL_FUSION_CACHE", str(tmp_path))
    compiler = build._compiler() or "cc"
    monkeypatch.setattr(build, "_compiler_version", lambda _: "cc 1.0")
    known = build._library_path(compiler)
    assert known.parent == tmp_path / "native"

    def unreadable() -> str:
        raise PermissionError("/proc/cpuinfo")

    for reader in (unreadable, lambda: "processor\t: 0\n"):
        monkeypatch.setattr(build, "_read_cpuinfo", reader)
        assert build._cpu_identity() is None
        private = build._library_path(compiler)
        assert private.parent == build.private_dir() and tmp_path not in private.parents
        assert private.name != known.name and build.private_dir().is_dir()
    assert build.private_dir() == build.private_dir()  # one folder per process


@pytest.mark.skipif(not _compiler_works(), reason="no working C compiler here")
def test_an_unknown_cpu_still_gets_the_kernels_from_its_own_build(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("EVIDENTIAL_FUSION_CACHE", str(tmp_path))
    monkeypatch.delenv(build.DISABLE_VARIABLE, raising=False)
    monkeypatch.setattr(build, "_read_cpuinfo", lambda: "")
    build.library.cache_clear()
    try:
        lib = build.library()
        assert lib is not None, build.unavailable_reason()
        assert Path(lib._name).parent == build.private_dir()
        assert not list(tmp_path.rglob("*.so"))  # nothing in the shared cache
    finally:
        build.library.cache_clear()
