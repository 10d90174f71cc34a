r"""SAC's update on the native backend beside SAC on PyTorch and TD3 native (1 torch thread,
cheetah-run sizes: obs 17, act 6, hidden 256-256, batch 256, the default configs).

  OMP_NUM_THREADS=1 nice -n 5 python bench/archive/learners/sac_native.py --rounds 9 \
      > bench/archive/learners/sac_native.log

Each row is `agent.update(replay.sample(256))` on random replay data, timed in interleaved
rounds (every row once per round, so machine noise hits them alike); medians over rounds.
SAC updates its actor every step (d = 1), TD3 every second (d = 2, its default), so "TD3
d=1 native" is the like-for-like row. bf16 rows only where the CPU has bf16 matrix
instructions. Then the agreement of the backends at these sizes: `--check` updates from one
seed on both backends, the metrics of the last one side by side, and how far apart the
parameters drift, beside a control: the torch backend against itself with the critics'
initial weights perturbed by a relative 1e-7 (SAC amplifies any float rounding difference
over many updates; per update the backends agree to ~1e-6, tests/test_native_sac.py).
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
from ira import native_update as nu  # noqa: E402
from ira.agent import Agent  # noqa: E402
from ira.buffers import ReplayBuffer  # noqa: E402
from ira.sac import SACAgent  # noqa: E402

OBS, ACT = 17, 6  # cheetah-run
FRAMES, REPEAT = 250_000, 2  # one study run


def config(algorithm, backend, precision="fp32", policy_delay=None):
    c = base.get_config("cheetah", "run", algorithm)
    c.agent.backend, c.agent.precision = backend, precision
    if policy_delay is not None:
        c.agent.policy_delay = policy_delay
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


def check(updates: int) -> None:
    """`updates` updates of SAC on both backends from one seed and the same batches."""
    replay = filled_replay(seed=1)
    torch_sac = SACAgent(config("sac", "torch"), OBS, ACT, 0)
    native_sac = SACAgent(config("sac", "native"), OBS, ACT, 0)
    control = SACAgent(config("sac", "torch"), OBS, ACT, 0)
    with torch.no_grad():
        g = torch.Generator().manual_seed(0)
        control.critic_flat.mul_(1 + 1e-7 * torch.randn(control.critic_flat.shape, generator=g))
    start = torch_sac.actor_flat.clone()
    for i in range(updates):
        batch = replay.sample(256)
        last = i == updates - 1
        want = torch_sac.update(batch, want_metrics=last)
        got = native_sac.update(batch, want_metrics=last)
        control.update(batch)
    print(f"\nagreement after {updates} updates from one seed on the same batches "
          "(the last update's metrics):")
    print("| metric | torch | native | rel. diff |")
    print("|---|---:|---:|---:|")
    for key in want:
        w, g = want[key].item(), got[key].item()
        print(f"| {key} | {w:.6g} | {g:.6g} | {abs(g - w) / max(abs(w), 1e-12):.1e} |")
    moved = (torch_sac.actor_flat - start).abs()
    print(f"\nthe actor moved from its initial weights by max {moved.max():.2e}, mean "
          f"{moved.mean():.2e}; |torch - other| after {updates} updates, max / mean:")
    print("| parameters | native | torch, critics perturbed by 1e-7 (control) |")
    print("|---|---:|---:|")
    for name in ("actor_flat", "critic_flat", "critic_target_flat", "log_alpha"):
        d = [(getattr(torch_sac, name) - getattr(o, name)).abs() for o in (native_sac, control)]
        print(f"| {name} | " + " | ".join(f"{x.max():.2e} / {x.mean():.2e}" for x in d) + " |")
    if nu.bf16_unsupported() is not None:
        return
    # bf16 against fp32 from the state these updates reached (one update, the same batch)
    fp32 = SACAgent(config("sac", "native"), OBS, ACT, 0)
    bf16 = SACAgent(config("sac", "native", "bf16"), OBS, ACT, 0)
    print("\nbf16 vs fp32 native from that state, cosine of the gradients on 5 batches:")
    cos = {"critic_grad": [], "actor_grad": []}
    for _ in range(5):
        fp32.load_state_dict(torch_sac.state_dict())
        bf16.load_state_dict(torch_sac.state_dict())
        batch = replay.sample(256)
        fp32.update(batch)
        bf16.update(batch)
        for name in cos:
            cos[name].append(torch.cosine_similarity(getattr(fp32._native, name),
                                                     getattr(bf16._native, name), dim=0).item())
    for name, v in cos.items():
        print(f"  {name}: min {min(v):.5f}, median {statistics.median(v):.5f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--updates", type=int, default=40, help="updates per row per round")
    p.add_argument("--check", type=int, default=200, help="updates of the agreement check")
    a = p.parse_args()
    torch.set_num_threads(1)
    replay = filled_replay()
    agents = {
        "SAC torch": SACAgent(config("sac", "torch"), OBS, ACT, 0),
        "SAC native": SACAgent(config("sac", "native"), OBS, ACT, 0),
        "TD3 d=2 native": Agent(config("td3", "native"), OBS, ACT, 0),
        "TD3 d=1 native": Agent(config("td3", "native", policy_delay=1), OBS, ACT, 0),
        "TD3 d=2 torch": Agent(config("td3", "torch"), OBS, ACT, 0),
    }
    bf16 = nu.bf16_unsupported() is None
    if bf16:
        agents["SAC native bf16"] = SACAgent(config("sac", "native", "bf16"), OBS, ACT, 0)
        agents["TD3 d=2 native bf16"] = Agent(config("td3", "native", "bf16"), OBS, ACT, 0)
    batches = [replay.sample(256) for _ in range(a.updates)]

    def timed(agent):
        t = time.perf_counter()
        for b in batches:
            agent.update(b)
        return (time.perf_counter() - t) / len(batches)

    for agent in agents.values():  # warm-up
        timed(agent)
    samples = {k: [] for k in agents}
    for r in range(a.rounds):
        for k, agent in agents.items():
            samples[k].append(timed(agent))
        print(f"round {r + 1}/{a.rounds} done", file=sys.stderr, flush=True)
    med = {k: statistics.median(v) for k, v in samples.items()}

    steps = FRAMES // REPEAT
    print(f"torch {torch.__version__}, 1 thread, cheetah-run sizes (obs {OBS}, act {ACT}, "
          f"hidden 256-256, batch 256), {a.rounds} interleaved rounds of {a.updates} "
          "updates, medians")
    print(f"bf16 rows: {'yes' if bf16 else 'no (' + str(nu.bf16_unsupported()) + ')'}")
    print()
    print(f"| update | ms | x SAC torch | x TD3 d=2 native | h of updates per "
          f"{FRAMES // 1000}k frames (1 update per step) |")
    print("|---|---:|---:|---:|---:|")
    for k in agents:
        print(f"| {k} | {med[k] * 1e3:.3f} | {med[k] / med['SAC torch']:.2f} | "
              f"{med[k] / med['TD3 d=2 native']:.2f} | {steps * med[k] / 3600:.2f} |")
    print()
    print("per-round samples (ms):")
    for k, v in samples.items():
        print(f"  {k}: " + ", ".join(f"{x * 1e3:.2f}" for x in v))
    if a.check:
        check(a.check)


if __name__ == "__main__":
    main()
