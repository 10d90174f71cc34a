"""Deterministic evaluation episodes (the paper's protocol: 10 episodes, no exploration)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch

from ira import faults
from ira.envs import DMCEnv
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


def evaluate(agent, env: DMCEnv, episodes: int, gamma: float, record: int = 1,
             render: Callable[[DMCEnv, int], np.ndarray | None] | None = None,
             bodies: Callable[[DMCEnv], tuple[np.ndarray, np.ndarray]] | None = None,
             ) -> EvalResult:
    """Runs `episodes` deterministic episodes; the first `record` come back as full records.

    render(env, t) may return an image for step t (it decides the cadence); bodies(env)
    returns (pos [nbody, 3], quat [nbody, 4]) for the 3D scene.
    """
    returns, lengths, records = [], [], []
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
    q = agent.q_values(o, a).T.cpu().numpy()  # [T, E]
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
    return rec
