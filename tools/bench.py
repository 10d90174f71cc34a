r"""Update-step timings against their arithmetic floors (and the retrieval table).

  python tools/bench.py --out bench/update_bf16.json --threads 1  # native fp32 vs bf16
  python tools/bench.py --kinds td3_d2,ira,td3_d2_native,ira_native --threads 1
  python tools/bench.py --out bench/update.json --retrieval  # plus tools/bench_retrieval.py

For each update kind (TD3 with d=2, TD3 with d=1, IRA; no suffix: the PyTorch update;
"_native": `agent.backend = "native"`, ira/_update.c, fp32; "_bf16": the same with
`agent.precision = "bf16"`; "_bf16all": bf16 with no part kept in fp32, the speed the
default's fp32 actor-step forward costs; "_bf16mkl": bf16 with the products in MKL's bf16
GEMM instead of the kernel's AMX code, as before that existed) at the observation/action
sizes of cheetah (17/6) and humanoid (67/21), it times `agent.update(replay.sample(256))`
on random data (IRA also adds one action to its explored-action buffer per update, as in
training, so the retrieval index upkeep is included). Two floors:
- fp32: the update's matmul FLOPs counted from the layer shapes / the fp32 matmul
  throughput measured in the same run at 256x256;
- bf16: the sum, over the products one native bf16 update actually makes (traced from the
  kernel, `NativeUpdate.start_trace`), of each product's time at its own shape alone, in
  bf16 (on the kernel's AMX code where the CPU has it, else MKL's) or fp32, whichever is
  faster there (what the products alone could cost).
For IRA it also times the k-NN search (+ gather) of pi(s) alone, since the targets are
"<= 1.5x the bf16 floor plus the search". All of it is timed in interleaved rounds so that
machine noise hits every kind alike; the reported time is the median over rounds (and the
fastest round, for a machine too busy for medians).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import ira  # noqa: E402,F401
from configs import base  # noqa: E402
from ira import configlib, runinfo  # noqa: E402
from ira.agent import Agent  # noqa: E402
from ira.buffers import ActionBuffer, ReplayBuffer  # noqa: E402

SIZES = {"cheetah": (17, 6), "humanoid": (67, 21)}
B, H, K, N = 256, 256, 10, 200_000


# ---------------------------------------------------------------- FLOP counting
def mlp_macs(sizes: list[int]) -> int:
    """Multiply-adds of one row through a dense MLP with layer widths `sizes`."""
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def update_macs(obs: int, act: int, kind: str, k: int = K, batch: int = B,
                hidden: int = H) -> dict[str, float]:
    """Matmul multiply-adds of one update, by part (backward = 2x forward, minus the input
    gradient of a first layer whose input needs none)."""
    actor = [obs, hidden, hidden, act]
    critic = [obs + act, hidden, hidden, 1]
    a_f, c_f = mlp_macs(actor), mlp_macs(critic)
    a_in_grad = mlp_macs(actor[1:])  # input gradients of layers 2.. (not of the state)
    c_in_grad = mlp_macs(critic[1:])
    e = 2  # twin critics
    parts = {
        "target (actor' + 2 critics')": batch * (a_f + e * c_f),
        "critic fwd+bwd (2 critics)": batch * e * (c_f + c_f + c_in_grad),
        # actor: forward, Q1 forward, Q1 backward to the action (all input gradients), actor
        # backward (weights + inputs of layers 2..)
        "actor fwd+bwd (via Q1)": batch * (a_f + c_f + c_f + a_f + a_in_grad),
    }
    kind = base_kind(kind)  # same FLOPs on either backend
    if kind == "td3_d2":
        parts["actor fwd+bwd (via Q1)"] /= 2
    if kind == "ira":
        parts[f"ranking ({e} critics' x {batch * k} rows)"] = e * batch * k * c_f
        parts["RDE online pass at (s, pi(s)) fwd+bwd"] = batch * e * (c_f + c_f + c_in_grad)
    return parts


def matmul_gflops(repeats: int = 200) -> float:
    """fp32 throughput of the update's dominant shape, [256, 256] @ [256, 256] (and the
    batched [2, 256, 256] of the twin critics), best of a few trials."""
    a, b = torch.randn(B, H), torch.randn(H, H)
    a2, b2 = torch.randn(2, B, H), torch.randn(2, H, H)
    best = 0.0
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, b)
            torch.bmm(a2, b2)
        dt = time.perf_counter() - t
        best = max(best, repeats * 3 * 2 * B * H * H / dt / 1e9)
    return best


SUFFIXES = ("_native", "_bf16", "_bf16all", "_bf16mkl")


def base_kind(kind: str) -> str:
    """td3_d2, td3_d1 or ira, without the backend suffix."""
    for suffix in SUFFIXES:
        kind = kind.removesuffix(suffix)
    return kind


# ---------------------------------------------------------------- timing
def random_replay(obs: int, act: int) -> tuple[ReplayBuffer, torch.Generator]:
    """A full 50k-transition replay buffer of random data (normal observations, uniform
    actions in [-1, 1], rewards in [0, 1), no terminals) and the generator that drew it."""
    g = torch.Generator().manual_seed(0)
    replay = ReplayBuffer(50_000, obs, act, seed=0)
    n = replay.capacity
    replay.obs.copy_(torch.randn(n, obs, generator=g))
    replay.next_obs.copy_(torch.randn(n, obs, generator=g))
    replay.action.copy_(torch.rand(n, act, generator=g) * 2 - 1)
    replay.reward.copy_(torch.rand(n, generator=g))
    replay.discount.fill_(1.0)
    replay.size = n
    return replay, g


def build(kind: str, obs: int, act: int, data: str = "saturated"):
    native = kind.endswith(SUFFIXES)
    bf16 = kind.endswith(("_bf16", "_bf16all", "_bf16mkl"))
    every_part = kind.endswith("_bf16all")
    mkl = kind.endswith("_bf16mkl")
    kind = base_kind(kind)
    algorithm = {"td3_d2": "td3", "td3_d1": "td3", "ira": "ira"}[kind]
    c = base.get_config(algorithm=algorithm)
    if kind == "td3_d1":
        c.agent.policy_delay = 1
    c.agent.backend = "native" if native else "torch"
    c.agent.precision = "bf16" if bf16 else "fp32"
    c.num_steps = 10**7
    c = configlib.resolve(c)
    replay, g = random_replay(obs, act)
    buf = index = None
    if kind == "ira":
        from ira.retrieval import KNNIndex

        buf = ActionBuffer(N, act)
        buf.add(action_data(data, N + 1000, act, g))
        index = KNNIndex(buf, metric="linf")
    agent = Agent(c, obs, act, seed=0, action_buffer=buf, index=index)
    if every_part:  # no part kept in fp32 (the speed that costs the actor step precision)
        from ira.native_update import NativeUpdate

        agent._native = NativeUpdate(agent, "bf16", fp32_parts=())
    if mkl:  # the bf16 products in MKL's GEMM, not the kernel's AMX code (as before it)
        from ira.native_update import NativeUpdate

        agent._native = NativeUpdate(agent, "bf16", amx=False)
    stream = action_data(data, 100_000, act, g) if kind == "ira" else None
    return agent, replay, buf, stream


def action_data(kind: str, n: int, d: int, g: torch.Generator) -> torch.Tensor:
    """Actions in [-1, 1]: "uniform", or "saturated" (each dimension independently at +-1)
    plus Gaussian noise 0.1, clipped."""
    if kind == "uniform":
        base_ = torch.rand(n, d, generator=g) * 2 - 1
    else:
        base_ = torch.randint(0, 2, (n, d), generator=g).float() * 2 - 1
    return (base_ + 0.1 * torch.randn(n, d, generator=g)).clamp(-1, 1)


def time_updates(agent, replay, buf, stream, count: int, offset: int) -> float:
    t = time.perf_counter()
    for i in range(count):
        if buf is not None:
            buf.add(stream[(offset + i) % stream.shape[0]])
        agent.update(replay.sample(B))
    return (time.perf_counter() - t) / count


def traced_products(agent, replay) -> dict[tuple, float]:
    """{(ta, tb, M, N, K): calls per update} of a native agent's update (d updates traced:
    TD3 with d = 2 steps the actor every other one)."""
    native = agent._native
    native.start_trace()
    for _ in range(agent.policy_delay):
        agent.update(replay.sample(B))
    counts: dict[tuple, float] = {}
    for *shape, _ in native.stop_trace():
        counts[tuple(shape)] = counts.get(tuple(shape), 0.0) + 1.0 / agent.policy_delay
    return counts


def time_products(native, counts: dict[tuple, float], budget_s: float = 0.02
                  ) -> dict[tuple, tuple[float, float]]:
    """{shape: (fp32 s, bf16 s)} per call, each shape timed alone for ~budget_s."""
    out = {}
    for shape in counts:
        ta, tb, m, n, k = shape
        reps = max(3, int(budget_s / (2 * m * n * k / 100e9 + 2e-6)))
        out[shape] = tuple(native.time_product(ta, tb, m, n, k, bf, reps)
                           for bf in (False, True))
    return out


def time_search(agent, replay, count: int) -> float:
    """Seconds per k-NN search + gather of pi(s) for a replay batch (what a guided update
    does before the native kernel ranks the neighbours)."""
    queries = [agent.actor(replay.sample(B).obs).detach() for _ in range(count)]
    t = time.perf_counter()
    for q in queries:
        res = agent.index.search(q, agent.k)
        agent.index.gather(res.slots)
    return (time.perf_counter() - t) / count


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="bench/update.json")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--updates", type=int, default=40, help="updates per kind per round")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--retrieval", action="store_true", help="also run the retrieval table")
    p.add_argument("--kinds", default="td3_d2_native,td3_d1_native,ira_native,td3_d2_bf16,"
                   "td3_d1_bf16,ira_bf16,td3_d2_bf16mkl,td3_d1_bf16mkl,ira_bf16mkl,"
                   "td3_d2_bf16all,td3_d1_bf16all,ira_bf16all",
                   help="comma-separated; suffix none (PyTorch), _native (native fp32), "
                   "_bf16 (native bf16), _bf16mkl (its products in MKL, not on the kernel's "
                   "AMX code) or _bf16all (bf16 with no part kept in fp32)")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    kinds = a.kinds.split(",")
    setups = {(t, k): build(k, *SIZES[t]) for t in SIZES for k in kinds}
    for agent, replay, buf, stream in setups.values():  # warm-up
        time_updates(agent, replay, buf, stream, 30, 0)
    # the bf16 floor: the products of each (task, base kind)'s bf16 update, from its trace
    from ira.native_update import bf16_unsupported

    bf16_ok = bf16_unsupported() is None
    products = {}
    for task in SIZES:
        for kind in dict.fromkeys(base_kind(k) for k in kinds):
            agent, replay, *_ = (setups.get((task, kind + "_bf16")) or
                                 build(kind + "_bf16", *SIZES[task])) if bf16_ok else (None, None)
            if agent is not None:
                products[(task, kind)] = (agent._native, traced_products(agent, replay))
    searches = {t: setups[(t, k)] for t in SIZES for k in kinds if base_kind(k) == "ira"}
    times = {key: [] for key in setups}
    gflops, search_s = [], {t: [] for t in searches}
    product_s = {key: [] for key in products}
    for r in range(a.rounds):
        gflops.append(matmul_gflops(50))
        for key, (agent, replay, buf, stream) in setups.items():
            times[key].append(time_updates(agent, replay, buf, stream, a.updates,
                                           (r + 1) * a.updates))
        for key, (native, counts) in products.items():
            product_s[key].append(time_products(native, counts))
        for task, (agent, replay, *_) in searches.items():
            search_s[task].append(time_search(agent, replay, a.updates))
    tput = statistics.median(gflops)
    search_ms = {t: 1e3 * statistics.median(v) for t, v in search_s.items()}
    floors_bf16 = {}
    for key, (_, counts) in products.items():
        med = {s: [statistics.median(r[s][j] for r in product_s[key]) for j in (0, 1)]
               for s in counts}
        floors_bf16[key] = {
            "ms": 1e3 * sum(c * min(med[s]) for s, c in counts.items()),
            "bf16_only_ms": 1e3 * sum(c * med[s][1] for s, c in counts.items()),
            "fp32_only_ms": 1e3 * sum(c * med[s][0] for s, c in counts.items()),
            "products": [{"ta": s[0], "tb": s[1], "M": s[2], "N": s[3], "K": s[4],
                          "per_update": c, "fp32_us": 1e6 * med[s][0],
                          "bf16_us": 1e6 * med[s][1]} for s, c in counts.items()]}
    rows = []
    for (task, kind), ts in times.items():
        obs, act = SIZES[task]
        parts = update_macs(obs, act, kind)
        flops = 2 * sum(parts.values())
        floor = flops / (tput * 1e9)
        med = statistics.median(ts)
        row = {"task": task, "obs": obs, "act": act, "kind": kind,
               "ms": 1e3 * med, "ms_p90": 1e3 * sorted(ts)[int(0.9 * (len(ts) - 1))],
               "ms_min": 1e3 * min(ts),
               "gflop": flops / 1e9, "floor_ms": 1e3 * floor, "x_floor": med / floor,
               "parts_gflop": {k: 2 * v / 1e9 for k, v in parts.items()}}
        fb = floors_bf16.get((task, base_kind(kind)))
        if fb is not None:
            row["floor_bf16_ms"] = fb["ms"]
            row["search_ms"] = search_ms.get(task, 0.0) if base_kind(kind) == "ira" else 0.0
            row["x_floor_bf16_plus_search"] = 1e3 * med / (fb["ms"] + row["search_ms"])
        rows.append(row)
    by = {(r["task"], r["kind"]): r for r in rows}
    print(f"fp32 matmul throughput (256x256 @ 256x256, torch threads "
          f"{torch.get_num_threads()}): {tput:.1f} GFLOP/s (median of {a.rounds} rounds)")
    print(f"{'task':9} {'update':14} {'ms':>7} {'p90':>7} {'min':>7} {'GFLOP':>6} {'floor':>6} "
          f"{'x floor':>7} {'bf16 fl':>7} {'search':>6} {'x (bf16 fl + search)':>20}")
    for r in rows:
        extra = ""
        if "floor_bf16_ms" in r:
            extra = (f" {r['floor_bf16_ms']:7.2f} {r['search_ms']:6.2f} "
                     f"{r['x_floor_bf16_plus_search']:20.2f}")
        print(f"{r['task']:9} {r['kind']:14} {r['ms']:7.2f} {r['ms_p90']:7.2f} "
              f"{r['ms_min']:7.2f} {r['gflop']:6.3f} {r['floor_ms']:6.2f} {r['x_floor']:7.2f}"
              f"{extra}")
    for (task, kind), fb in floors_bf16.items():
        print(f"{task} {kind}: bf16 floor {fb['ms']:.2f} ms (products each in its faster "
              f"precision; all in bf16 {fb['bf16_only_ms']:.2f}, all in fp32 "
              f"{fb['fp32_only_ms']:.2f})")
    for (task, kind), r in by.items():
        fp32 = (task, base_kind(kind) + "_native")
        if kind.endswith(("_bf16", "_bf16all", "_bf16mkl")) and fp32 in by:
            f = by[fp32]
            print(f"{task} {kind}: native fp32 / bf16 time {f['ms'] / r['ms']:.2f}x "
                  f"(medians; of the fastest rounds {f['ms_min'] / r['ms_min']:.2f}x)")
        mkl = (task, kind + "mkl")
        if kind.endswith("_bf16") and mkl in by:
            m = by[mkl]
            print(f"{task} {kind}: bf16 in MKL / on AMX time {m['ms'] / r['ms']:.2f}x "
                  f"(medians; of the fastest rounds {m['ms_min'] / r['ms_min']:.2f}x)")
    for task in SIZES:
        if (task, "ira") in by and (task, "td3_d1") in by:
            i, t = by[(task, "ira")], by[(task, "td3_d1")]
            line = (f"{task}: IRA / TD3(d=1) time {i['ms'] / t['ms']:.2f}x, FLOPs "
                    f"{i['gflop'] / t['gflop']:.2f}x")
            if (task, "td3_d2") in by:
                line += f"; IRA / TD3(d=2) time {i['ms'] / by[(task, 'td3_d2')]['ms']:.2f}x"
            print(line)
    result = {"command": " ".join(["python", *sys.argv]), "matmul_gflops": tput,
              "threads": torch.get_num_threads(), "machine": runinfo.cpu(),
              "load": os.getloadavg(), "rows": rows,
              "floors_bf16": {f"{t} {k}": v for (t, k), v in floors_bf16.items()}}
    if a.retrieval:
        from tools import bench_retrieval

        result["retrieval"] = bench_retrieval.run()
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
