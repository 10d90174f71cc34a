"""The benchmark suite's one entry point: `python -m bench` (from the repository root).

    python -m bench list                         the benchmarks, their scripts and outputs
    python -m bench run [--log FILE] NAME [ARGS]  run one; ARGS go to its script as they are
    python -m bench run NAME --help              the benchmark's own options

A run prints a stamp line first (`# stamp: {...}`: the commit, `ira.runinfo.cpu()`, the
command as typed, the UTC time), with `--log FILE` writes the run's output (stdout and
stderr, after the stamp line) to FILE as well, and when it succeeds puts the same stamp into
each file its `--out` / `--md` arguments name: a JSON object gets a "stamp" key, a Markdown
file a first line, any other file a `<file>.stamp.json` beside it. The scripts still run on
their own (`python tools/bench.py ...`), unstamped. One-off probes and their logs are in
`bench/archive/<topic>/` (`bench/archive/README.md`), outside the suite.

`bench/` has no `__init__.py`: a namespace package (installed with the project,
pyproject.toml), so `-m bench` and `from bench.bf16_equivalence import load` work; the probes
import `tools/bench.py` as `from tools import bench`.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# name -> (script relative to the repository root, what it measures, a usual `run` tail)
SUITE: dict[str, tuple[str, str, str]] = {
    "update": ("tools/bench.py",
               "update times vs their arithmetic floor, both backends, fp32 and bf16",
               "update --out bench/update.json"),
    "retrieval": ("tools/bench_retrieval.py",
                  "the k-NN engines vs brute force over dims, sizes and action sets",
                  "retrieval --out bench/retrieval.json --md bench/retrieval.md"),
    "memory": ("tools/bench_memory.py", "peak RSS of the preallocated buffers",
               "memory --out bench/memory.json"),
    "parallel": ("tools/bench_parallel.py",
                 "how many runs the cores hold: updates/s of N copies of the binary",
                 "parallel --out bench/parallel.json"),
    "logging": ("bench/logging_overhead.py",
                "logging's cost: whole short runs with the sinks on vs off",
                "logging --out bench/logging.json"),
    "loop": ("bench/loop_overhead.py",
             "a short run's wall time split into update, acting, env, buffers, evaluation",
             "--log bench/loop_overhead.log loop --config=configs/cheetah.py --threads=1"),
    "bitcheck": ("bench/bitcheck_runs.py",
                 "whole short runs bit for bit against another commit, every algorithm",
                 "--log bench/bitcheck_runs.log bitcheck --base COMMIT"),
    "fp32-bitcheck": ("bench/fp32_bitcheck.py",
                      "native updates bit for bit against another commit (one update path)",
                      "--log bench/fp32_bitcheck.log fp32-bitcheck --base COMMIT"),
}


def _runinfo():
    """`ira/runinfo.py` alone: importing the `ira` package would set MUJOCO_GL in this
    process's environment, which the benchmark's process would inherit as the user's
    choice (`ira.USER_MUJOCO_GL`) and so skip the EGL -> OSMesa fallback."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_bench_runinfo",
                                                  os.path.join(ROOT, "ira", "runinfo.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def stamp(argv: list[str]) -> dict:
    runinfo = _runinfo()

    return {"commit": runinfo.git_commit(), "cpu": runinfo.cpu(),
            "command": shlex.join(["python", "-m", "bench", *argv]),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}


def outputs(args: list[str]) -> list[str]:
    """The files named by `--out X`, `--out=X`, `--md X`, `--md=X` in a script's arguments."""
    found = []
    for i, a in enumerate(args):
        for flag in ("--out", "--md"):
            if a == flag and i + 1 < len(args):
                found.append(args[i + 1])
            elif a.startswith(flag + "="):
                found.append(a.split("=", 1)[1])
    return found


def stamp_file(path: str, st: dict) -> str:
    """Puts `st` into the output file `path`; returns where it went."""
    if path.endswith(".json"):
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, ValueError):
            data = None
        if isinstance(data, dict):
            with open(path, "w") as f:
                json.dump({"stamp": st, **{k: v for k, v in data.items() if k != "stamp"}},
                          f, indent=2)
                f.write("\n")
            return path
    if path.endswith(".md") and os.path.exists(path):
        with open(path) as f:
            text = f.read()
        with open(path, "w") as f:
            f.write(f"Stamp: commit `{st['commit']}`, CPU {st['cpu']}, {st['date']}, "
                    f"`{st['command']}`\n\n{text}")
        return path
    side = path + ".stamp.json"
    with open(side, "w") as f:
        json.dump(st, f, indent=2)
        f.write("\n")
    return side


def list_suite() -> None:
    width = max(map(len, SUITE))
    for name, (script, what, usual) in SUITE.items():
        print(f"{name:<{width}}  {script:<26} {what}")
        print(f"{'':<{width}}  {'':<26} e.g. python -m bench run {usual}")


def run(name: str, args: list[str], log: str | None, argv: list[str]) -> int:
    script = os.path.join(ROOT, SUITE[name][0])
    st = stamp(argv)
    line = "# stamp: " + json.dumps(st)
    print(line, flush=True)
    sink = open(log, "w") if log else None  # noqa: SIM115 (closed below)
    try:
        if sink:
            sink.write(line + "\n")
        proc = subprocess.Popen([sys.executable, script, *args], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, bufsize=1)
        for chunk in proc.stdout:
            sys.stdout.write(chunk)
            sys.stdout.flush()
            if sink:
                sink.write(chunk)
                sink.flush()
        rc = proc.wait()
    finally:
        if sink:
            sink.close()
    if rc == 0 and "--help" not in args and "-h" not in args:
        for path in outputs(args):
            if os.path.exists(path):
                print(f"# stamped {stamp_file(path, st)}", file=sys.stderr)
    return rc


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(
        prog="python -m bench", description=__doc__.split("\n\n")[0],
        epilog="benchmarks: " + ", ".join(SUITE) + " (`python -m bench list`); "
        "one-off probes: bench/archive/README.md",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="the benchmarks, their scripts and usual outputs")
    r = sub.add_parser("run", help="run one benchmark, stamped",
                       description="Run one benchmark; ARGS go to its script unchanged "
                       "(`run NAME --help`: the script's own options).")
    r.add_argument("--log", help="also write the run's output (after the stamp) to this file")
    r.add_argument("name", choices=list(SUITE))
    r.add_argument("args", nargs=argparse.REMAINDER, help="the script's own arguments")
    ns, rest = p.parse_known_args(argv)
    if ns.cmd == "list":
        if rest:
            p.error(f"unrecognized arguments: {' '.join(rest)}")
        list_suite()
        return 0
    return run(ns.name, [*rest, *ns.args], ns.log, argv)


if __name__ == "__main__":
    sys.exit(main())
