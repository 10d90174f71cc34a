"""Deterministic evaluation episodes (the paper's protocol: 10 episodes, no exploration)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch

from ira import faults
from ira.envs import Env
from ira.logger import EpisodeRecord


def discounted_returns(reward: np.ndarray, discount: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma * discount_t * G_{t+1}, computed backwards; [T] -> [T].

    The tail after the last step counts as 0 (a truncated episode's MC return is a lower
    bound of the value the critic should predict near the end).
    """
    out = np.zeros(len(reward), dtype=np.float64)
    g = 0.0
    for t in range(len(reward) - 1, -1, -1):
        g = reward[t] + gamma * discount[t] * g
        out[t] = g
    return out


def complete_steps(discount: np.ndarray, gamma: float, tail_weight: float = 0.05) -> int:
    """How many leading steps of an episode have a nearly complete MC return.

    An episode cut by the time limit after T steps misses, at step t, the discounted tail
    gamma^(T - t) * V(s_T). This counts the steps t whose missing tail has weight
    gamma^(T - t) <= `tail_weight` (T - ceil(log(tail_weight) / log(gamma)) of them: 201 of
    500 at gamma = 0.99), or all T if the episode ended by termination (last discount 0).
    """
    t_len = len(discount)
    if t_len == 0 or discount[-1] == 0.0 or gamma <= 0.0:
        return t_len
    if gamma >= 1.0:
        return 0
    return max(t_len - math.ceil(math.log(tail_weight) / math.log(gamma)), 0)


def value_gap(min_q: np.ndarray, mc_return: np.ndarray, discount: np.ndarray, gamma: float,
              tail_weight: float = 0.05) -> dict[str, float] | None:
    """Mean predicted Q (min over critics) and mean MC return over the steps whose MC return
    is nearly complete (`complete_steps`); [T] arrays in, None if there are none.

    Averaging over a whole time-limited episode instead would compare the critic's
    infinite-horizon estimate with returns cut short near the end (at gamma = 0.99 and
    T = 500 about 20 % too low on average), which reads as overestimation that is not there.
    """
    n = complete_steps(discount, gamma, tail_weight)
    if n == 0:
        return None
    q, g = float(np.mean(min_q[:n])), float(np.mean(mc_return[:n]))
    return {"q": q, "mc_return": g, "gap": q - g, "steps": float(n)}


@dataclasses.dataclass
class EvalResult:
    returns: list[float]
    lengths: list[int]
    records: list[EpisodeRecord]

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))


def evaluate(agent, env: Env, episodes: int, gamma: float, record: int = 1,
             render: Callable[[Env, int], np.ndarray | None] | None = None,
             bodies: Callable[[Env], tuple[np.ndarray, np.ndarray]] | None = None,
             ) -> EvalResult:
    """Runs `episodes` deterministic episodes; the first `record` come back as full records.

    render(env, t) may return an image for step t (it decides the cadence); bodies(env)
    returns (pos [nbody, 3], quat [nbody, 4]) for the 3D scene.
    """
    returns, lengths, records = [], [], []
    # A learner that adapts while it acts (ALH's adaptive rollout, ira/alh.py) starts each
    # evaluation afresh and is told every transition.
    adaptive = agent.adapts
    if adaptive:
        agent.begin_evaluation()
    for i in range(episodes):
        keep = i < record
        obs = env.reset()
        traj = {"obs": [], "action": [], "reward": [], "discount": []}
        images, pos, quat = [], [], []
        total, t, last = 0.0, 0, False
        while not last:
            if keep:
                if render is not None:
                    img = render(env, t)
                    if img is not None:
                        images.append((t, img))
                if bodies is not None:
                    p, q = bodies(env)
                    pos.append(p)
                    quat.append(q)
            action = agent.act(obs)
            step = env.step(action)
            if adaptive:
                agent.observe(obs, action, step.reward, step.last, evaluating=True)
            if keep:
                traj["obs"].append(obs)
                traj["action"].append(action)
                traj["reward"].append(step.reward)
                traj["discount"].append(step.discount)
            total += step.reward
            obs, last, t = step.obs, step.last, t + 1
        faults.kill_if("eval_episode")
        returns.append(total)
        lengths.append(t)
        if keep:
            records.append(_record(agent, i, traj, gamma, env.action_repeat, images, pos, quat))
    return EvalResult(returns, lengths, records)


@torch.no_grad()
def _record(agent, index, traj, gamma, frames_per_step, images, pos, quat) -> EpisodeRecord:
    obs = np.asarray(traj["obs"], dtype=np.float32)
    action = np.asarray(traj["action"], dtype=np.float32)
    reward = np.asarray(traj["reward"], dtype=np.float32)
    discount = np.asarray(traj["discount"], dtype=np.float32)
    o, a = torch.from_numpy(obs), torch.from_numpy(action)
    # Q at each step with what the policy acted on (ALH: that step's hypothesis).
    q = agent.episode_q_values(o, a).T.cpu().numpy()  # [T, E]
    rec = EpisodeRecord(index=index, obs=obs, action=action, reward=reward, discount=discount,
                        q=q, mc_return=discounted_returns(reward, discount, gamma)
                        .astype(np.float32), frames_per_step=frames_per_step, images=images,
                        body_pos=np.asarray(pos, np.float32) if pos else None,
                        body_quat=np.asarray(quat, np.float32) if quat else None)
    if agent.uses_retrieval and agent.action_buffer.size > agent.k:
        pi = agent.actor(o.to(agent.device))
        nb = agent.retrieve(o.to(agent.device), pi)
        rec.neighbours = nb["neighbours"].cpu().numpy()
        rec.distances = nb["distances"].cpu().numpy()
        if "target_q" in nb:
            rec.neighbour_q = nb["target_q"].cpu().numpy()
            rec.neighbour_opt = nb["opt"].cpu().numpy()
            rec.neighbour_sub = nb["sub"].cpu().numpy()
    return rec
