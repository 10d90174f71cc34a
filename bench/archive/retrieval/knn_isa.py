"""The native k-NN kernel's instruction-set forms side by side: plain C, AVX2, AVX-512.

ira/_knn.c writes each 16-wide loop three times (tests/test_retrieval.py checks that they
give the same bits and do the same work); a build with only one form's flags
(retrieval.load_native(arch)) runs that form. This times one [add an action, search 256
queries] cycle per form, interleaved round by round in one process (so load changes hit
all forms alike), on the retrieval table's saturated data (d = 6: box engine, d = 21:
bitmaps, n = 2e5, k = 10, L-inf, one thread), and then whole native IRA updates
(tools/bench.py's, cheetah and humanoid sizes) whose index runs on each form, also
interleaved. Forms the CPU lacks are left out.

    python bench/archive/retrieval/knn_isa.py --rounds 60 \
        > bench/archive/retrieval/knn_isa_<cpu>.log
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import time
from pathlib import Path

import torch

from ira import retrieval, runinfo  # noqa: E402
from ira.buffers import ActionBuffer  # noqa: E402
from ira.native_update import cpu_flags  # noqa: E402


def saturated(m: int, d: int, gen: torch.Generator) -> torch.Tensor:
    base = torch.randint(0, 2, (m, d), generator=gen).float() * 2 - 1
    return (base + 0.1 * torch.randn(m, d, generator=gen)).clamp(-1, 1)


def with_form(lib, make):
    """make() with retrieval.load_native returning this form's build."""
    saved = retrieval.load_native
    retrieval.load_native = lambda: lib
    try:
        return make()
    finally:
        retrieval.load_native = saved


def load_tools_bench():
    path = Path(__file__).resolve().parents[3] / "tools" / "bench.py"
    spec = importlib.util.spec_from_file_location("tools_bench", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--n", type=int, default=200_000)
    parser.add_argument("--update-rounds", type=int, default=9)
    parser.add_argument("--updates", type=int, default=20, help="updates per timed round")
    args = parser.parse_args()
    torch.set_num_threads(1)
    flags = cpu_flags()
    forms = {name: f for name, (f, need) in retrieval.ISA_FORMS.items() if need <= flags}
    print(f"cpu: {runinfo.cpu()}; torch threads 1; load {os.getloadavg()[0]:.2f}")
    for engine, d in (("boxes", 6), ("bitmap", 21)):
        gen = torch.Generator().manual_seed(d)
        setups = {}
        for name, f in forms.items():
            buf = ActionBuffer(args.n, d)
            buf.add(saturated(args.n, d, torch.Generator().manual_seed(0)))
            index = with_form(retrieval.load_native(f),
                              lambda buf=buf, e=engine: retrieval.KNNIndex(buf, engine=e))
            setups[name] = (buf, index)
        times: dict[str, list[float]] = {name: [] for name in setups}
        for _ in range(args.rounds):
            new, q = saturated(1, d, gen), saturated(256, d, gen)
            results = []
            for name, (buf, index) in setups.items():
                t0 = time.perf_counter()
                buf.add(new)
                results.append(index.search(q, 10))
                times[name].append(time.perf_counter() - t0)
            assert all(torch.equal(r.slots, results[0].slots) for r in results)
        plain = statistics.median(times["plain C"])
        for name, ts in times.items():
            med = statistics.median(ts)
            print(f"{engine:6s} d={d:2d} n={args.n} {name:8s} median {med * 1e3:7.2f} ms  "
                  f"min {min(ts) * 1e3:7.2f} ms  plain C / this {plain / med:5.2f}x")
    tb = load_tools_bench()
    for task, obs, act in (("cheetah", 17, 6), ("humanoid", 67, 21)):
        setups = {name: with_form(retrieval.load_native(f),
                                  lambda o=obs, a=act: tb.build("ira_native", o, a))
                  for name, f in forms.items()}
        times = {name: [] for name in setups}
        for r in range(args.update_rounds):
            for name, (agent, replay, buf, stream) in setups.items():
                times[name].append(tb.time_updates(agent, replay, buf, stream,
                                                   args.updates, r * args.updates))
        plain = statistics.median(times["plain C"])
        for name, ts in times.items():
            med = statistics.median(ts)
            print(f"IRA native update {task:8s} {name:8s} median {med * 1e3:7.2f} ms  "
                  f"min {min(ts) * 1e3:7.2f} ms  plain C / this {plain / med:5.2f}x")
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
