r"""Peak resident memory of the preallocated buffers (reliability issue).

  python tools/bench_memory.py --out bench/memory.json

Each measurement runs in a fresh subprocess and reports the process's peak RSS (ru_maxrss)
before and after building the buffer, and what the buffer says it needs. Buffers commit
their pages at construction, so this peak is reached at start-up, not hours later.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_CHILD = r"""
import json, resource, sys, time
import torch
import ira
from ira.buffers import ActionBuffer, ReplayBuffer
kind, n, obs, act = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
before = peak()
t = time.perf_counter()
if kind == "replay":
    buf = ReplayBuffer(n, obs, act, seed=0)
    need = buf.nbytes
else:
    buf = ActionBuffer(n, act)
    for i in range(0, n, 10_000):  # in chunks, so that no big temporary counts in the peak
        buf.add(torch.rand(min(10_000, n - i), act) * 2 - 1)
    need = 4 * n * act
    if kind == "action+index":
        from ira.retrieval import KNNIndex
        index = KNNIndex(buf)
        index.search(torch.rand(256, act) * 2 - 1, 10)
seconds = time.perf_counter() - t
print(json.dumps({"kind": kind, "n": n, "obs": obs, "act": act, "declared_gib": need / 2**30,
                  "peak_rss_before_gib": before, "peak_rss_after_gib": peak(),
                  "build_seconds": seconds}))
"""

CASES = [("replay", 1_000_000, 67, 21), ("replay", 1_000_000, 17, 6),
         ("action", 500_000, 0, 21), ("action+index", 500_000, 0, 21),
         ("action+index", 200_000, 0, 6)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="bench/memory.json")
    a = p.parse_args()
    rows = []
    for kind, n, obs, act in CASES:
        out = subprocess.run([sys.executable, "-c", _CHILD, ROOT, kind, str(n), str(obs),
                              str(act)], capture_output=True, text=True, check=True,
                             cwd=ROOT)  # `-c` imports from the working directory first
        row = json.loads(out.stdout.strip().splitlines()[-1])
        row["added_gib"] = row["peak_rss_after_gib"] - row["peak_rss_before_gib"]
        rows.append(row)
        print(f"{kind:13} n={n:>9,} obs={obs:3} act={act:3}: declared {row['declared_gib']:.3f}"
              f" GiB, peak RSS {row['peak_rss_before_gib']:.3f} -> "
              f"{row['peak_rss_after_gib']:.3f} GiB (+{row['added_gib']:.3f}), "
              f"{row['build_seconds']:.2f} s")
    with open(a.out, "w") as f:
        json.dump({"command": " ".join(["python", *sys.argv]), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
