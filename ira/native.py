"""Builds and loads the package's C kernels (ira/_knn.c, ira/_update.c).

Each source is compiled on first use with the system gcc (-O3, with -march=native when the
compiler takes it) into a cache directory ($XDG_CACHE_HOME/ira, else ~/.cache/ira, else a
private temporary directory), under a name keyed by the source, the flags and the CPU, not
by the compiler: gcc is only run when no build of this source for this CPU exists, so a
cached build keeps working after gcc is gone (a build is a function of its source; another
compiler version makes the same function). The library is written to a temporary file and
renamed into place, so concurrent processes building the same kernel are safe. A cached
library is loaded only if this user owns it and its directory and neither is writable by
others (else it is rebuilt in a fresh private directory). A kernel exports
`<prefix>_abi_version()`, checked against the Python side's so that a stale build is never
used.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

BASE_FLAGS = ("-O3", "-g", "-std=gnu11", "-ffp-contract=off", "-fno-math-errno")


class NativeBuildError(RuntimeError):
    """A native kernel could not be compiled or loaded."""


class CompilerNotFound(NativeBuildError):
    """No C compiler, and no cached build of this kernel for this CPU."""


_lock = threading.Lock()
_loaded: dict[str, ctypes.CDLL] = {}


def _trusted(path: Path) -> bool:
    """Whether `path` is this user's and not writable by group or others (a library there
    could not have been planted by someone else)."""
    if not hasattr(os, "getuid"):
        return True
    try:
        st = path.stat()
    except OSError:
        return False
    return st.st_uid == os.getuid() and not st.st_mode & 0o022


def cache_dir() -> Path:
    """A writable cache directory: $XDG_CACHE_HOME/ira, ~/.cache/ira, else a private temp
    dir (ira-cache-<uid> if this user owns it and only this user can write it, else a new
    one: a shared temporary directory is not trusted to hold libraries we load)."""
    candidates = []
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if xdg and os.path.isabs(xdg):
        candidates.append(Path(xdg) / "ira")
    home = os.environ.get("HOME", "")
    if home and os.path.isabs(home):
        candidates.append(Path(home) / ".cache" / "ira")
    for path in candidates:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(path, os.W_OK | os.X_OK):
            return path
    uid = os.getuid() if hasattr(os, "getuid") else 0
    tmp = Path(tempfile.gettempdir()) / f"ira-cache-{uid}"
    try:
        tmp.mkdir(mode=0o700, exist_ok=True)
        if _trusted(tmp) and os.access(tmp, os.W_OK | os.X_OK):
            return tmp
    except OSError:
        pass
    try:
        return _private_dir()
    except OSError:
        raise NativeBuildError(
            f"no writable cache directory for the native kernels (tried "
            f"{', '.join(map(str, [*candidates, tmp]))}): set XDG_CACHE_HOME") from None


_private: Path | None = None


def _private_dir() -> Path:
    """A fresh directory only this user can write, for this process's builds."""
    global _private
    if _private is None:
        _private = Path(tempfile.mkdtemp(prefix="ira-cache-"))
    return _private


def _cpu_signature() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    keep = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
    return "\n".join(keep)


def _compile(source: Path, flags: list[str], out: Path, what: str, instead: str) -> None:
    cmd = ["gcc", *flags, "-shared", "-fPIC", "-pthread", str(source), "-o", str(out), "-lm"]
    if sys.stderr.isatty():  # a person waits (~10 s, once per machine and source): say why
        print(f"building the {what} ({source.name}) with gcc, once; cached in {out.parent}",
              file=sys.stderr, flush=True)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    except FileNotFoundError as exc:
        raise CompilerNotFound(f"gcc was not found: install it (apt-get install gcc) to build "
                               f"the {what}, or set {instead}") from exc
    if proc.returncode != 0:
        raise NativeBuildError(f"compiling the {what} failed ({' '.join(cmd)}):\n"
                               f"{proc.stderr.strip()}\nfix the compiler setup or set {instead}")


def _flag_sets(arch: Sequence[str] | None) -> tuple[list[str], ...]:
    """The flags load() tries in order: -march=native, then the portable build (arch None)."""
    return ([*BASE_FLAGS, "-march=native"], list(BASE_FLAGS)) if arch is None \
        else ([*BASE_FLAGS, *arch],)


def _target(cache: Path, prefix: str, text: bytes, flags: list[str]) -> Path:
    """Where the build of source `text` with `flags` for this CPU lives in `cache`."""
    key = hashlib.sha256(b"\0".join(
        [text, " ".join(flags).encode(), _cpu_signature().encode()])).hexdigest()[:20]
    return cache / f"{prefix}-{key}.so"


def buildable(source: Path, prefix: str) -> bool:
    """Whether load(source, prefix) can do without a compiler or has one: a build of this
    source for this CPU is cached where it would be loaded from, or gcc is on PATH. Cheap
    (no compiling, no loading): how the config's agent.backend=auto is settled; the build
    itself (and any error of it) comes when the run starts."""
    if prefix in _loaded:
        return True
    text, cache = source.read_bytes(), cache_dir()
    if _trusted(cache) and any(
            _trusted(t) for t in (_target(cache, prefix, text, f) for f in _flag_sets(None))):
        return True
    return shutil.which("gcc") is not None


def load(source: Path, prefix: str, abi: int, what: str, instead: str,
         arch: Sequence[str] | None = None) -> ctypes.CDLL:
    """Compiles `source` (once per source/flags/CPU, cached on disk) and loads it.

    `prefix` names the cached file and the ABI function; `what` names the kernel in errors;
    `instead` is the setting that does without it (e.g. "--config.agent.backend=torch").
    `arch` fixes the instruction-set flags (e.g. ("-mavx2",), or () for the portable build),
    for tests and benchmarks that compare a kernel's code paths; None (what the package
    uses) tries -march=native, then the portable build.
    Raises CompilerNotFound if gcc is needed and missing, NativeBuildError otherwise.
    """
    name = prefix if arch is None else f"{prefix}[{' '.join(arch)}]"
    flag_sets = _flag_sets(arch)
    with _lock:
        if name in _loaded:
            return _loaded[name]
        text = source.read_bytes()
        cache = cache_dir()
        last_error: Exception | None = None
        for flags in flag_sets:
            target = _target(cache, prefix, text, flags)
            if target.exists() and not (_trusted(target) and _trusted(cache)):
                cache = _private_dir()  # someone else could have written it: build our own
                target = _target(cache, prefix, text, flags)
            if not target.exists():
                fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}-", suffix=".so", dir=cache)
                os.close(fd)
                try:
                    _compile(source, flags, Path(tmp), what, instead)
                    os.replace(tmp, target)  # atomic: concurrent builders all succeed
                except NativeBuildError as exc:  # (no gcc: a portable build may be cached)
                    last_error = exc
                    continue
                finally:
                    if os.path.exists(tmp):
                        os.unlink(tmp)
            try:
                lib = ctypes.CDLL(str(target))
            except OSError as exc:
                last_error = NativeBuildError(f"loading {target} failed: {exc}; delete it "
                                              f"to rebuild, or set {instead}")
                continue
            if getattr(lib, f"{prefix}_abi_version")() != abi:
                last_error = NativeBuildError(f"{target} has the wrong ABI version; delete it")
                continue
            _loaded[name] = lib
            return lib
        assert last_error is not None
        raise last_error
