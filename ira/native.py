"""Builds and loads the package's C kernels (ira/_knn.c, ira/_update.c).

Each source is compiled on first use with the system gcc (-O3, with -march=native when the
compiler takes it) into a cache directory ($XDG_CACHE_HOME/ira, else ~/.cache/ira, else a
temporary directory), under a name keyed by the source, flags, compiler and CPU. The
library is written to a temporary file and renamed into place, so concurrent processes
building the same kernel are safe. A kernel exports `<prefix>_abi_version()`, checked
against the Python side's so that a stale build is never used.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import tempfile
import threading
from pathlib import Path

BASE_FLAGS = ("-O3", "-g", "-std=gnu11", "-ffp-contract=off", "-fno-math-errno")


class NativeBuildError(RuntimeError):
    """A native kernel could not be compiled or loaded."""


_lock = threading.Lock()
_loaded: dict[str, ctypes.CDLL] = {}


def cache_dir() -> Path:
    """A writable cache directory: $XDG_CACHE_HOME/ira, ~/.cache/ira, else a temp dir."""
    candidates = []
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if xdg and os.path.isabs(xdg):
        candidates.append(Path(xdg) / "ira")
    home = os.environ.get("HOME", "")
    if home and os.path.isabs(home):
        candidates.append(Path(home) / ".cache" / "ira")
    uid = os.getuid() if hasattr(os, "getuid") else 0
    candidates.append(Path(tempfile.gettempdir()) / f"ira-cache-{uid}")
    for path in candidates:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(path, os.W_OK | os.X_OK):
            return path
    raise NativeBuildError(
        f"no writable cache directory for the native kernels (tried "
        f"{', '.join(map(str, candidates))}): set XDG_CACHE_HOME, or use the torch backend")


def _cpu_signature() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    keep = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
    return "\n".join(keep)


def _gcc_version() -> str:
    try:
        return subprocess.run(["gcc", "--version"], capture_output=True, text=True,
                              timeout=60).stdout.splitlines()[0]
    except (OSError, IndexError, subprocess.SubprocessError):
        return "unknown"


def _compile(source: Path, flags: list[str], out: Path, what: str) -> None:
    cmd = ["gcc", *flags, "-shared", "-fPIC", "-pthread", str(source), "-o", str(out), "-lm"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    except FileNotFoundError as exc:
        raise NativeBuildError(f"gcc was not found: install it (apt-get install gcc) to build "
                               f"the {what}, or use the torch backend") from exc
    if proc.returncode != 0:
        raise NativeBuildError(f"compiling the {what} failed ({' '.join(cmd)}):\n"
                               f"{proc.stderr.strip()}\nfix the compiler setup or use the "
                               "torch backend")


def load(source: Path, prefix: str, abi: int, what: str) -> ctypes.CDLL:
    """Compiles `source` (once per source/flags/compiler/CPU, cached on disk) and loads it.

    `prefix` names the cached file and the ABI function; `what` names the kernel in errors.
    """
    with _lock:
        if prefix in _loaded:
            return _loaded[prefix]
        text = source.read_bytes()
        gcc = _gcc_version()
        cache = cache_dir()
        last_error: Exception | None = None
        for flags in ([*BASE_FLAGS, "-march=native"], list(BASE_FLAGS)):
            key = hashlib.sha256(b"\0".join(
                [text, " ".join(flags).encode(), gcc.encode(), _cpu_signature().encode()]
            )).hexdigest()[:20]
            target = cache / f"{prefix}-{key}.so"
            if not target.exists():
                fd, tmp = tempfile.mkstemp(prefix=f".{prefix}-{key}-", suffix=".so", dir=cache)
                os.close(fd)
                try:
                    _compile(source, flags, Path(tmp), what)
                    os.replace(tmp, target)  # atomic: concurrent builders all succeed
                except NativeBuildError as exc:
                    last_error = exc
                    continue
                finally:
                    if os.path.exists(tmp):
                        os.unlink(tmp)
            try:
                lib = ctypes.CDLL(str(target))
            except OSError as exc:
                last_error = NativeBuildError(f"loading {target} failed: {exc}; delete it "
                                              "to rebuild, or use the torch backend")
                continue
            if getattr(lib, f"{prefix}_abi_version")() != abi:
                last_error = NativeBuildError(f"{target} has the wrong ABI version; delete it")
                continue
            _loaded[prefix] = lib
            return lib
        assert last_error is not None
        raise last_error
