r"""torch profiler table of 20 updates (1 torch thread), sorted by self CPU time.

  python bench/archive/update/profile_update.py [td3_d1|td3_d2|ira] [cheetah|humanoid]

Uses the agent of tools/bench.py (random replay data; IRA with n = 2e5 saturated actions).
The profiler adds its own per-op overhead, so read the shares of the elementwise kernels
from it, and the time of the products from bench/archive/update/gemm_probe.py.
"""

import os
import sys

import torch
from torch.profiler import ProfilerActivity, profile

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from tools import bench  # noqa: E402


def main() -> None:
    kind = sys.argv[1] if len(sys.argv) > 1 else "td3_d1"
    task = sys.argv[2] if len(sys.argv) > 2 else "cheetah"
    torch.set_num_threads(1)
    agent, replay, buf, stream = bench.build(kind, *bench.SIZES[task])
    bench.time_updates(agent, replay, buf, stream, 10, 0)  # warm-up
    t = bench.time_updates(agent, replay, buf, stream, 30, 10)
    print(f"{kind} at {task} sizes: {t * 1e3:.2f} ms per update without the profiler")
    with profile(activities=[ProfilerActivity.CPU]) as p:
        bench.time_updates(agent, replay, buf, stream, 20, 40)
    print("20 updates under the profiler:")
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))


if __name__ == "__main__":
    main()
