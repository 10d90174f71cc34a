r"""TD3, SAC and PPO side by side: the cost of each part of a policy step, and the hours per
1M simulator frames they add up to (1 torch thread, the default configs on cheetah-run).

  OMP_NUM_THREADS=1 nice -n 5 python bench/archive/learners/baselines_speed.py --rounds 7 \
      > bench/archive/learners/baselines_speed.log

Parts, each timed in interleaved rounds (so that machine noise hits them alike; medians):
- `update`: TD3 (d=2) and SAC `agent.update(replay.sample(256))` on random data; PPO one
  whole update over a 2048-step rollout (10 epochs x 32 minibatches of 64), reported per
  rollout and per policy step (/ 2048);
- `act`: the exploring action for one observation (TD3 pi(s) + noise, SAC a sample, PPO a
  sample with the observation normaliser's update) and the evaluation action;
- `env`: one policy step of cheetah-run (action repeat 2).
The estimate per 1M frames (500k policy steps) is 500k x (env + act + update per step),
plus the evaluation protocol (every 5000 steps 10 episodes of 500 steps: 500k evaluation
steps of env + evaluation act), not counting logging, checkpoints or recordings.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

import ira  # noqa: E402,F401
from configs import base  # noqa: E402
from ira import configlib  # noqa: E402
from ira.agent import Agent  # noqa: E402
from ira.buffers import ReplayBuffer  # noqa: E402
from ira.envs import DMCEnv  # noqa: E402
from ira.ppo import PPOAgent  # noqa: E402
from ira.sac import SACAgent  # noqa: E402

OBS, ACT = 17, 6  # cheetah-run
FRAMES, REPEAT = 1_000_000, 2


class FakeStep:
    def __init__(self, obs, reward, last):
        self.obs, self.reward, self.discount, self.last = obs, reward, 1.0, last


def config(algorithm):
    c = base.get_config("cheetah", "run", algorithm)
    c.agent.backend, c.agent.precision = "torch", "fp32"  # what its logs measured
    return configlib.resolve(c)


def filled_replay(seed=0, n=50_000):
    g = torch.Generator().manual_seed(seed)
    rb = ReplayBuffer(100_000, OBS, ACT, seed)
    rb.obs[:n] = torch.randn(n, OBS, generator=g)
    rb.next_obs[:n] = torch.randn(n, OBS, generator=g)
    rb.action[:n] = torch.rand(n, ACT, generator=g) * 2 - 1
    rb.reward[:n] = torch.rand(n, generator=g)
    rb.discount[:n] = 1.0
    rb.size = n
    return rb


def timed(fn, n):
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--updates", type=int, default=40, help="off-policy updates per round")
    p.add_argument("--steps", type=int, default=300, help="act / env calls per round")
    a = p.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    td3 = Agent(config("td3"), OBS, ACT, 0)
    sac = SACAgent(config("sac"), OBS, ACT, 0)
    ppo = PPOAgent(config("ppo"), OBS, ACT, 0)
    replay = filled_replay()
    env = DMCEnv("cheetah", "run", 0, REPEAT)
    obs = env.reset()
    rollout = ppo.rollout.capacity

    def env_step():
        nonlocal obs
        step = env.step(rng.uniform(-1, 1, ACT).astype(np.float32))
        obs = env.reset() if step.last else step.obs

    def ppo_fill_and_update():
        for t in range(rollout):
            o = rng.normal(size=OBS).astype(np.float32)
            action = ppo.explore(o, rng)
            ppo.store(action, FakeStep(rng.normal(size=OBS).astype(np.float32), 1.0,
                                         t % 500 == 499))
        t0 = time.perf_counter()
        ppo.update()
        return time.perf_counter() - t0

    def ppo_explore():
        ppo._obs_n = None  # each call normalises (and adds) a fresh observation
        ppo.explore(obs, rng)

    parts = {
        "td3/update": lambda: timed(lambda: td3.update(replay.sample(256)), a.updates),
        "sac/update": lambda: timed(lambda: sac.update(replay.sample(256)), a.updates),
        "ppo/update_per_rollout": ppo_fill_and_update,
        "td3/act": lambda: timed(lambda: td3.act(obs, rng), a.steps),
        "sac/act": lambda: timed(lambda: sac.act(obs, rng), a.steps),
        "ppo/act": lambda: timed(ppo_explore, a.steps),
        "td3/eval_act": lambda: timed(lambda: td3.act(obs), a.steps),
        "sac/eval_act": lambda: timed(lambda: sac.act(obs), a.steps),
        "ppo/eval_act": lambda: timed(lambda: ppo.act(obs), a.steps),
        "env/step": lambda: timed(env_step, a.steps),
    }
    for fn in parts.values():  # warm-up
        fn()
    samples = {k: [] for k in parts}
    for r in range(a.rounds):
        for k, fn in parts.items():
            samples[k].append(fn())
        print(f"round {r + 1}/{a.rounds} done", file=sys.stderr, flush=True)
    med = {k: statistics.median(v) for k, v in samples.items()}
    med["ppo/update"] = med["ppo/update_per_rollout"] / rollout  # per policy step

    steps = FRAMES // REPEAT
    eval_steps = (steps // 5000) * 10 * 500
    print(f"torch {torch.__version__}, 1 thread, cheetah-run (obs {OBS}, act {ACT}), "
          f"{a.rounds} interleaved rounds, medians")
    print(f"env step (action repeat {REPEAT}): {med['env/step'] * 1e3:.3f} ms")
    print(f"PPO update over one {rollout}-step rollout: {med['ppo/update_per_rollout']:.3f} s "
          f"({ppo.epochs} epochs x {ppo.minibatches} minibatches)")
    print()
    print("| algorithm | update ms per policy step | x TD3 | act ms | eval act ms | "
          "est. h per 1M frames (training + evaluation) | x TD3 |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    hours = {}
    for alg in ("td3", "sac", "ppo"):
        train = steps * (med["env/step"] + med[f"{alg}/act"] + med[f"{alg}/update"])
        evaluation = eval_steps * (med["env/step"] + med[f"{alg}/eval_act"])
        hours[alg] = (train + evaluation) / 3600
    for alg in ("td3", "sac", "ppo"):
        print(f"| {alg} | {med[f'{alg}/update'] * 1e3:.3f} | "
              f"{med[f'{alg}/update'] / med['td3/update']:.2f} | {med[f'{alg}/act'] * 1e3:.3f} | "
              f"{med[f'{alg}/eval_act'] * 1e3:.3f} | {hours[alg]:.2f} | "
              f"{hours[alg] / hours['td3']:.2f} |")
    print()
    print("per-round samples (s):")
    for k, v in samples.items():
        print(f"  {k}: " + ", ".join(f"{x:.5f}" for x in v))


if __name__ == "__main__":
    main()
