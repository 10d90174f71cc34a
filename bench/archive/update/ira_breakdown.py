r"""Where an IRA update's extra time goes (cheetah sizes, 1 torch thread).

  python bench/archive/update/ira_breakdown.py

Builds the IRA agent of tools/bench.py (n = 2e5 saturated actions, k = 10, L-inf) and
times, interleaved over 8 rounds: the exact k-NN search of 256 queries, the ranking pass
(both target critics over the B*k = 2560 (state, neighbour) rows) and the whole
`Agent.retrieve` (search + gather + ranking + a_opt/a_sub/features), next to a TD3 (d=1)
and an IRA update. Prints medians in ms.
"""

import os
import statistics
import time

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from tools import bench  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    agent, replay, buf, stream = bench.build("ira", 17, 6)
    td3 = bench.build("td3_d1", 17, 6)[0]
    batch = replay.sample(256)
    pi = agent.actor(batch.obs).detach()
    b, k, o, a = 256, 10, 17, 6
    obs_k = batch.obs.unsqueeze(1).expand(b, k, o).reshape(b * k, o)
    neighbours = buf.data[agent.index.search(pi, k).slots].reshape(b * k, a)
    parts = {
        "search (k-NN, 256 queries)": lambda: agent.index.search(pi, k),
        "ranking pass (2 target critics x 2560 rows)": lambda: torch.no_grad()(
            agent.critic_target.features)(obs_k, neighbours),
        "Agent.retrieve (all of the above + gathers)": lambda: agent.retrieve(batch.obs, pi),
        "TD3 (d=1) update": lambda: td3.update(replay.sample(256)),
        "IRA update": lambda: agent.update(replay.sample(256)),
    }
    for f in parts.values():
        for _ in range(3):
            f()
    times = {name: [] for name in parts}
    for _ in range(8):
        for name, f in parts.items():
            t = time.perf_counter()
            for _ in range(10):
                f()
            times[name].append((time.perf_counter() - t) / 10 * 1e3)
    for name, ts in times.items():
        print(f"{name:46} {statistics.median(ts):7.2f} ms")


if __name__ == "__main__":
    main()
