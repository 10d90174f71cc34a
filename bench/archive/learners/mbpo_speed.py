r"""MBPO's parts side by side with SAC's update (1 torch thread, cheetah-run's sizes), and the
compute per 100k simulator frames they add up to.

  OMP_NUM_THREADS=1 nice -n 5 python bench/archive/learners/mbpo_speed.py --rounds 7 \
      > bench/archive/learners/mbpo_speed.log

Parts, timed in interleaved rounds (machine noise hits them alike; medians):
- `model/epoch`: one model-training epoch at the default model (7 members, 4 x 200 swish,
  batch 256) over N training transitions per member (ceil(N / 256) Adam steps on the
  [7, 256, 23] bootstrap batches), for two N to check that it is linear in N; the
  per-transition cost below is their slope;
- `model/score`: the held-out scoring that ends each epoch (5000 transitions, all members);
- `rollout`: one branched rollout batch at k = 1 (policy sample, one elite per row, the
  model buffer insert) for 100k (MBPO's) and a smaller batch;
- `sac/update`: one SAC update on a 256-batch mixed as MBPO's (12 real, 244 model rows),
  batch sampling included; `sac/update_real` the same on real rows only, as SAC runs it;
- `env/step`, `act` (a policy sample), `eval_act`: the rest of a policy step.

Epochs per fit are not a constant (early stopping ends a fit after 6 epochs without a
> 1 % held-out improvement), so the script also fits the model on cheetah-run data from
random actions, as MBPO's first fit after the 5000 random steps does (from scratch, on
5001 transitions), and again warm on 250 more, the next fit: `--fits` measured epoch
counts. The estimate per 100k frames (50k policy steps at action repeat 2, 5000 random,
so 45k learning steps) sums 180 fits (every 250 steps, replay size 5001 + 250 i, each
`epochs` x (epoch at its N + score)), 180 rollouts, 45k x updates_per_step SAC updates,
50k env steps + acts and the evaluation protocol (every 5000 steps 10 episodes of 500
steps: 10 x 5000 env steps + eval acts); logging and checkpoints are not counted.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import statistics
import sys
import time

import numpy as np
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

import ira  # noqa: E402,F401
from configs import cheetah  # noqa: E402
from ira import configlib  # noqa: E402
from ira.buffers import ReplayBuffer  # noqa: E402
from ira.envs import DMCEnv  # noqa: E402
from ira.mbpo import EnsembleDynamics, MBPOAgent  # noqa: E402
from ira.networks import flat_grad  # noqa: E402
from ira.sac import SACAgent  # noqa: E402

OBS, ACT = 17, 6  # cheetah-run
FRAMES, REPEAT, START, FREQ, EVAL_EVERY = 100_000, 2, 5_000, 250, 5_000


def filled(buffer: ReplayBuffer, n: int, seed: int) -> ReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g)
    buffer.add_batch(obs, torch.rand(n, ACT, generator=g) * 2 - 1,
                     torch.rand(n, generator=g), torch.ones(n),
                     obs + 0.1 * torch.randn(n, OBS, generator=g))
    return buffer


def timed(fn, n: int = 1) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def epoch_fn(model: EnsembleDynamics, n: int, seed: int):
    """One epoch's Adam steps over n bootstrap rows per member (as `fit`'s inner loop)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, OBS + ACT, generator=g)
    y = torch.randn(n, 1 + OBS, generator=g)
    rows = torch.randint(n, (model.num_members, n), generator=g)

    def run():
        for start in range(0, n, model.batch_size):
            b = rows[:, start:start + model.batch_size]
            loss, _ = model.loss(x[b], y[b])
            model.opt.step(flat_grad(loss, model.params))
    return run


def cheetah_data(steps: int, seed: int = 0):
    """(inputs, targets) of `steps` random-action cheetah-run transitions."""
    env, rng = DMCEnv("cheetah", "run", seed, REPEAT), np.random.default_rng(seed)
    xs, ys = [], []
    obs = env.reset()
    for _ in range(steps):
        a = rng.uniform(-1, 1, ACT).astype(np.float32)
        step = env.step(a)
        xs.append(np.concatenate([obs, a]))
        ys.append(np.concatenate([[step.reward], step.obs - obs]))
        obs = env.reset() if step.last else step.obs
    return (torch.from_numpy(np.stack(xs)).float(), torch.from_numpy(np.stack(ys)).float())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--n", type=int, nargs=2, default=(5_000, 20_000),
                   help="training transitions per member of the two timed epochs")
    p.add_argument("--small_rollout", type=int, default=25_000)
    p.add_argument("--updates", type=int, default=20, help="SAC updates per round")
    p.add_argument("--steps", type=int, default=200, help="env steps / acts per round")
    p.add_argument("--fit_epochs", type=int, nargs=2, default=None,
                   help="epochs of the first fit and of each later one, for the estimate "
                   "(default: the two fits measured here)")
    a = p.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    mbpo_c, sac_c = cheetah.get_config("mbpo"), cheetah.get_config("sac")
    for c in (mbpo_c, sac_c):  # the PyTorch update, what its logs measured
        c.agent.backend, c.agent.precision = "torch", "fp32"
    cfg = configlib.resolve(mbpo_c)
    m = cfg.mbpo
    agent = MBPOAgent(cfg, OBS, ACT, seed=0)
    sac = SACAgent(configlib.resolve(sac_c), OBS, ACT, seed=0)
    replay = filled(ReplayBuffer(100_000, OBS, ACT, 1), 50_000, 1)
    agent.model.fit(*cheetah_data(600))  # elites and a normaliser for the rollouts
    small = MBPOAgent(cfg, OBS, ACT, seed=0)
    small.rollout_batch = a.small_rollout
    small.model = agent.model
    filled(agent.model_buffer, agent.model_buffer.capacity, 2)
    filled(small.model_buffer, small.model_buffer.capacity, 2)
    model = EnsembleDynamics(OBS, ACT, m, seed=3)
    score_x, score_y = torch.randn(m.max_holdout, OBS + ACT), torch.randn(m.max_holdout,
                                                                          1 + OBS)
    env = DMCEnv("cheetah", "run", 0, REPEAT)
    obs = env.reset()

    def env_step():
        nonlocal obs
        step = env.step(rng.uniform(-1, 1, ACT).astype(np.float32))
        obs = env.reset() if step.last else step.obs

    n1, n2 = a.n
    epoch1, epoch2 = epoch_fn(model, n1, 4), epoch_fn(model, n2, 5)
    parts = {  # each returns seconds per call of the part
        f"model/epoch_{n1}": lambda: timed(epoch1),
        f"model/epoch_{n2}": lambda: timed(epoch2),
        "model/score": lambda: timed(lambda: model.scores(score_x, score_y), 5),
        f"rollout_{m.rollout_batch_size}": lambda: timed(lambda: agent.branch(replay, 1)),
        f"rollout_{a.small_rollout}": lambda: timed(lambda: small.branch(replay, 1)),
        "sac/update": lambda: timed(lambda: agent.update(agent.training_batch(replay, 256)),
                                    a.updates),
        "sac/update_real": lambda: timed(lambda: sac.update(replay.sample(256)), a.updates),
        "env/step": lambda: timed(env_step, a.steps),
        "act": lambda: timed(lambda: agent.act(obs, rng), a.steps),
        "eval_act": lambda: timed(lambda: agent.act(obs), a.steps),
    }
    for fn in parts.values():  # warm-up
        fn()
    samples = {k: [] for k in parts}
    for r in range(a.rounds):
        for k, fn in parts.items():
            samples[k].append(fn())
        print(f"round {r + 1}/{a.rounds} done", file=sys.stderr, flush=True)
    med = {k: statistics.median(v) for k, v in samples.items()}

    # Epoch counts of real fits: from scratch on the first 5001 transitions, then warm on
    # 250 more (what the second fit of a run sees; later fits cannot be reproduced here).
    fits = []
    if a.fit_epochs is None:
        x, y = cheetah_data(START + 1 + FREQ, seed=1)
        fresh = EnsembleDynamics(OBS, ACT, m, seed=7)
        t0 = time.perf_counter()
        first = fresh.fit(x[:START + 1], y[:START + 1])
        t1 = time.perf_counter()
        second = fresh.fit(x, y)
        t2 = time.perf_counter()
        fits = [(first, t1 - t0), (second, t2 - t1)]
        fit_epochs = [int(f["mbpo/model_epochs"]) for f, _ in fits]
    else:
        fit_epochs = a.fit_epochs

    per_row = (med[f"model/epoch_{n2}"] - med[f"model/epoch_{n1}"]) / (n2 - n1)
    fixed = med[f"model/epoch_{n1}"] - per_row * n1

    def epoch_cost(n_train: int) -> float:
        return fixed + per_row * n_train + med["model/score"]

    steps = FRAMES // REPEAT
    learn = steps - START
    num_fits = math.ceil(learn / FREQ)
    sizes = [START + 1 + FREQ * i for i in range(num_fits)]
    trains = [n - min(int(n * m.holdout_ratio), m.max_holdout) for n in sizes]
    evals = (steps // EVAL_EVERY) * 10 * 500
    other = steps * (med["env/step"] + med["act"]) + evals * (med["env/step"] + med["eval_act"])

    def estimate(cap: float, utd: int, rollout: str) -> dict[str, float]:
        first, later = (min(e, cap) for e in fit_epochs)
        fit = first * epoch_cost(trains[0]) + sum(later * epoch_cost(n) for n in trains[1:])
        return {"fits": fit, "rollouts": num_fits * med[rollout],
                "updates": learn * utd * med["sac/update"], "rest": other}

    print(f"torch {torch.__version__}, 1 thread, cheetah-run (obs {OBS}, act {ACT}), "
          f"{a.rounds} interleaved rounds, medians; model {m.ensemble_size} x "
          f"{tuple(m.model_hidden)} swish, batch {m.model_batch_size}")
    print()
    print("| part | ms | x SAC update |")
    print("|---|---:|---:|")
    for k in parts:
        print(f"| {k} | {med[k] * 1e3:.3f} | {med[k] / med['sac/update_real']:.2f} |")
    print(f"| model epoch per training transition (slope) | {per_row * 1e3:.5f} | "
          f"{per_row / med['sac/update_real']:.5f} |")
    print()
    if fits:
        for name, (f, sec) in zip(("first fit (scratch, 5001)", "second fit (warm, 5251)"),
                                  fits):
            print(f"{name}: {int(f['mbpo/model_epochs'])} epochs, {sec:.1f} s, held-out MSE "
                  f"{f['mbpo/holdout_mse']:.4f}, NLL {f['mbpo/holdout_nll']:.3f}")
    print(f"epochs per fit assumed below: {fit_epochs[0]} for the first, {fit_epochs[1]} "
          "for each later one (at most the cap where a setting has one)")
    big, little = f"rollout_{m.rollout_batch_size}", f"rollout_{a.small_rollout}"
    settings = [
        (f"MBPO default, cheetah (UTD 40, {m.rollout_batch_size} rollouts)", math.inf, 40,
         big),
        (f"MBPO default, walker (UTD 20, {m.rollout_batch_size} rollouts)", math.inf, 20,
         big),
        ("cheaper: UTD 20, model_max_epochs 5", 5, 20, big),
        ("cheaper: UTD 10, model_max_epochs 10", 10, 10, big),
        ("cheaper: UTD 10, model_max_epochs 5", 5, 10, big),
        (f"cheaper: UTD 10, model_max_epochs 5, {a.small_rollout} rollouts", 5, 10, little),
    ]
    sac_h = (learn * med["sac/update_real"] + other) / 3600
    print()
    print("estimated compute per 100k frames (50k policy steps), one run on one core:")
    print()
    print("| setting | fits h | rollouts h | SAC updates h | env/act/eval h | total h | "
          "x SAC |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, cap, utd, rollout in settings:
        e = estimate(cap, utd, rollout)
        total = sum(e.values()) / 3600
        print(f"| {name} | {e['fits'] / 3600:.2f} | {e['rollouts'] / 3600:.3f} | "
              f"{e['updates'] / 3600:.2f} | {e['rest'] / 3600:.3f} | {total:.2f} | "
              f"{total / sac_h:.1f} |")
    print(f"| SAC (UTD 1), for comparison | - | - | {learn * med['sac/update_real'] / 3600:.2f}"
          f" | {other / 3600:.3f} | {sac_h:.2f} | 1.0 |")
    print()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    print(f"peak RSS of this process: {rss:.2f} GiB (a 100k rollout batch, the 400k model "
          "buffer, a 100k replay buffer)")
    print()
    print("per-round samples (s):")
    for k, v in samples.items():
        print(f"  {k}: " + ", ".join(f"{x:.5f}" for x in v))


if __name__ == "__main__":
    main()
