r"""ALH's update time against TD3's (both d = 2), PyTorch and native backends, side by side.

  python bench/archive/learners/alh_update.py --threads 1 > bench/archive/learners/alh_update.log

At cheetah's (17/6) and humanoid's (67/21) sizes, on random data, batch 256, 256-256
networks and the configs' defaults (H = 64, hypothesis subsets of 128, a memory step every
10 updates), it times in interleaved rounds (machine noise hits every kind alike; the
median over rounds is reported):
  td3        TD3's `Agent.update`;
  alh        `ALHAgent.update` (the memory step amortised over its 10 updates);
  alh_td3    the TD3 part alone: `Agent.update` on [s, h] inputs (81 / 131 wide);
  alh_hyp    the per-sample hypotheses alone (`ALHAgent.batch_hypotheses`);
  alh_mem    one memory step (`ALHAgent.memory_step`), not amortised;
  *_native   the same with agent.backend = "native" (ALH: its TD3 part in ira/_update.c,
             the hypothesis model in PyTorch either way).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

from configs import base  # noqa: E402
from ira import configlib  # noqa: E402
from ira.alh import ALHAgent  # noqa: E402
from ira.buffers import Batch  # noqa: E402
from tools.bench import build  # noqa: E402  (tools/bench.py)

SIZES = {"cheetah": (17, 6), "humanoid": (67, 21)}
B = 256


def setups(obs: int, act: int):
    td3, replay, _, _ = build("td3_d2", obs, act)
    td3_native, _, _, _ = build("td3_d2_native", obs, act)
    agents = {}
    for backend in ("torch", "native"):
        c = base.get_config(algorithm="alh")
        c.num_steps = 10**7
        c.agent.backend = backend
        agents[backend] = ALHAgent(configlib.resolve(c), obs, act, seed=0)
    agent, native = agents["torch"], agents["native"]
    h_dim = agent.hypothesis_dim

    def augmented():
        b = replay.sample(B)
        h = torch.randn(B, h_dim)
        return Batch(torch.cat((b.obs, h), 1), b.action, b.reward, b.discount,
                     torch.cat((b.next_obs, h), 1))

    return {
        "td3": lambda: td3.update(replay.sample(B)),
        "alh": lambda: agent.update(replay.sample(B)),
        "alh_td3": lambda: agent.td3.update(augmented()),
        "alh_hyp": lambda: agent.batch_hypotheses(replay.sample(B)),
        "alh_mem": lambda: agent.memory_step(replay.sample(B)),
        "td3_native": lambda: td3_native.update(replay.sample(B)),
        "alh_native": lambda: native.update(replay.sample(B)),
        "alh_td3_native": lambda: native.td3.update(augmented()),
    }


def timed(fn, count: int) -> float:
    t = time.perf_counter()
    for _ in range(count):
        fn()
    return (time.perf_counter() - t) / count


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--updates", type=int, default=40, help="calls per kind per round "
                   "(a multiple of 10, so `alh` holds whole memory-step cycles)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    kinds = {(task, k): fn for task, size in SIZES.items() for k, fn in setups(*size).items()}
    for fn in kinds.values():  # warm-up
        timed(fn, 20)
    times = {key: [] for key in kinds}
    for _ in range(a.rounds):
        for key, fn in kinds.items():
            times[key].append(timed(fn, a.updates))
    print(f"command: python {' '.join(sys.argv)}")
    print(f"machine: {platform.processor() or platform.machine()}, torch threads "
          f"{torch.get_num_threads()}, load {os.getloadavg()[0]:.1f}; median of {a.rounds} "
          f"interleaved rounds of {a.updates} calls")
    print(f"{'task':9} {'kind':14} {'ms':>7} {'p90':>7} {'/ td3':>6}")
    for (task, kind), ts in times.items():
        med = statistics.median(ts)
        ref = statistics.median(times[(task, "td3")])
        p90 = sorted(ts)[int(0.9 * (len(ts) - 1))]
        print(f"{task:9} {kind:14} {1e3 * med:7.2f} {1e3 * p90:7.2f} {med / ref:6.2f}")


if __name__ == "__main__":
    main()
