r"""The k-NN kernel's speed after its float loops were written once on v16 (issue 41), side by
side with an earlier commit's kernel: the same searches, base and this tree alternating in
fresh processes (one thread each), so that load drifts hit both alike.

  python bench/archive/retrieval/knn_widths_speed.py --base 424edeb --rounds 3 \
      > bench/archive/retrieval/knn_widths_speed.log

Each process fills an ActionBuffer with n uniform actions of dimension d, builds the index
(the engine the agent would choose, KNNIndex's default for d), then times `--searches`
searches of 256 queries (a minibatch of pi(s)) for k = 10 after one warm-up search, with
16 new actions added before each search as training does. Prints ms per search for each
(tree, case, round) and, per case, the median ratio this tree / base.
"""

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))))

SNIPPET = r"""
import sys, time, torch
sys.path.insert(0, sys.argv[1])
from ira.buffers import ActionBuffer
from ira.retrieval import KNNIndex
torch.set_num_threads(1)
d, n, metric, searches = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
gen = torch.Generator().manual_seed(0)
buf = ActionBuffer(n, d)
buf.add(torch.rand(n, d, generator=gen) * 2 - 1)
index = KNNIndex(buf, metric=metric)
qs = [torch.rand(256, d, generator=gen) * 2 - 1 for _ in range(searches + 1)]
new = [torch.rand(16, d, generator=gen) * 2 - 1 for _ in range(searches + 1)]
index.search(qs[0], 10)
total = 0.0
for q, a in zip(qs[1:], new[1:]):
    buf.add(a)
    t = time.perf_counter()
    index.search(q, 10)
    total += time.perf_counter() - t
print(1000 * total / searches)
"""

CASES = [(6, 200_000, "linf"), (17, 200_000, "linf"), (6, 200_000, "l2")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--searches", type=int, default=200)
    a = p.parse_args()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                if line.startswith("model name")), platform.processor())
    print(f"# {' '.join(sys.argv)}\n# this tree {head} vs base {a.base}; CPU {cpu}; "
          f"{os.cpu_count()} cores")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, "base")
        os.makedirs(base)
        archive = subprocess.run(["git", "archive", a.base, "ira"], cwd=ROOT, check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", base], input=archive, check=True)
        for d, n, metric in CASES:
            times = {"base": [], "this": []}
            for r in range(a.rounds):
                for name, tree in (("base", base), ("this", ROOT)):
                    out = subprocess.run([sys.executable, "-c", SNIPPET, tree, str(d), str(n),
                                          metric, str(a.searches)], cwd=tree, env=env,
                                         check=True, capture_output=True, text=True).stdout
                    ms = float(out.split()[-1])
                    times[name].append(ms)
                    print(f"d={d:<3} n={n} {metric:4} round {r} {name:4} {ms:8.3f} ms/search",
                          flush=True)
            ratios = [t / b for t, b in zip(times["this"], times["base"])]
            print(f"d={d:<3} n={n} {metric:4} this/base median {statistics.median(ratios):.3f} "
                  f"(rounds: {', '.join(f'{x:.3f}' for x in ratios)})", flush=True)


if __name__ == "__main__":
    main()
