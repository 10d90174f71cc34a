"""Benchmark of the exact k-NN retrieval (ira.retrieval) against torch brute force.

For each data set, action dimension d and buffer size n it fills an ActionBuffer of capacity
n (so every further insert evicts the oldest action), builds a KNNIndex, and times repeated
training-loop cycles: add one action, then search a batch of queries (the cycle time thus
includes the index upkeep). Brute force is `torch.cdist(queries, data, p=inf)` + `topk`,
chunked over the data, timed on fewer repetitions and checked against ours. Both run side by
side in the same process with the same number of threads.

    .venv/bin/python tools/bench_retrieval.py --out bench/retrieval.json --md bench/retrieval.md

Data sets (all with Gaussian exploration noise of std 0.1, clipped to [-1, 1]; queries are
fresh draws from the same distribution):
  uniform    actions uniform in [-1, 1]^d;
  clustered  actions near one of 8 random corner patterns in {-1, 1}^d;
  saturated  every dimension independently at -1 or +1 (the hardest case for pruning).

`run(...)` returns the rows as dicts, for tools/bench.py.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from ira import retrieval  # noqa: E402
from ira.buffers import ActionBuffer  # noqa: E402
from ira.retrieval import KNNIndex  # noqa: E402

DATASETS = ("uniform", "clustered", "saturated")
NOISE = 0.1  # exploration noise std
N_PATTERNS = 8  # corner patterns of the clustered data set
BRUTE_CHUNK = 65536  # data rows per cdist call (bounded memory)


def sample_actions(dataset: str, m: int, d: int, gen: torch.Generator,
                   patterns: torch.Tensor | None = None) -> torch.Tensor:
    """m actions [m, d] from one of DATASETS (patterns: [N_PATTERNS, d] for 'clustered')."""
    if dataset == "uniform":
        base = torch.rand(m, d, generator=gen) * 2 - 1
    elif dataset == "clustered":
        assert patterns is not None
        base = patterns[torch.randint(0, patterns.shape[0], (m,), generator=gen)]
    elif dataset == "saturated":
        base = torch.randint(0, 2, (m, d), generator=gen).float() * 2 - 1
    else:
        raise ValueError(f"unknown data set {dataset!r}: use one of {', '.join(DATASETS)}")
    return (base + NOISE * torch.randn(m, d, generator=gen)).clamp_(-1.0, 1.0)


def brute_force_cdist(data: torch.Tensor, queries: torch.Tensor, k: int,
                      p: float) -> torch.Tensor:
    """k smallest cdist distances [B, k] of queries [B, d] to data [n, d], chunked."""
    best = None
    for start in range(0, data.shape[0], BRUTE_CHUNK):
        dist = torch.cdist(queries, data[start:start + BRUTE_CHUNK], p=p)
        part = torch.topk(dist, min(k, dist.shape[1]), dim=1, largest=False).values
        best = part if best is None else torch.topk(torch.cat([best, part], 1), k, dim=1,
                                                    largest=False).values
    assert best is not None
    return best.sort(dim=1).values


def _stats(times_s: list[float]) -> tuple[float, float, float]:
    """Median, 90th percentile and minimum, in milliseconds."""
    ms = sorted(t * 1e3 for t in times_s)
    p90 = ms[min(len(ms) - 1, int(round(0.9 * (len(ms) - 1))))]
    return statistics.median(ms), p90, ms[0]


def upkeep_inserts(index: KNNIndex) -> int:
    """Inserts between two full rebuilds of a full buffer's index: one snapshot per tail for
    the box engine, one rebuild per turnover for the bitmap engine."""
    n = index.buffer.capacity
    if index.engine == "boxes":
        return min(retrieval._BOX_TAIL, max(retrieval._BOX_SUPER, n // 4))
    return n


def bench_one(dataset: str, d: int, n: int, repeats: int, bf_repeats: int, k: int = 10,
              batch: int = 256, metric: str = "linf", seed: int = 0,
              engine: str = "auto") -> dict:
    """Times one configuration; returns a row (times in ms)."""
    gen = torch.Generator().manual_seed(seed * 1000003 + d * 1009 + n)
    patterns = torch.randint(0, 2, (N_PATTERNS, d), generator=gen).float() * 2 - 1
    buf = ActionBuffer(n, d)
    buf.add(sample_actions(dataset, n, d, gen, patterns))
    t0 = time.perf_counter()
    index = KNNIndex(buf, metric=metric, engine=engine)  # type: ignore[arg-type]
    build_s = time.perf_counter() - t0
    query_sets = [sample_actions(dataset, batch, d, gen, patterns) for _ in range(8)]
    new_actions = sample_actions(dataset, repeats + 1, d, gen, patterns)
    index.search(query_sets[0], k)  # warm-up
    index.search_stats(reset=True)
    load_before = os.getloadavg()[0]
    cycles = []
    for r in range(repeats):
        q = query_sets[r % len(query_sets)]
        t0 = time.perf_counter()
        buf.add(new_actions[r])  # evicts the oldest action
        res = index.search(q, k)
        cycles.append(time.perf_counter() - t0)
    work = index.search_stats()
    p = {"linf": float("inf"), "l1": 1.0, "l2": 2.0}[metric]
    brute = []
    exact = True
    for r in range(bf_repeats if n <= 200_000 else max(1, bf_repeats // 3)):
        q = query_sets[r % len(query_sets)]
        t0 = time.perf_counter()
        ref = brute_force_cdist(buf.actions, q, k, p)
        brute.append(time.perf_counter() - t0)
        ours = index.search(q, k).distances
        # cdist's L-inf distances are bit-identical to ours; its L1/L2 sum in another order
        exact &= bool(torch.equal(ours, ref)) if metric == "linf" else \
            bool(torch.allclose(ours, ref, rtol=1e-5, atol=1e-6))
    del res
    ours_med, ours_p90, ours_min = _stats(cycles)
    bf_med, bf_p90, bf_min = _stats(brute)
    per_query = {key: value / (repeats * batch) for key, value in work.items()}
    # the rebuilds the timed cycles did not include, spread over the inserts between them
    upkeep_ms = build_s * 1e3 / upkeep_inserts(index)
    return {
        "dataset": dataset, "d": d, "n": n, "k": k, "batch": batch, "metric": metric,
        "engine": index.engine, "upkeep_amortised_ms": round(upkeep_ms, 4),
        "ours_with_upkeep_ms": round(ours_med + upkeep_ms, 3),
        "speedup_with_upkeep": round(bf_med / (ours_med + upkeep_ms), 1),
        "threads": torch.get_num_threads(), "repeats": repeats, "bf_repeats": bf_repeats,
        "ours_median_ms": round(ours_med, 3), "ours_p90_ms": round(ours_p90, 3),
        "ours_min_ms": round(ours_min, 3), "brute_median_ms": round(bf_med, 2),
        "brute_p90_ms": round(bf_p90, 2), "brute_min_ms": round(bf_min, 2),
        "speedup": round(bf_med / ours_med, 1), "exact": exact,
        "build_ms": round(build_s * 1e3, 1),
        "rebuild_amortised_us_per_insert": round(upkeep_ms * 1e3, 3),
        "candidates_per_query": round(per_query["candidates"], 1),
        "bitmap_passes_per_query": round(per_query.get("terms", 0.0), 1),
        "blocks_per_query": round(per_query.get("blocks", 0.0), 1),
        "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2),
    }


def run(dims=(1, 2, 4, 6, 12, 21), sizes=(100_000, 200_000, 500_000), datasets=DATASETS,
        repeats: int = 50, bf_repeats: int = 3, k: int = 10, batch: int = 256,
        metric: str = "linf", seed: int = 0, verbose: bool = True,
        engines=("auto",)) -> list[dict]:
    """Benchmarks every (dataset, d, n) with each engine; returns one row per configuration.
    Brute force is timed bf_repeats times (a third as often for n > 2e5)."""
    rows = []
    for dataset in datasets:
        for d in dims:
            for n in sizes:
                for engine in engines:
                    row = bench_one(dataset, d, n, repeats, bf_repeats, k, batch, metric,
                                    seed, engine)
                    rows.append(row)
                    if verbose:
                        print(format_row(row), flush=True)
    return rows


HEADER = ("| metric | data set | d | n | engine | ours median ms | ours p90 ms | ours min ms | "
          "upkeep ms | brute force median ms | brute min ms | speedup (median + upkeep) | "
          "exact | candidates/query | load |")
RULE = "|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|:---:|---:|---:|"


def format_row(row: dict) -> str:
    return (f"| {row['metric']} | {row['dataset']} | {row['d']} | {row['n']:,} | "
            f"{row['engine']} | {row['ours_median_ms']:.2f} | "
            f"{row['ours_p90_ms']:.2f} | {row['ours_min_ms']:.2f} | "
            f"{row['upkeep_amortised_ms']:.3f} | "
            f"{row['brute_median_ms']:.0f} | {row['brute_min_ms']:.0f} | "
            f"{row['speedup_with_upkeep']:.0f}x | {'yes' if row['exact'] else 'NO'} | "
            f"{row['candidates_per_query']:.0f} | {row['load_before']:.1f} |")


def format_table(rows: list[dict]) -> str:
    return "\n".join([HEADER, RULE, *map(format_row, rows)])


def machine_info() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpus": os.cpu_count()}
    try:
        model = [ln for ln in Path("/proc/cpuinfo").read_text().splitlines()
                 if ln.startswith("model name")]
        info["cpu"] = model[0].split(":", 1)[1].strip() if model else platform.processor()
    except OSError:
        info["cpu"] = platform.processor()
    try:
        info["uptime"] = subprocess.run(["uptime"], capture_output=True, text=True,
                                        timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _ints(text: str) -> list[int]:
    return [int(float(x)) for x in text.split(",") if x]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the rows and metadata as JSON here")
    parser.add_argument("--md", type=Path, help="also write a markdown report here")
    parser.add_argument("--dims", default="1,2,4,6,12,21", help="action dimensions")
    parser.add_argument("--sizes", default="1e5,2e5,5e5", help="buffer sizes n")
    parser.add_argument("--datasets", default=",".join(DATASETS), help="data sets")
    parser.add_argument("--repeats", type=int, default=50, help="timed [add, search] cycles")
    parser.add_argument("--bf-repeats", type=int, default=3, help="timed brute-force batches")
    parser.add_argument("--k", type=int, default=10, help="neighbours per query")
    parser.add_argument("--batch", type=int, default=256, help="queries per search")
    parser.add_argument("--metric", default="linf", choices=("linf", "l1", "l2"))
    parser.add_argument("--extra-metrics", default="", help="also these metrics (e.g. l1,l2), "
                        "on --extra-dims x --extra-sizes only")
    parser.add_argument("--extra-dims", default="6,21")
    parser.add_argument("--extra-sizes", default="2e5")
    parser.add_argument("--engines", default="auto", help="native engines, e.g. bitmap,boxes "
                        "(auto: the one KNNIndex picks for d)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    command = " ".join([".venv/bin/python",
                        "tools/bench_retrieval.py", *(argv if argv is not None else sys.argv[1:])])
    before = machine_info()
    print(HEADER + "\n" + RULE, flush=True)
    t0 = time.time()
    engines = args.engines.split(",")
    rows = run(_ints(args.dims), _ints(args.sizes), args.datasets.split(","), args.repeats,
               args.bf_repeats, args.k, args.batch, args.metric, args.seed, engines=engines)
    for metric in filter(None, args.extra_metrics.split(",")):
        rows += run(_ints(args.extra_dims), _ints(args.extra_sizes), args.datasets.split(","),
                    args.repeats, args.bf_repeats, args.k, args.batch, metric, args.seed,
                    engines=engines)
    after = machine_info()
    report = {"command": command, "machine": before, "uptime_after": after.get("uptime"),
              "wall_s": round(time.time() - t0, 1), "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(
            f"# Retrieval benchmark (k={args.k}, batch={args.batch})\n\n"
            f"Command: `{command}`\n\n"
            f"Machine: {before.get('cpu')}, {before['cpus']} CPUs, torch {before['torch']}, "
            f"{before['threads']} threads.\n\n"
            f"Load: before `{before.get('uptime')}`; after `{after.get('uptime')}`.\n\n"
            "Times per batch; ours = one [add an action (evicting the oldest), search] "
            "cycle, so the incremental index upkeep is included; upkeep = the full rebuilds "
            "those cycles did not include (the box engine's snapshot every 4096 inserts, the "
            "bitmap engine's rebuild once per buffer turnover), per insert; speedup = brute "
            "force median / (ours median + upkeep).\n\n" + format_table(rows) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
