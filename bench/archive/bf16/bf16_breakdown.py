r"""Where a native update's time goes, fp32 vs bf16 (issue 15: why the 3x is not reached).

  python bench/archive/bf16/bf16_breakdown.py [--task cheetah|humanoid] [--rounds 60]

For each kind (TD3 d=1; IRA; native fp32, bf16 as configured, bf16 with no part kept in
fp32) it times, 1 thread, the kernel call alone (`NativeUpdate.policy` + `update` on a fixed
batch; no search, no Python around it):
- the whole call;
- the call with both BLAS pointers swapped for a function that returns at once (what is
  left: every loop of _update.c around the products, bf16 conversions included);
- the products of one update (traced from the kernel) replayed through the same BLAS calls
  in the update's order on fresh operands, and each one alone, repeated (hot caches: the
  "floor" of tools/bench.py).
Minimum over rounds (the machine is shared; the minimum is the least disturbed).
"""

import argparse
import ctypes
import os
import time

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from ira import native_update as nu  # noqa: E402
from tools import bench  # noqa: E402


def measure(kind: str, obs: int, act: int, rounds: int) -> dict[str, float]:
    agent, replay, buf, stream = bench.build(kind, obs, act)
    bench.time_updates(agent, replay, buf, stream, 20, 0)
    nat = agent._native
    batch, noise = replay.sample(bench.B), torch.randn(bench.B, act)
    nb = None
    if agent.uses_retrieval:
        res = agent.index.search(nat.policy(batch.obs), agent.k)
        nb = agent.index.gather(res.slots)

    def call():
        if nb is not None:
            nat.policy(batch.obs)
        nat.update(batch, noise, True, nb, 0.5)

    nat.start_trace(4096)
    call()
    products = nat.stop_trace()
    ops = []
    for ta, tb, m, n, k, half in products:
        dt = torch.bfloat16 if half else torch.float32
        a, b, c = torch.randn(m * k, dtype=dt), torch.randn(k * n, dtype=dt), torch.zeros(m * n)
        ops.append(((a, b, c), (ctypes.byref(nat.net), int(half), ta, tb, m, n, k,
                                a.data_ptr(), b.data_ptr(), nu._ptr(c))))

    def replay_in_order():
        for _, args in ops:
            nat.lib.upd_gemm_loop(*args, 1)

    def each_alone():
        total = 0.0
        for _, args in ops:
            t = time.perf_counter()
            nat.lib.upd_gemm_loop(*args, 10)
            total += (time.perf_counter() - t) / 10
        return total

    def best(fn):
        ts = []
        for _ in range(rounds):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return 1e3 * min(ts)

    out = {"kernel": best(call)}
    noop = ctypes.cast(nat.lib.upd_abi_version, ctypes.c_void_p).value
    saved = nat.net.sgemm, nat.net.gemm_bf16, nat.net.amx
    nat.net.sgemm, nat.net.amx = noop, 0
    nat.net.gemm_bf16 = noop if saved[1] else None
    out["without products"] = best(call)
    nat.net.sgemm, nat.net.gemm_bf16, nat.net.amx = saved
    out["products in order"] = best(replay_in_order)
    out["products each alone"] = 1e3 * min(each_alone() for _ in range(max(3, rounds // 10)))
    out["products"] = len(products)
    out["in bf16"] = sum(p[5] for p in products)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="cheetah", choices=sorted(bench.SIZES))
    p.add_argument("--rounds", type=int, default=60)
    p.add_argument("--kinds", default="td3_d1_native,td3_d1_bf16mkl,td3_d1_bf16,td3_d1_bf16all,"
                   "ira_native,ira_bf16mkl,ira_bf16,ira_bf16all")
    a = p.parse_args()
    torch.set_num_threads(1)
    obs, act = bench.SIZES[a.task]
    print(f"{a.task} ({obs}/{act}), 1 thread, ms (min of {a.rounds}), load {os.getloadavg()}")
    print(f"{'kind':16} {'kernel':>7} {'w/o products':>12} {'products in order':>17} "
          f"{'each alone':>10} {'bf16/all':>8}")
    for kind in a.kinds.split(","):
        r = measure(kind, obs, act, a.rounds)
        print(f"{kind:16} {r['kernel']:7.2f} {r['without products']:12.2f} "
              f"{r['products in order']:17.2f} {r['products each alone']:10.2f} "
              f"{r['in bf16']:>3}/{r['products']:<4}", flush=True)


if __name__ == "__main__":
    main()
