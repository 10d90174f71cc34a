r"""How much of each run's critic Q1 is still active at the end of training (issue 16).

  python results/gag-scale/dormant_probe.py RUN_DIR [RUN_DIR ...] [--states 4096]

quadruped-run's seeds either learn to run (~450-550) or stay below ~290, in every cell of
the GAG-scale study. This asks whether the two outcomes differ in the critic the actor
climbs: for each run's last checkpoint, on `--states` replay states (seeded) at the
actor's own action pi(s), it reports for Q1 (the member the TD3 actor step uses):
- how many of the 256 units of each hidden ReLU layer are active at a state (median over
  states), and how many units are active at no state at all (dead units);
- the share of states where every unit of the last hidden layer is off, so that Q1 is
  constant in a there and the policy gradient dQ1/da is exactly 0;
- the median ||dQ1/da|| at pi(s), and the share of pi(s)'s coordinates at |a| > 0.999.
One snapshot per run (the checkpoint at the run's end): a correlate, not a cause.
1 torch thread; checkpoints stay in runs/ (not committed), so this reads them there.
"""

import argparse
import json
import os

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench.bf16_equivalence import load  # noqa: E402


def probe(workdir: str, states: int) -> dict:
    """The measures above for one run: obs [N, O] from its replay buffer, N = `states`."""
    _, agent, (replay, _, _), _ = load(workdir, "fp32")
    torch.manual_seed(0)
    obs = replay.sample(states).obs
    with torch.no_grad():
        pi = agent.actor(obs)                                    # [N, A]
    a = pi.clone().requires_grad_(True)
    c = agent.critic
    h, active = torch.cat((obs, a), dim=-1), []
    for w, b in zip(c.weights[:-1], c.biases[:-1]):              # member 0 = Q1
        h = torch.relu(torch.addmm(b[0], h, w[0]))               # [N, 256]
        active.append(h > 0)
    q = torch.addmm(c.biases[-1][0], h, c.weights[-1][0]).squeeze(-1)  # [N]
    g = torch.autograd.grad(q.sum(), a)[0]                       # [N, A]
    with open(os.path.join(workdir, "evals.jsonl")) as f:
        last = [json.loads(line) for line in f if line.strip()][-1]
    out = {"run": workdir, "frame": last["frame"], "return": last["eval/return"]}
    for i, act in enumerate(active, 1):
        out[f"l{i}_active_median"] = float(act.sum(-1).float().median())
        out[f"l{i}_dead_units"] = int((~act.any(0)).sum())
    out["states_all_off"] = float((~active[-1].any(-1)).float().mean())
    out["dq_da_median"] = float(g.norm(dim=-1).median())
    out["pi_saturated"] = float((pi.abs() > 0.999).float().mean())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--states", type=int, default=4096)
    a = p.parse_args()
    torch.set_num_threads(1)
    print("| run | return (frames) | L1 active, median | L1 dead units | L2 active, median | "
          "L2 dead units | states with L2 all off | median dQ1/da | pi saturated |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for run in a.runs:
        r = probe(run, a.states)
        name = os.path.relpath(run, os.path.join(ROOT, "runs"))
        print(f"| {name} | {r['return']:.1f} ({r['frame']:,}) | {r['l1_active_median']:.0f} | "
              f"{r['l1_dead_units']} | {r['l2_active_median']:.0f} | {r['l2_dead_units']} | "
              f"{r['states_all_off']:.3f} | {r['dq_da_median']:.3g} | {r['pi_saturated']:.3f} |",
              flush=True)


if __name__ == "__main__":
    main()
