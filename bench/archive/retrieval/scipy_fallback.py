"""The k-NN search without a C compiler (scipy's cKDTree path) against the native engine, as
training uses them: a buffer of n explored actions, then per update one insert and one
search of B = 256 queries for k = 10 (L-inf, d = 6), on one thread, over more than one of
the scipy path's 2048-insert tail cycles. Prints ms per update.

  python bench/archive/retrieval/scipy_fallback.py [--n 200000] [--iters 2100] [--rounds 2]
"""

import argparse
import time

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ira.buffers import ActionBuffer  # noqa: E402
from ira.retrieval import KNNIndex  # noqa: E402


def per_update_ms(backend: str, n: int, iters: int, d: int = 6, k: int = 10) -> float:
    rng = np.random.default_rng(0)
    buf = ActionBuffer(n, d)
    # actions of a policy: clustered around a few modes, clipped to [-1, 1]
    centres = rng.uniform(-1, 1, (16, d))
    def draw(m):
        return np.clip(centres[rng.integers(0, 16, m)] + 0.2 * rng.standard_normal((m, d)),
                       -1, 1).astype(np.float32)
    buf.add(draw(n - iters))
    index = KNNIndex(buf, "linf", backend=backend)
    queries = [torch.from_numpy(draw(256)) for _ in range(iters)]
    index.search(queries[0], k)  # builds what it keeps
    t0 = time.perf_counter()
    for q in queries:
        buf.add(draw(1))
        index.search(q, k)
    return 1e3 * (time.perf_counter() - t0) / iters


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=200_000)
    p.add_argument("--iters", type=int, default=2100)  # > one tail cycle (2048 inserts)
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(1)
    for rep in range(a.rounds):
        nat = per_update_ms("native", a.n, a.iters)
        sci = per_update_ms("scipy", a.n, a.iters)
        print(f"n={a.n} d=6 k=10 B=256 linf, round {rep}: native {nat:.2f} ms, scipy "
              f"{sci:.2f} ms per update ({sci / nat:.1f}x)", flush=True)
