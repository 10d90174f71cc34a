r"""Per-update gradients in bf16 vs fp32 on a trained run's checkpoint (issue 15, item 1).

  python bench/bf16_equivalence.py RUN_DIR [RUN_DIR ...] [--updates 200] [--out X.json]

For each run (a native or torch run's workdir with checkpoint.pt: its networks, optimiser
moments, replay buffer and, for IRA, explored-action buffer) it walks `--updates` native
fp32 updates from the checkpoint and, before each, runs the same update in bf16 from the
same state (same minibatch, same target-policy noise, for IRA the same neighbours: those
of the fp32 pi(s)), then compares:
- the cosine similarity of the critic gradients and of the actor gradients (flat vectors);
- the TD target y (Eq. 10) per sample: |y_bf16 - y_fp32| / |y_fp32|;
- IRA: how often a_opt and a_sub (Eq. 7) are the same neighbour, and, where not, how close
  the fp32 target-Q values of the two choices were (against the spread over the k);
- IRA: how often the k-NN sets of pi(s) are the same when pi(s) itself is computed in bf16;
- scales: the cosine of two fp32 gradients at the same state on two different minibatches
  (how much a gradient moves from one minibatch to the next), and how often two fp32
  rankings agree, the PyTorch update's and the native one's (float32 summation order alone
  reorders exact near-ties).
Variants (`--variants`) keep some parts of the bf16 update in fp32 (native_update.PARTS),
to see where the differences come from.
1 torch thread.
"""

import argparse
import json
import os
import statistics
import sys

import torch
from ml_collections import config_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from ira import configlib, losses  # noqa: E402
from ira import native_update as nu  # noqa: E402
from ira.agent import Agent  # noqa: E402
from ira.buffers import ActionBuffer, ReplayBuffer  # noqa: E402
from ira.loop import build_index  # noqa: E402


def load(workdir: str, precision: str, shared=None):
    """(config, agent, replay, index) from a run's checkpoint, as a native agent in
    `precision`; `shared` = (replay, buffer, index) of another load to reuse."""
    with open(os.path.join(workdir, "config.json")) as f:
        raw = configlib.with_added_keys(json.load(f))
    raw["agent"]["backend"], raw["agent"]["precision"] = "native", precision
    config = config_dict.ConfigDict(raw)
    state = torch.load(os.path.join(workdir, "checkpoint.pt"), weights_only=True)
    obs_dim, act_dim = state["replay"]["obs"].shape[1], state["replay"]["action"].shape[1]
    if shared is None:
        replay = ReplayBuffer(config.agent.replay_size, obs_dim, act_dim, seed=0)
        replay.load_state_dict(state["replay"])
        buf = index = None
        if configlib.spec_of(config).retrieval:
            buf = ActionBuffer(config.ira.buffer_size, act_dim)
            buf.load_state_dict(state["action_buffer"])
            index = build_index(config, buf, torch.device("cpu"))
        shared = (replay, buf, index)
    replay, buf, index = shared
    agent = Agent(config, obs_dim, act_dim, seed=0, action_buffer=buf, index=index)
    agent.load_state_dict(state["agent"])
    return config, agent, shared, state["run"]


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.double(), b.double(), dim=0))


def quantiles(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    q = lambda p: s[min(len(s) - 1, int(p * (len(s) - 1) + 0.5))]  # noqa: E731
    return {"min": s[0], "p01": q(0.01), "p05": q(0.05), "median": q(0.5), "p95": q(0.95),
            "max": s[-1], "mean": statistics.fmean(s)}


def guided_inputs(agent, batch, index):
    """(neighbours, k-NN slots, mu) of a guided update on `batch`, or Nones."""
    if not (agent.uses_retrieval and agent.action_buffer.size > agent.k):
        return None, None, 0.0
    pi = agent._native.policy(batch.obs)
    res = index.search(pi, agent.k)
    return index.gather(res.slots), res.slots, agent.mu()


def compare(workdir: str, updates: int, seed: int, variants: dict[str, tuple]) -> dict:
    """variants: name -> the parts kept in fp32 (native_update.PARTS)."""
    config, a32, shared, run = load(workdir, "fp32")
    replay, _, index = shared
    bf = {}
    for name, parts in variants.items():
        _, agent, _, _ = load(workdir, "bf16", shared)
        plain = "plain_ranking" in parts  # the ranking without the delta split
        parts = tuple(p for p in parts if p != "plain_ranking")
        agent._native = nu.NativeUpdate(agent, "bf16", parts, rank_delta=not plain)
        bf[name] = agent
    _, other, _, _ = load(workdir, "fp32", shared)  # fp32 on another minibatch, same state
    n32, n_other = a32._native, other._native
    g = torch.Generator().manual_seed(seed)
    per = ("cos_critic", "cos_actor", "y_rel_err_median", "y_rel_err_p99", "opt_agree",
           "sub_agree", "knn_same", "opt_gap_over_spread")
    rec = {name: {k: [] for k in per} for name in bf}
    scale = {"cos_critic_fp32_other_batch": [], "cos_actor_fp32_other_batch": [],
             "opt_agree_fp32_torch_vs_native": [], "sub_agree_fp32_torch_vs_native": []}
    for i in range(updates):
        batch = replay.sample(a32.batch_size)
        noise = torch.randn(batch.action.shape, generator=g)
        state = a32.state_dict()
        update_actor = (a32.num_updates + 1) % a32.policy_delay == 0
        nbrs, slots, mu = guided_inputs(a32, batch, index)
        outs = {}
        for name, agent in bf.items():  # bf16 from the same state, on fp32's neighbours
            agent.load_state_dict(state)  # (in-place copies: the kernel rebuilds its shadows)
            nat = agent._native
            if nbrs is not None:
                _, slots16, _ = guided_inputs(agent, batch, index)  # the search from its pi
                rec[name]["knn_same"].append(float((slots16 == slots).all(1).float().mean()))
                nat.policy(batch.obs)  # (the kernel keeps the actor pass: redo it)
            nat.update(batch, noise, update_actor, nbrs, mu)
            outs[name] = {k: getattr(nat, k).clone() for k in
                          ("critic_grad", "actor_grad", "td_target", "opt", "sub")}
        if i % 5 == 0:  # fp32 at the same state on another minibatch (and its neighbours)
            other.load_state_dict(state)
            b2 = replay.sample(a32.batch_size)
            nb2, _, _ = guided_inputs(other, b2, index)
            n_other.update(b2, torch.randn(b2.action.shape, generator=g), update_actor, nb2, mu)
        if nbrs is not None and a32.k > 1:  # the PyTorch update's fp32 ranking, same inputs
            with torch.no_grad():
                b, k, act = nbrs.shape
                obs_k = batch.obs.unsqueeze(1).expand(b, k, -1).reshape(b * k, -1)
                q, _ = a32.critic_target.features(obs_k, nbrs.reshape(b * k, act))
                t_opt, t_sub = losses.rank_neighbours(q.min(dim=0).values.view(b, k))
        if nbrs is not None:
            n32.policy(batch.obs)
        n32.update(batch, noise, update_actor, nbrs, mu)
        if nbrs is not None and a32.k > 1:
            scale["opt_agree_fp32_torch_vs_native"].append(float((t_opt == n32.opt).float().mean()))
            scale["sub_agree_fp32_torch_vs_native"].append(float((t_sub == n32.sub).float().mean()))
        a32.num_updates += 1
        if i % 5 == 0:
            scale["cos_critic_fp32_other_batch"].append(
                cosine(n_other.critic_grad, n32.critic_grad))
            if update_actor:
                scale["cos_actor_fp32_other_batch"].append(
                    cosine(n_other.actor_grad, n32.actor_grad))
        for name, o in outs.items():
            r = rec[name]
            r["cos_critic"].append(cosine(o["critic_grad"], n32.critic_grad))
            if update_actor:
                r["cos_actor"].append(cosine(o["actor_grad"], n32.actor_grad))
            y16, y32 = o["td_target"].double(), n32.td_target.double()
            rel = (y16 - y32).abs() / y32.abs().clamp_min(1e-6)
            r["y_rel_err_median"].append(float(rel.median()))
            r["y_rel_err_p99"].append(float(rel.quantile(0.99)))
            if nbrs is not None and a32.k > 1:
                r["opt_agree"].append(float((o["opt"] == n32.opt).float().mean()))
                r["sub_agree"].append(float((o["sub"] == n32.sub).float().mean()))
                tq = n32.target_q
                spread = (tq.max(1).values - tq.min(1).values).clamp_min(1e-12)
                for row in torch.nonzero(o["opt"] != n32.opt).flatten().tolist():
                    gap = float(tq[row, n32.opt[row]] - tq[row, o["opt"][row]])
                    r["opt_gap_over_spread"].append(gap / float(spread[row]))
    tq = n32.target_q
    out = {"workdir": workdir, "algorithm": config.algorithm,
           "task": f"{config.env.domain}-{config.env.task}", "step": run["step"],
           "frame": run["frame"], "updates": updates,
           "last_eval": run["evals"][-1] if run["evals"] else None,
           "td_target_mean": float(n32.td_target.mean())}
    if a32.uses_retrieval and a32.k > 1:
        out["neighbour_q_spread_mean"] = float((tq.max(1).values - tq.min(1).values).mean())
    out.update({k: quantiles(v) for k, v in scale.items() if v})
    out["variants"] = {name: {"fp32_parts": list(variants[name]),
                              **{k: quantiles(v) for k, v in r.items() if v}}
                       for name, r in rec.items()}
    return out


def summary(result: dict) -> str:
    """One line per variant: the medians (p05 for cosines)."""
    lines = [f"{result['task']} {result['algorithm']} at step {result['step']} (frame "
             f"{result['frame']}, last eval {result['last_eval']}), mean y "
             f"{result['td_target_mean']:.2f}, neighbour Q spread "
             f"{result.get('neighbour_q_spread_mean', float('nan')):.3f}; fp32 on another "
             f"minibatch: cos critic {result['cos_critic_fp32_other_batch']['median']:.3f}"
             + (f", actor {result['cos_actor_fp32_other_batch']['median']:.3f}"
                if "cos_actor_fp32_other_batch" in result else "")
             + (f"; fp32 PyTorch vs native ranking: a_opt agree "
                f"{result['opt_agree_fp32_torch_vs_native']['median']:.3f}, a_sub "
                f"{result['sub_agree_fp32_torch_vs_native']['median']:.3f}"
                if "opt_agree_fp32_torch_vs_native" in result else "")]
    for name, v in result["variants"].items():
        def get(k, q="median", v=v):
            return v[k][q] if k in v else float("nan")

        lines.append(
            f"  {name:24} cos critic median {get('cos_critic'):.5f} (p05 "
            f"{get('cos_critic', 'p05'):.5f}), actor {get('cos_actor'):.5f} (p05 "
            f"{get('cos_actor', 'p05'):.5f}); y rel err median {get('y_rel_err_median'):.1e} "
            f"p99 {get('y_rel_err_p99'):.1e}; a_opt agree {get('opt_agree'):.3f}, a_sub "
            f"{get('sub_agree'):.3f}, same k-NN set {get('knn_same'):.3f}")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="bench/bf16_equivalence.json")
    p.add_argument("--variants", default="default=policy,q1;all bf16=;all bf16, plain "
                   "ranking=plain_ranking", help="name=parts kept in fp32 (comma-separated "
                   "native_update.PARTS; plain_ranking: the ranking without the delta split), "
                   "separated by ';'")
    a = p.parse_args()
    torch.set_num_threads(1)
    variants = {}
    for item in a.variants.split(";"):
        name, _, parts = item.partition("=")
        variants[name] = tuple(x for x in parts.split(",") if x)
    results = []
    for w in a.runs:
        results.append(compare(w, a.updates, a.seed, variants))
        print(summary(results[-1]), flush=True)
    with open(a.out, "w") as f:
        json.dump({"command": " ".join(["python", *sys.argv]), "runs": results}, f, indent=2)


if __name__ == "__main__":
    main()
