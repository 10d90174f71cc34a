r"""How close to the arithmetic floor can a TD3 update get with this machine's GEMMs?

  python bench/archive/update/gemm_probe.py [--kind td3_d1|ira] [--task cheetah|humanoid]

Times, alone and back to back, every matrix product of one update (batch 256, hidden 256;
twin critics as `bmm` over 2 members, the rest as `mm`, as `ira/networks.py` runs them;
IRA: k = 10, RDE at pi(s)), 1 torch thread, and compares their sum with the floor of
`tools/bench.py` (the same FLOPs / the 256x256 matmul throughput measured here).
If the products alone already take ~1.4x the floor, an update at <= 1.5x leaves ~0.1x of
the floor for everything else (bias, ReLU and its mask, loss, Adam, Polyak, gathers).
"""

import argparse
import os
import statistics
import time

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from tools import bench  # noqa: E402

B, H, K = 256, 256, 10
SIZES = {"cheetah": (17, 6), "humanoid": (67, 21)}


def mlp(label, e, rows, sizes, backward=False, weights=True, first_input_grad=False):
    """(label, members, M, K, N) of an MLP's forward products (C[M, N] = X[M, K] @ W[K, N]),
    or of its backward: per layer from the top, dW = X^T dY and (below the top layer's
    input) dX = dY W^T, the first layer's dX only if `first_input_grad`."""
    pairs = list(zip(sizes[:-1], sizes[1:]))
    if not backward:
        return [(f"{label} fwd {i + 1}", e, rows, i_, o) for i, (i_, o) in enumerate(pairs)]
    out = []
    for i in reversed(range(len(pairs))):
        fan_in, fan_out = pairs[i]
        if weights:
            out.append((f"{label} dW{i + 1}", e, fan_in, rows, fan_out))
        if i > 0 or first_input_grad:
            out.append((f"{label} dX{i + 1}", e, rows, fan_out, fan_in))
    return out


def products(kind: str, obs: int, act: int) -> list[tuple[str, int, int, int, int]]:
    """Every matrix product of one update of `kind` ('td3_d1' or 'ira', both d = 1), as
    ira/agent.py runs it (IRA: RDE at pi(s), so the critic pass has 2B rows)."""
    actor, critic = [obs, H, H, act], [obs + act, H, H, 1]
    rows = 2 * B if kind == "ira" else B
    p = mlp("target actor", 1, B, actor) + mlp("target critics", 2, B, critic)
    if kind == "ira":
        p += mlp("ranking", 2, B * K, critic)
    p += mlp("critics", 2, rows, critic) + mlp("critics", 2, rows, critic, backward=True)
    p += mlp("actor", 1, B, actor) + mlp("Q1", 1, B, critic)
    p += mlp("Q1", 1, B, critic, backward=True, weights=False, first_input_grad=True)
    p += mlp("actor", 1, B, actor, backward=True)
    return p


def operands(e, m, k, n):
    if e == 1:
        return torch.randn(m, k), torch.randn(k, n)
    return torch.randn(e, m, k), torch.randn(e, k, n)


def run(ops, repeats):
    t = time.perf_counter()
    for _ in range(repeats):
        for f, x, w in ops:
            f(x, w)
    return (time.perf_counter() - t) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kind", choices=("td3_d1", "ira"), default="td3_d1")
    parser.add_argument("--task", choices=tuple(SIZES), default="cheetah")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    torch.set_num_threads(1)
    obs, act = SIZES[args.task]
    prods = products(args.kind, obs, act)
    ops = [(torch.mm if e == 1 else torch.bmm, *operands(e, m, k, n))
           for _, e, m, k, n in prods]
    flops = [2 * e * m * k * n for _, e, m, k, n in prods]
    agent, replay, buf, stream = bench.build(args.kind, obs, act)
    bench.time_updates(agent, replay, buf, stream, 20, 0)  # warm-up
    queries = agent.actor(replay.sample(B).obs).detach()
    tput, alone, together, update, search = [], [[] for _ in ops], [], [], []
    for r in range(args.rounds):  # interleaved rounds; medians below
        tput.append(bench.matmul_gflops(50))
        for i, op in enumerate(ops):
            alone[i].append(run([op], 50))
        together.append(run(ops, 20))
        update.append(bench.time_updates(agent, replay, buf, stream, 20, 20 * (r + 1)))
        if buf is not None:
            t = time.perf_counter()
            for _ in range(20):
                agent.index.search(queries, K)
            search.append((time.perf_counter() - t) / 20)
    gflops = statistics.median(tput)
    floor = sum(flops) / gflops / 1e9
    print(f"{args.kind} at {args.task} sizes (obs {obs}, act {act}), 1 thread; 256x256 matmul "
          f"throughput {gflops:.1f} GFLOP/s (median of {args.rounds} rounds)")
    print(f"{'product':22} {'shape':>18} {'MFLOP':>7} {'us':>8} {'x floor':>8}")
    for (label, e, m, k, n), f, ts in zip(prods, flops, alone):
        us = statistics.median(ts) * 1e6
        print(f"{label:22} {f'{e}x{m}x{k}x{n}':>18} {f / 1e6:7.2f} {us:8.1f} "
              f"{us / (f / gflops / 1e3):8.2f}")
    rows = [("floor", floor),
            ("products alone, summed", sum(statistics.median(ts) for ts in alone)),
            ("products back to back", statistics.median(together))]
    if search:
        rows.append(("k-NN search (256 queries)", statistics.median(search)))
    rows.append(("whole update (agent.update)", statistics.median(update)))
    print(f"{sum(flops) / 1e9:.3f} GFLOP")
    for label, sec in rows:
        print(f"{label:30} {sec * 1e3:7.2f} ms {sec / floor:6.2f}x floor")


if __name__ == "__main__":
    main()
