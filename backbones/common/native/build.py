"""Compile ``kernels.c`` once per machine and load it with ctypes.

The library is built with the system C compiler (``$CC``, else ``cc`` or ``gcc``) for this CPU
(``-march=native``) and cached under ``$EVIDENTIAL_FUSION_CACHE`` (default
``~/.cache/evidential_fusion``)/``native``, keyed by the source, the flags, the compiler and the CPU,
so a changed kernel or another machine gets its own build. Where the CPU cannot be identified
(``/proc/cpuinfo`` unreadable or without the model and flags, e.g. outside Linux) nothing is shared:
a ``-march=native`` build for one CPU must not be loaded on another from a shared cache, so each
process builds into a folder of its own (a temporary one, removed at exit). Processes that start at
once take a lock (``fcntl.flock`` on ``native/build.lock``) around check → compile → record, so only
one of them compiles and the others load its build (where fcntl is missing, each may build; the
atomic rename keeps that safe). Each build records its sha256 beside it
(``kernels-KEY.so.sha256``); a cached library that does not match its record is rebuilt, not loaded.
The first build takes about a second and
prints nothing, so a command's own output (one line for a bad input) stays as it is. A build that cannot
run (no compiler, a read-only cache) prints nothing either and leaves the PyTorch kernels in use, which
compute the same functions (the official-parity tests run on both); :func:`unavailable_reason` says why.
``EVIDENTIAL_FUSION_NATIVE=0`` turns the native kernels off.
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import os
import platform
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path

from evidential_fusion.cache import cache_dir as project_cache_dir
from evidential_fusion.checkpoint import remove_stale_temporaries

try:
    import fcntl
except ImportError:  # not POSIX: no build lock, each process may build (still atomic)
    fcntl = None

SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared")
DISABLE_VARIABLE = "EVIDENTIAL_FUSION_NATIVE"
#: A build's temporary library (``.kernels-`` + tempfile's 8 random characters + ``.so``).
_BUILD_TEMPORARY = re.compile(r"^\.kernels-[a-z0-9_]{8}\.so$")


def cache_dir() -> Path:
    """``native/`` in the project's cache folder (:func:`evidential_fusion.cache.cache_root`)."""
    return project_cache_dir("native")


def _compiler() -> str | None:
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate):
            return candidate
    return None


def _read_cpuinfo() -> str:
    """The text of ``/proc/cpuinfo`` (OSError where there is none or it cannot be read)."""
    return Path("/proc/cpuinfo").read_text()


def _cpu_identity() -> str | None:
    """The CPU's model and feature flags (what -march=native compiles for), or None where they cannot
    be read (then no build is shared, see :func:`_library_path`)."""
    try:
        lines = _read_cpuinfo().splitlines()
    except OSError:
        return None
    wanted = [line for line in lines if line.startswith(("model name", "flags", "Features"))]
    return "\n".join(dict.fromkeys(wanted)) or None  # the first CPU's lines (all cores repeat them)


@cache
def private_dir() -> Path:
    """A folder for this process alone (a new temporary one, removed at exit): where the CPU is
    unknown, a build is not put where another machine's process could load it."""
    folder = Path(tempfile.mkdtemp(prefix=f"evidential-fusion-native-{os.getpid()}-"))
    owner = os.getpid()
    # only the creating process removes it (a forked child exits through os._exit, but be sure)
    atexit.register(lambda: os.getpid() == owner and shutil.rmtree(folder, ignore_errors=True))
    return folder


def _compiler_version(compiler: str) -> str:
    result = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30)
    return result.stdout.splitlines()[0] if result.stdout else ""


def _library_path(compiler: str) -> Path:
    """``kernels-KEY.so`` in the cache (KEY: source, flags, compiler, CPU), or in :func:`private_dir`
    where the CPU cannot be identified."""
    identity = _cpu_identity()
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(FLAGS).encode(), _compiler_version(compiler).encode(),
                 (identity or "unknown CPU").encode(), platform.machine().encode()):
        key.update(part)
        key.update(b"\0")
    folder = cache_dir() if identity is not None else private_dir()
    return folder / f"kernels-{key.hexdigest()[:16]}.so"


LOCK_NAME = "build.lock"  # never removed: a process holding the lock of a deleted file would lock nothing


@contextmanager
def _build_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``folder/build.lock`` (waiting for a build in another process to
    finish); without fcntl, no lock."""
    folder.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield
        return
    with open(folder / LOCK_NAME, "a") as stream:
        fcntl.flock(stream.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(stream.fileno(), fcntl.LOCK_UN)


_reason: str | None = None  # why the last call of library() found no library


def unavailable_reason() -> str | None:
    """Why the native kernels are not in use (switched off, no compiler, a failed build), or None when
    the library is loaded."""
    library()
    return _reason


def switched_off_by_environment() -> bool:
    """Whether ``EVIDENTIAL_FUSION_NATIVE`` turns the kernels off (0, false, no or off)."""
    return os.environ.get(DISABLE_VARIABLE, "1").strip().lower() in ("0", "false", "no", "off")


def checksum_path(library_path: Path) -> Path:
    """The file beside a built library that records its sha256 (``kernels-KEY.so.sha256``)."""
    return library_path.with_name(f"{library_path.name}.sha256")


def _sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def is_intact(library_path: Path) -> bool:
    """Whether the cached library exists and matches the checksum recorded when it was built (a file
    cut short or changed since, or one without a record, is not loaded: a truncated library crashes
    the process with SIGBUS when the loader maps it).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     library = Path(folder, "kernels-0.so")
        ...     _ = library.write_bytes(b"a library")
        ...     before = is_intact(library)
        ...     _record(library, _sha256(library))
        ...     after = is_intact(library)
        ...     _ = library.write_bytes(b"a libr")
        ...     cut = is_intact(library)
        >>> before, after, cut
        (False, True, False)
    """
    try:
        recorded = checksum_path(library_path).read_text().split()
        return bool(recorded) and recorded[0] == _sha256(library_path)
    except OSError:
        return False


def _record(library_path: Path, digest: str) -> None:
    """Write the checksum record of ``library_path`` atomically (temporary file, then rename)."""
    record = checksum_path(library_path)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{record.name}.", suffix=".tmp", dir=record.parent)
    try:
        with os.fdopen(descriptor, "w") as stream:
            stream.write(f"{digest}  {library_path.name}\n")
        os.replace(temporary, record)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def _compile(compiler: str, target: Path) -> None:
    """Build into a temporary file beside ``target``, rename it into place (atomic; concurrent
    processes that build at once each rename a complete library), then record its checksum (a
    process that looks in between finds no matching record and builds again, never loads a part)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    for pattern in (_BUILD_TEMPORARY, None):  # what killed builds and checksum writes left
        remove_stale_temporaries(target.parent, pattern=pattern)
    descriptor, temporary = tempfile.mkstemp(prefix=".kernels-", suffix=".so", dir=target.parent)
    os.close(descriptor)
    try:
        result = subprocess.run([compiler, *FLAGS, str(SOURCE), "-o", temporary], capture_output=True, text=True,
                                timeout=300)
        if result.returncode != 0:
            first = (result.stderr.strip().splitlines() or ["no message"])[0]
            raise RuntimeError(f"{compiler} failed: {first}")
        digest = _sha256(temporary)
        os.replace(temporary, target)
        _record(target, digest)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


@cache
def library() -> ctypes.CDLL | None:
    """The loaded kernel library, or None when the native kernels are off or cannot be built (silently:
    :func:`unavailable_reason` says why). Built on first use; later processes load the cached file."""
    global _reason
    _reason = None
    if switched_off_by_environment():
        _reason = f"switched off by {DISABLE_VARIABLE}={os.environ[DISABLE_VARIABLE]}"
        return None
    compiler = _compiler()
    if compiler is None:
        _reason = "no C compiler found ($CC, cc or gcc); the PyTorch kernels run"
        return None
    try:
        path = _library_path(compiler)
        if not is_intact(path):  # missing, cut short, changed, or built before checksums were recorded
            with _build_lock(path.parent):
                if not is_intact(path):  # a process that held the lock before this one may have built it
                    _compile(compiler, path)
        return _declare(ctypes.CDLL(str(path)))
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        _reason = f"the CPU kernels could not be built ({error}); the PyTorch kernels run"
        return None


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    pointer, size = ctypes.c_void_p, ctypes.c_int64
    lib.ef_mish_f32.argtypes = [pointer, pointer, size]
    lib.ef_mish_f32.restype = None
    lib.ef_row_attention_f32.argtypes = [pointer] * 10 + [size, size, size, ctypes.c_int32, pointer, size, size]
    lib.ef_row_attention_f32.restype = None
    lib.ef_row_attention_scratch.argtypes = [size, size]
    lib.ef_row_attention_scratch.restype = size
    lib.ef_row_attention_table_columns.argtypes = [size]
    lib.ef_row_attention_table_columns.restype = size
    lib.ef_disparity_regression_f32.argtypes = [pointer, size, size, size] + [pointer] * 6 + [size, size]
    lib.ef_disparity_regression_f32.restype = None
    lib.ef_disparity_regression_scratch.argtypes = [size, size]
    lib.ef_disparity_regression_scratch.restype = size
    return lib
