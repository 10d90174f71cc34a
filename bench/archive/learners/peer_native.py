r"""PEER's update on the PyTorch and native backends, beside TD3's (both d = 2), side by side.

  OMP_NUM_THREADS=1 nice -n 5 python bench/archive/learners/peer_native.py --rounds 9 \
      > bench/archive/learners/peer_native.log

Cheetah sizes (17 obs, 6 actions), batch 256, 256-256 networks, random data; each kind is
`agent.update(replay.sample(256))`, timed in interleaved rounds (machine noise hits every
kind alike); medians over rounds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

from configs import base  # noqa: E402
from ira import configlib  # noqa: E402
from ira.agent import Agent  # noqa: E402
from tools.bench import random_replay  # noqa: E402  (tools/bench.py)

OBS, ACT, B = 17, 6, 256


def agent(algorithm: str, backend: str) -> Agent:
    c = base.get_config(algorithm=algorithm)
    c.num_steps, c.agent.backend = 10**7, backend
    return Agent(configlib.resolve(c), OBS, ACT, seed=0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--updates", type=int, default=20)
    a = p.parse_args()
    torch.set_num_threads(1)
    replay, _ = random_replay(OBS, ACT)
    kinds = {f"{alg}_{backend}": agent(alg, backend)
             for alg in ("td3", "peer") for backend in ("torch", "native")}
    times: dict[str, list[float]] = {k: [] for k in kinds}
    for ag in kinds.values():  # warm-up
        for _ in range(10):
            ag.update(replay.sample(B))
    for _ in range(a.rounds):
        for k, ag in kinds.items():
            t = time.perf_counter()
            for _ in range(a.updates):
                ag.update(replay.sample(B))
            times[k].append((time.perf_counter() - t) / a.updates)
    print(f"command: python {' '.join(sys.argv)}")
    print(f"torch {torch.__version__}, 1 thread, cheetah sizes ({OBS}/{ACT}), batch {B}, "
          f"load {os.getloadavg()[0]:.1f}; median of {a.rounds} interleaved rounds of "
          f"{a.updates} updates")
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{'kind':14} {'ms':>7} {'x torch':>8}")
    for k, v in med.items():
        ref = med[k.split("_")[0] + "_torch"]
        print(f"{k:14} {1e3 * v:7.2f} {ref / v:8.2f}")


if __name__ == "__main__":
    main()
