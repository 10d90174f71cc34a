"""Run metadata: what produced a run directory (commit, packages, machine), and reading
its JSONL files back."""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata as importlib_metadata

PACKAGES = ("torch", "numpy", "dm-control", "mujoco", "rerun-sdk", "mcap", "absl-py",
            "ml-collections", "scipy")


def git_commit() -> str:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        sha = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (sha + ("-dirty" if dirty else "")) if sha else "unknown"


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def cpu() -> str:
    """The CPU's model and the instructions the native update's speed and its bf16 path
    depend on, e.g. "AMD EPYC (avx2)" or "Intel(R) Xeon(R) Platinum 8480+ (avx512f
    avx512_bf16 amx_bf16)": runs on two machines can differ in float rounding (BLAS kernels)
    and in speed, so a run records where it ran."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    wanted = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    if "avx512f" in wanted and "avx2" in wanted:  # AVX-512 implies AVX2: name the widest
        wanted.remove("avx2")
    return f"{model} ({' '.join(wanted)})" if wanted else model


def command(drop: tuple[str, ...] = ()) -> str:
    """This process's command line in a form that can be typed again from its directory:
    `python -m ira.main ARGS` for the binary (prefixed with the `./run` wrapper when it
    started us), leaving out the flags in `drop` (e.g. `--fresh` for a resume command)."""
    argv0, args = sys.argv[0], [a for a in sys.argv[1:] if a not in drop]
    if argv0.endswith(os.path.join("ira", "main.py")):
        head = ["python", "-m", "ira.main"]
        launcher = os.environ.get("IRA_LAUNCHER")
        if launcher:
            head.insert(0, launcher)
    else:
        head = ["python", argv0]
    return shlex.join([*head, *args])


def metadata(**extra) -> dict:
    return {
        "commit": git_commit(),
        "command": command(),
        "cwd": os.getcwd(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "cpu": cpu(),
        "packages": package_versions(),
        **extra,
    }


def earlier_starts(meta_path: str, resumed_at_step: int) -> list[dict]:
    """The previous meta.json's starts (its own and its `earlier_starts`), oldest first,
    each with commit, command and start time, for the meta.json of a resumed run; the
    newest gets `resumed_at_step` of the start that follows it."""
    try:
        with open(meta_path) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return []
    starts = list(old.get("earlier_starts", []))
    starts.append({k: old.get(k) for k in ("commit", "command", "started", "cpu")})
    starts[-1]["next_start_resumed_at_step"] = resumed_at_step
    return starts


def read_jsonl(path: str) -> list[dict]:
    """The rows of a run's JSONL file (evals.jsonl, metrics.jsonl), up to a torn last line
    that a killed run may leave."""
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    break
    return rows
